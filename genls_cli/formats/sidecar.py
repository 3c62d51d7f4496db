"""A memory-mapped sidecar of a language PLY: the arrays a 3D query reads, as raw ``.npy`` files.

Parsing a 1M-Gaussian PLY (420 MB, 110 float properties a vertex) costs seconds on every call;
a 3D query needs only the means (N, 3), the latents of each level (N, k) and the header
metadata. The first read of a PLY goes through :func:`genls_cli.formats.ply.read_query_arrays`
(read_ply's checks of those columns and of the header, without plyfile: about 0.15 s for 1M
Gaussians) straight into ``FOLDER/<key>/``'s memory-mapped ``.npy`` files (contiguous float32;
no second pass writes them: 0.32 CPU-s instead of 0.45-0.60 for the 1M-Gaussian tiled lift
field, AMD EPYC Zen 3); later reads ``np.load(mmap_mode="r")`` them (milliseconds).

Key, and why it is safe: sha256 of (resolved path, device, inode, size, mtime_ns, ctime_ns).
Any write to the file's content changes its ctime, and ctime cannot be set back from user space
(``os.utime`` restores mtime but bumps ctime), so a file rewritten in place with the same size
and its old mtime gets a new key; a file replaced by rename has a new inode. On top of that the
manifest records a blake2b digest of the header and of 17 blocks spread over the file, checked
on every load (about 70 KB read), for filesystems with coarse or unreliable ctime. A sidecar
whose manifest or arrays do not load, or whose shapes or digest disagree, is ignored and
rebuilt; one that cannot be written only costs the parse next time.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

VERSION = 1
_BLOCK = 4096
_BLOCKS = 16
_HEAD = 65536


@dataclass
class Sidecar:
    path: Path  # the PLY
    folder: Path | None  # where the arrays live (None: not stored)
    num: int
    means: np.ndarray  # (N, 3) float32, read-only
    lang: dict[str, np.ndarray]  # level -> (N, k) float32, read-only
    meta: dict[str, str]
    cached: bool  # loaded from an existing sidecar

    @property
    def levels(self) -> tuple[str, ...]:
        return tuple(self.lang)

    @property
    def lang_dim(self) -> int:
        return next(iter(self.lang.values())).shape[1] if self.lang else 0


def stat_key(path: Path) -> str:
    st = os.stat(path)
    ident = f"v{VERSION}|{Path(path).resolve()}|{st.st_dev}|{st.st_ino}|{st.st_size}|{st.st_mtime_ns}|{st.st_ctime_ns}"
    return hashlib.sha256(ident.encode()).hexdigest()[:32]


def partial_digest(path: Path) -> str:
    """blake2b of the first 64 KiB and of 17 blocks of 4 KiB spread evenly to the end."""
    size = os.path.getsize(path)
    h = hashlib.blake2b(digest_size=16)
    h.update(str(size).encode())
    with open(path, "rb") as f:
        h.update(f.read(_HEAD))
        for i in range(_BLOCKS + 1):
            off = max(0, (size - _BLOCK) * i // _BLOCKS)
            f.seek(off)
            h.update(f.read(_BLOCK))
    return h.hexdigest()


def load_sidecar(ply: str | Path, folder: str | Path | None) -> Sidecar:
    """The PLY's sidecar from ``folder`` when present and valid, else built from the PLY (and
    stored there unless ``folder`` is None). PLY errors are read_query_arrays' GenlsErrors (those
    of read_ply)."""
    ply = Path(ply)
    if folder is not None:
        where = Path(folder) / stat_key(ply)
        try:
            return _load(ply, where)
        except (OSError, ValueError, KeyError, TypeError):
            pass  # absent, damaged or stale: rebuilt below
    from genls_cli.formats.atomic import ArrayFolder
    from genls_cli.formats.ply import read_query_arrays

    if folder is None:
        return _built(ply, *read_query_arrays(ply))
    out = ArrayFolder(Path(folder) / stat_key(ply))
    try:
        out.open()
    except OSError:
        return _built(ply, *read_query_arrays(ply))  # an unwritable cache only costs the parse next time
    try:
        # the arrays are a subset of the PLY's columns, in float32: its size bounds theirs
        if not out.has_room(os.path.getsize(ply)):
            return _built(ply, *read_query_arrays(ply))
        # read straight into the sidecar's memory-mapped files (no second pass to write them)
        car = _built(ply, *read_query_arrays(ply, lambda name, shape: out.empty(name, shape, np.float32)))
        try:
            arrays = {"means": car.means, **{f"lang_{lv}": v for lv, v in car.lang.items()}}
            for name, a in arrays.items():
                if name not in out.made:  # a PLY read_ply read (not in place): written now
                    out.save(name, np.asarray(a, np.float32))
            car.folder = out.commit(_manifest(car))
        except OSError:
            pass  # the arrays stay mapped (their files unlinked below): only not stored
        return car
    finally:
        out.close()  # the temporary folder, unless committed


def _built(ply: Path, num, means, lang, meta) -> Sidecar:
    for a in (means, *lang.values()):
        a.flags.writeable = False  # as a loaded sidecar's
    return Sidecar(ply, None, num, means, lang, meta, False)


def _load(ply: Path, where: Path) -> Sidecar:
    doc = json.loads((where / "manifest.json").read_text())
    if doc.get("version") != VERSION or doc.get("digest") != partial_digest(ply):
        raise ValueError("stale sidecar")
    n, k = int(doc["num"]), int(doc["lang_dim"])
    means = np.load(where / "means.npy", mmap_mode="r", allow_pickle=False)
    lang = {lv: np.load(where / f"lang_{lv}.npy", mmap_mode="r", allow_pickle=False) for lv in doc["levels"]}
    if means.shape != (n, 3) or means.dtype != np.float32:
        raise ValueError("means")
    for v in lang.values():
        if v.shape != (n, k) or v.dtype != np.float32:
            raise ValueError("latents")
    return Sidecar(ply, where, n, means, lang, {str(a): str(b) for a, b in doc["meta"].items()}, True)


def _manifest(car: Sidecar) -> dict:
    return {
        "version": VERSION,
        "ply": str(car.path.resolve()),
        "digest": partial_digest(car.path),
        "num": car.num,
        "lang_dim": car.lang_dim,
        "levels": list(car.lang),
        "meta": car.meta,
    }
