"""Atomic writes: a temp file beside the target, renamed over it only once complete.

The temp file is ``.<name>.genls-partial-<host>-<pid>[suffix]``: a write killed with SIGKILL leaves
it behind (the previous output stays intact); the name says what it is, and the next atomic write
to the same target removes those of this host whose process is gone (docs/design.md, "Errors,
outputs and signals"). Output directories are created only when the first file is written, so a
command that fails before writing leaves the output side as it was.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
from collections.abc import Iterator
from pathlib import Path

from genls_cli.errors import GenlsError

PARTIAL = ".genls-partial-"


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname().split(".")[0]) or "host"


def partial_path(path: str | Path, suffix: str | None = None, pid: int | None = None) -> Path:
    """The temp file an atomic write of ``path`` uses in process ``pid`` (default: this one)."""
    p = Path(path)
    return p.with_name(f".{p.name}{PARTIAL}{_host()}-{os.getpid() if pid is None else pid}{suffix or ''}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _of_dead_processes(parent: Path, pattern: re.Pattern) -> list[os.DirEntry]:
    """The entries of ``parent`` whose name ``pattern`` matches with a pid (its group 1) of a
    process of this host that is gone, not this one."""
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return []
    return [
        e
        for e in entries
        if (m := pattern.match(e.name)) and int(m.group(1)) != os.getpid() and not _alive(int(m.group(1)))
    ]


def remove_stale_partials(path: str | Path) -> list[Path]:
    """Remove the temp files of earlier atomic writes of ``path`` on this host whose process is
    gone (killed mid-write); returns them. Temp files of running processes are left alone."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    pattern = re.compile(re.escape(f".{p.name}{PARTIAL}{_host()}-") + r"(\d+)(\.[A-Za-z0-9]+)?$")
    removed = []
    for e in _of_dead_processes(parent, pattern):
        with contextlib.suppress(OSError):
            os.unlink(e.path)
            removed.append(Path(e.path))
    return removed


def _existing_ancestor(p: Path) -> Path:
    q = p.absolute().parent
    while not q.exists() and q != q.parent:
        q = q.parent
    return q


def check_writable(path: str | Path) -> Path:
    """Fail early (before any work) if the file ``path`` cannot be written. Creates nothing."""
    p = Path(path)
    if p.is_dir():
        raise GenlsError(f"{p}: is a directory, expected an output file path")
    check_dir_writable(p.parent if str(p.parent) else Path("."), what=str(p))
    return p


def check_dir_writable(folder: str | Path, what: str | None = None) -> Path:
    """Fail early if files cannot be written into ``folder`` (created later if absent)."""
    d = Path(folder)
    name = what or str(d)
    if d.exists() and not d.is_dir():
        raise GenlsError(f"{name}: cannot write here, {d} is not a directory")
    base = d if d.is_dir() else _existing_ancestor(d / "x")
    if not base.is_dir():
        raise GenlsError(f"{name}: cannot write here, {base} is not a directory")
    if not os.access(base, os.W_OK | os.X_OK):
        raise GenlsError(f"{name}: {'output directory' if base == d else base} is not writable")
    return d


def make_parents(p: Path) -> list[Path]:
    """Create ``p``'s missing parent directories; returns those created, outermost first."""
    parent = p.parent if str(p.parent) else Path(".")
    missing = []
    q = parent
    while not q.exists() and q != q.parent:
        missing.append(q)
        q = q.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise GenlsError(f"{p}: cannot create output directory ({e.strerror})") from None
    return missing[::-1]


def remove_dirs(created: list[Path]) -> None:
    """Remove directories :func:`make_parents` created, innermost first, if they are still empty."""
    for d in reversed(created):
        with contextlib.suppress(OSError):
            d.rmdir()


def _fresh_partial(p: Path, suffix: str | None) -> Path:
    remove_stale_partials(p)
    tmp = partial_path(p, suffix)
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()  # left by a dead process whose pid this one now has
    return tmp


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path in the target's directory; rename it to ``path`` on success.

    On any exception the temporary file is removed and ``path`` is left untouched.
    ``suffix`` keeps an extension that a writer insists on (cv2.imwrite picks the format by it).
    """
    p = check_writable(path)
    created = make_parents(p)
    tmp = _fresh_partial(p, suffix)
    try:
        yield tmp
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        remove_dirs(created)
        raise


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator:
    """An open binary file that becomes ``path`` once the block completes (see atomic_path)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            yield f


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_file(path) as f:
        f.write(data)


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


class StagedFiles:
    """Several outputs that appear together or not at all (as far as the file system allows).

    ``path(target)`` gives the temp file to write ``target``'s content to; ``commit()`` renames
    every temp file over its target once all are written; leaving the ``with`` block without
    committing (an error, an interrupt) removes the temp files and leaves every target as it was.
    """

    def __init__(self) -> None:
        self._stack = contextlib.ExitStack()
        self._pending: list[tuple[Path, Path]] = []
        self._created: list[Path] = []

    def __enter__(self) -> StagedFiles:
        return self

    def path(self, target: str | Path, suffix: str | None = None) -> Path:
        p = check_writable(target)
        self._created += make_parents(p)
        tmp = _fresh_partial(p, suffix)
        self._pending.append((tmp, p))
        return tmp

    def commit(self) -> None:
        for tmp, p in self._pending:
            os.replace(tmp, p)
        self._pending, self._created = [], []

    def __exit__(self, *exc) -> None:
        for tmp, _ in self._pending:
            with contextlib.suppress(OSError):
                tmp.unlink()
        remove_dirs(self._created)
        self._pending, self._created = [], []


class ArrayFolder:
    """A folder of ``<name>.npy`` arrays and ``manifest.json``, built in a temporary folder beside
    ``where`` and renamed into place by :meth:`commit`: a reader sees the whole folder or none. A
    folder already at ``where`` (a damaged or stale one) is replaced; leaving the ``with`` block
    without committing removes the temporary folder."""

    def __init__(self, where: str | Path) -> None:
        self.where = Path(where)
        self.tmp: Path | None = None
        self.made: set[str] = set()  # the arrays written (save, empty)

    def open(self) -> ArrayFolder:
        """Make the temporary folder, ``.tmp-<host>-<pid>-*`` (OSError where the cache folder
        cannot be written), after removing those of dead processes on this host (killed mid-write:
        a text tower's is 243 MB)."""
        import shutil
        import tempfile

        parent = self.where.parent
        parent.mkdir(parents=True, exist_ok=True)
        for e in _of_dead_processes(parent, re.compile(re.escape(f".tmp-{_host()}-") + r"(\d+)-")):
            if e.is_dir(follow_symlinks=False):
                shutil.rmtree(e.path, ignore_errors=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{_host()}-{os.getpid()}-", dir=parent))
        return self

    def close(self) -> None:
        """Remove the temporary folder unless it was committed."""
        import shutil

        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None

    def __enter__(self) -> ArrayFolder:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def save(self, name: str, a) -> None:
        import numpy as np

        np.save(self.tmp / f"{name}.npy", np.ascontiguousarray(a), allow_pickle=False)  # one write when contiguous
        self.made.add(name)

    def empty(self, name: str, shape: tuple[int, ...], dtype):
        """A new array of the folder, memory-mapped: filled in place, it is never copied (on a
        machine whose fresh anonymous memory faults in slowly, several times faster than filling
        an array and saving it). The caller checks the free space first (:meth:`has_room`): a
        mapped page that the disk cannot hold kills the process (SIGBUS) instead of raising."""
        import numpy as np

        a = np.lib.format.open_memmap(self.tmp / f"{name}.npy", mode="w+", dtype=dtype, shape=shape)
        self.made.add(name)
        return a

    def has_room(self, nbytes: int) -> bool:
        """Whether the folder's file system has ``nbytes`` free, with a margin of 10% and 64 MiB."""
        st = os.statvfs(self.tmp)
        return st.f_bavail * st.f_frsize >= 1.1 * nbytes + (64 << 20)

    def commit(self, manifest: dict) -> Path:
        import json
        import shutil

        (self.tmp / "manifest.json").write_text(json.dumps(manifest))
        if self.where.exists():
            shutil.rmtree(self.where, ignore_errors=True)
        os.replace(self.tmp, self.where)
        self.tmp = None
        return self.where


def write_array_folder(where: str | Path, arrays: dict, manifest: dict) -> Path:
    """``where/<name>.npy`` for each of ``arrays`` and ``where/manifest.json`` (``manifest`` as
    JSON), atomically (:class:`ArrayFolder`)."""
    with ArrayFolder(where) as folder:
        for name, a in arrays.items():
            folder.save(name, a)
        return folder.commit(manifest)
