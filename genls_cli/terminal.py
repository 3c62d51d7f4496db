"""The one owner of what genls writes on stderr for people: the console, log lines, progress, --quiet.

On a terminal, progress is a live rich bar. When stderr is a file or a pipe (a cluster job's
log, ``2> log``), a bar cannot redraw, so each progress bar writes plain lines instead: one when
its task has advanced another 5% since the last line or 30 s have passed, and one at the end,
each ``<what>: <done>/<total> (<p>%) <figures> elapsed <h:mm:ss> remaining <h:mm:ss>``
(:data:`PROGRESS_LINE` matches them). A task that does not advance (one long step: SIFT features
of a triangulation, one large image) still gets its line every 30 s, from a heartbeat thread, so
a log never falls silent for longer. No message is wrapped (rich wraps at 80 columns when it
cannot ask a terminal its width, which split one warning over two lines and broke ``grep``).
``--quiet`` keeps only warnings and errors. Torch-free: the library (the demo's runner) reads
:data:`PROGRESS_LINE` too.
"""

from __future__ import annotations

import re
import sys
import threading
import time

LINE_STEP = 0.05  # a progress line at least every 5% of a task ...
LINE_SECONDS = 30.0  # ... or every 30 s, whichever comes first
HEARTBEAT_SECONDS = 1.0  # how often the heartbeat thread looks for a task silent for LINE_SECONDS
PROGRESS_LINE = re.compile(r"^\S[^:]*: \d+/\d+ \(\d+%\)")

_CONSOLE = None
_QUIET = False


def set_quiet(value: bool = True) -> None:
    """``--quiet``: from now on only warnings and errors reach stderr."""
    global _QUIET
    _QUIET = bool(value)
    if _CONSOLE is not None:
        _CONSOLE.quiet = _QUIET


def is_quiet() -> bool:
    return _QUIET


def console():
    """A rich console on stderr: progress, logs and tables never pollute stdout. Messages never
    wrap (soft wrap); off a terminal, tables get 200 columns unless $COLUMNS says otherwise."""
    import os

    from rich.console import Console

    global _CONSOLE
    if _CONSOLE is None:
        tty = sys.stderr.isatty()
        width = None if tty or os.environ.get("COLUMNS") else 200
        _CONSOLE = Console(stderr=True, highlight=False, soft_wrap=True, width=width, quiet=_QUIET)
    return _CONSOLE


def log(message: str) -> None:
    """One message on stderr. Under --quiet only warnings pass (lines that start with 'warning')."""
    if _QUIET:
        if message.lstrip().lower().startswith("warning"):
            sys.stderr.write(" ".join(message.split()) + "\n")
            sys.stderr.flush()
        return
    console().print(message, markup=False)


def clock(seconds: float | None) -> str:
    if seconds is None or seconds != seconds or seconds == float("inf"):
        return "-:--:--"
    s = int(round(max(seconds, 0.0)))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def progress_line(what: str, done: float, total: float | None, status: str, elapsed: float, remaining) -> str:
    """``fit-rgb: 120/2000 (6%) loss 0.0123 elapsed 0:01:02 remaining 0:15:10`` (one line)."""
    count = f"{int(done)}/{int(total)} ({int(100 * done / total) if total else 100}%)" if total else f"{int(done)}"
    figures = " ".join(str(status or "").split())
    parts = [f"{what}: {count}", figures, f"elapsed {clock(elapsed)}", f"remaining {clock(remaining)}"]
    return " ".join(p for p in parts if p)


def progress(transient: bool = False):
    """The progress bar of every command: a rich bar with a description, bar, counts, a status
    field, elapsed and remaining time on a terminal; plain lines elsewhere (see the module)."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    class _Progress(Progress):
        def __init__(self) -> None:
            con = console()
            self.lines = not con.is_terminal and not _QUIET  # plain lines instead of a live bar
            super().__init__(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[status]}"),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                console=con,
                transient=transient,
                disable=not con.is_terminal or _QUIET,
            )
            self.marks: dict = {}  # task id -> (start time, start count, last line time, last line count)
            self.line_lock = threading.Lock()  # the heartbeat and the caller write lines
            self.halt = threading.Event()
            self.heart: threading.Thread | None = None

        def start(self) -> None:
            super().start()
            if self.lines and self.heart is None:
                self.halt.clear()
                self.heart = threading.Thread(target=self._beat, name="genls-progress-heartbeat", daemon=True)
                self.heart.start()

        def _beat(self) -> None:
            """Every HEARTBEAT_SECONDS: a line for each unfinished task silent for LINE_SECONDS."""
            while not self.halt.wait(HEARTBEAT_SECONDS):
                for task_id in list(self.marks):
                    self._line(task_id, beat=True)

        def add_task(self, description, start=True, total=100.0, completed=0, visible=True, **fields):
            fields.setdefault("status", "")
            task = super().add_task(description, start, total, completed, visible, **fields)
            now = time.monotonic()
            self.marks[task] = [now, completed, now, completed]
            return task

        def update(self, task_id, **kw) -> None:
            super().update(task_id, **kw)
            self._line(task_id)

        def advance(self, task_id, advance: float = 1) -> None:
            super().advance(task_id, advance)
            self._line(task_id)

        def remove_task(self, task_id) -> None:  # ae-ablate: one task per latent size
            with self.line_lock:
                self.marks.pop(task_id, None)
                super().remove_task(task_id)

        def stop(self) -> None:
            self.halt.set()
            if self.heart is not None:
                self.heart.join()
                self.heart = None
            for task_id in list(self.marks):
                self._line(task_id, final=True)
            super().stop()

        def _line(self, task_id, final: bool = False, beat: bool = False) -> None:
            with self.line_lock:
                self._line_locked(task_id, final, beat)

        def _line_locked(self, task_id, final: bool, beat: bool) -> None:
            if not self.lines or task_id not in self.marks:
                return
            task = self._tasks.get(task_id)
            if task is None or (beat and task.total is not None and task.completed >= task.total):
                return  # a finished task has nothing more to say until the end
            t0, c0, t_last, c_last = self.marks[task_id]
            now, done, total = time.monotonic(), task.completed, task.total
            if final and done == c_last and t_last > t0:
                return  # the last line already said this
            finished = total is not None and done >= total and done != c_last
            step = total is not None and total > 0 and (done - c_last) >= LINE_STEP * total
            if not (final or finished or step or now - t_last >= LINE_SECONDS):
                return
            elapsed = now - t0
            rate = (done - c0) / elapsed if elapsed > 0 and done > c0 else None
            remaining = (total - done) / rate if rate and total is not None else (0.0 if finished else None)
            status = task.fields.get("status", "")
            console().print(progress_line(task.description, done, total, status, elapsed, remaining), markup=False)
            self.marks[task_id] = [t0, c0, now, done]

    return _Progress()
