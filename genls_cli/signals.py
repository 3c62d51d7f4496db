"""Stop signals: SIGTERM is handled exactly as Ctrl-C (docs/design.md, "Errors, outputs and signals").

Cluster schedulers (SLURM at a time limit or on preemption, Kubernetes on eviction) send SIGTERM
and, a grace period later, SIGKILL. genls turns both SIGINT and SIGTERM into KeyboardInterrupt, so
one code path saves a run's state; the exit code is 128 + the signal (130 for Ctrl-C, 143 for
SIGTERM), as a shell reports it.

Long training loops run inside :func:`deferred`: there the first signal only marks the run as
stopping and the loop stops at the next iteration boundary (:meth:`Stop.check`), so the state it
saves is one an uninterrupted run passes through; a second signal interrupts at once.

Native libraries may take signals over: pycolmap installs glog's failure signal handler for
SIGSEGV, SIGILL, SIGFPE, SIGABRT, SIGBUS and SIGTERM at import, which prints a native stack dump
and kills the process on SIGTERM. :func:`import_pycolmap` is the one place pycolmap is imported,
with every handler restored afterwards.
"""

from __future__ import annotations

import contextlib
import ctypes
import signal
import threading
from collections.abc import Iterator

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_last = signal.SIGINT  # the signal that stopped the run (SIGINT also for a KeyboardInterrupt from elsewhere)
_stop: Stop | None = None  # the innermost deferred() region, if any


def _handler(signum, frame) -> None:
    global _last
    _last = signal.Signals(signum)
    if _stop is not None and not _stop.pending:
        _stop.pending = _last
        return
    raise KeyboardInterrupt


def install() -> dict:
    """SIGINT and SIGTERM raise KeyboardInterrupt from now on; returns the previous handlers (for
    :func:`restore`). Does nothing outside the main thread, where Python cannot set handlers."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {s: signal.signal(s, _handler) for s in STOP_SIGNALS}


def restore(previous: dict) -> None:
    for s, h in previous.items():
        signal.signal(s, h if h is not None else signal.SIG_DFL)


def exit_code() -> int:
    """128 + the stop signal's number: 130 after Ctrl-C, 143 after SIGTERM."""
    return 128 + int(_last)


def stopped_by() -> str:
    """How the run was stopped, for the one-line message."""
    return "interrupted (SIGTERM)" if _last == signal.SIGTERM else "interrupted"


class Stop:
    """The state of a :func:`deferred` region: ``pending`` is the signal received, if any."""

    def __init__(self) -> None:
        self.pending: signal.Signals | None = None

    def check(self) -> None:
        """Raise KeyboardInterrupt if a stop signal came since the region began (a safe point)."""
        if self.pending is not None:
            raise KeyboardInterrupt


@contextlib.contextmanager
def deferred() -> Iterator[Stop]:
    """A region where a stop signal is acted on at :meth:`Stop.check` calls and at the end of the
    region, not wherever the code happens to be. Works only where :func:`install` ran (the CLI);
    elsewhere the signals keep their usual behaviour."""
    global _stop
    outer, stop = _stop, Stop()
    _stop = stop
    try:
        yield stop
    finally:
        _stop = outer
    stop.check()


@contextlib.contextmanager
def preserved_handlers() -> Iterator[None]:
    """Restore every signal's C-level disposition (struct sigaction) after the block, undoing what
    a native library installs behind Python's back."""
    libc = _libc()
    if libc is None:
        yield
        return
    saved = {}
    for s in signal.Signals:
        buf = ctypes.create_string_buffer(512)  # larger than struct sigaction on any libc
        if libc.sigaction(int(s), None, buf) == 0:
            saved[s] = buf
    try:
        yield
    finally:
        for s, buf in saved.items():
            libc.sigaction(int(s), buf, None)


def _libc():
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.sigaction.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p]
        return libc
    except (OSError, AttributeError):
        return None


def import_pycolmap():
    """``import pycolmap`` without glog's signal handlers (see the module docstring)."""
    with preserved_handlers():
        import pycolmap
    return pycolmap
