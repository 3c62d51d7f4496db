"""The one check of a command's outputs against what it reads (docs/design.md, "Errors, outputs
and signals").

Every command that writes calls :func:`check_outputs` with its output files and folders before
any work. An output is refused (one ``genls: error:`` line, nothing written) when it

* is a file the command reads: the same resolved path (symlinks and ``..`` resolved) or, for an
  existing file, the same inode (a hard link);
* lies in (or is) a scene's input folder: ``images*/``, ``sparse/``, ``language_features/``,
  ``label/`` or ``segmentations/`` of a scene root (a folder holding ``sparse/``,
  ``transforms.json``, ``transforms_train.json`` or ``language_features/``), or a folder given
  in ``protect`` (an input folder of the command);
* is the same file as another output of the command;
* cannot be written (see :func:`genls_cli.formats.atomic.check_writable`).
"""

from __future__ import annotations

import fnmatch
import os
from collections.abc import Iterable
from pathlib import Path

from genls_cli.errors import GenlsError
from genls_cli.formats.atomic import check_dir_writable, check_writable

SCENE_INPUT_DIRS = ("images*", "sparse", "language_features", "label", "segmentations")
SCENE_MARKERS = ("sparse", "transforms.json", "transforms_train.json", "language_features")


def _real(p: str | Path) -> Path:
    return Path(os.path.realpath(os.path.abspath(p)))


def _inode(p: Path) -> tuple[int, int] | None:
    try:
        st = os.stat(p)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def is_scene_root(d: Path) -> bool:
    return any((d / m).exists() for m in SCENE_MARKERS)


def scene_input_dir(path: Path) -> Path | None:
    """The scene input folder that ``path`` (already resolved) lies in or is, if any."""
    for d in (path, *path.parents):
        if any(fnmatch.fnmatchcase(d.name, pat) for pat in SCENE_INPUT_DIRS) and is_scene_root(d.parent):
            return d
    return None


def _within(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def check_outputs(
    files: Iterable[str | Path | None] = (),
    dirs: Iterable[str | Path | None] = (),
    reads: Iterable[str | Path | None] = (),
    protect: Iterable[str | Path | None] = (),
    own: Iterable[str | Path] = (),
) -> None:
    """Refuse outputs that would overwrite an input (see the module docstring). ``files`` are
    output files, ``dirs`` output folders (files are written inside), ``reads`` the files the
    command reads, ``protect`` its input folders, ``own`` the scene folders the command exists to
    write (preprocess: language_features/). ``None`` entries are ignored."""
    owned = {_real(d) for d in own}
    read_list = [Path(r) for r in reads if r is not None]
    read_real = {_real(r): r for r in read_list}
    read_ino = {ino: r for r in read_list if (ino := _inode(r)) is not None}
    guarded = [(_real(d), Path(d)) for d in protect if d is not None and Path(d).is_dir()]
    seen: dict[Path, Path] = {}
    outs = [(Path(f), True) for f in files if f is not None] + [(Path(d), False) for d in dirs if d is not None]
    for out, is_file in outs:
        real = _real(out)
        src = read_real.get(real)
        if src is None and out.exists():
            src = read_ino.get(_inode(out))
        if src is not None:
            same = "" if str(src) == str(out) else f" ({src})"
            raise GenlsError(
                f"{out}: is an input of this command{same}; refusing to overwrite it, choose another output path"
            )
        for d_real, d in guarded:
            if _within(real, d_real):
                raise GenlsError(f"{out}: inside the input folder {d}; write outputs elsewhere")
        inside = scene_input_dir(real)
        if inside is not None and inside not in owned:
            raise GenlsError(f"{out}: inside the scene's input folder {inside}; write outputs elsewhere")
        if real in seen:
            raise GenlsError(f"{out}: given for two outputs (also as {seen[real]}); choose distinct paths")
        seen[real] = out
        if is_file:
            check_writable(out)
        else:
            check_dir_writable(out)
