"""NumPy ``.npy`` files and ``.npz`` archives read with their sizes checked first.

``np.load`` allocates the array an ``.npy`` header declares before it reads a byte of data, so a
header claiming 10^12 rows asks for terabytes. These readers parse the header with
:mod:`numpy.lib.format` (nothing loaded), then check, before anything is allocated, that

* the dtype is one of the expected kinds, the array has the expected number of dimensions and
  its sizes are within the reader's bounds;
* the bytes the shape declares (elements x item size) are exactly the bytes the file holds after
  the header: the file's size for an ``.npy``, the member's size for an ``.npz`` member;
* an ``.npz`` member is stored or deflated (as numpy writes it) and its declared uncompressed size
  is one deflate can reach from its compressed size (at most 1032:1), so the zip directory cannot
  promise more than the archive holds either.

A problem is a GenlsError naming the file and the array (see docs/design.md, "Errors, outputs and
signals").
"""

from __future__ import annotations

import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from genls_cli.errors import GenlsError

# deflate's best case: a 258-byte match coded in 2 bits, so at most 1032 output bytes per input
# byte (plus a small constant for the stream's framing).
_DEFLATE_MAX_RATIO = 1032
_ZIP_METHODS = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflated"}


@dataclass(frozen=True)
class ArraySpec:
    """What an array must be: dtype kinds (numpy ``dtype.kind`` letters), number of dimensions and
    optional bounds on its sizes."""

    kinds: str  # e.g. "f" (floats), "iu" (integers)
    ndim: int
    max_shape: tuple[int | None, ...] = ()  # per dimension, None: bounded by the file's size only

    def describe(self) -> str:
        names = {"f": "floats", "i": "integers", "u": "integers", "b": "booleans", "U": "text"}
        return " or ".join(dict.fromkeys(names.get(k, k) for k in self.kinds))


@dataclass(frozen=True)
class NpyHeader:
    shape: tuple[int, ...]
    dtype: np.dtype
    fortran_order: bool
    header_bytes: int  # magic + header: where the data starts

    @property
    def data_bytes(self) -> int:
        return int(np.prod(self.shape, dtype=object)) * self.dtype.itemsize


def read_npy_header(fh: BinaryIO, where: str) -> NpyHeader:
    """The header of the ``.npy`` stream ``fh`` (positioned at its start); ``where`` names it in
    errors. Reads only the header."""
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
    except (ValueError, EOFError, OSError, SyntaxError) as e:
        raise GenlsError(f"{where}: not a NumPy array ({_first_line(e)})") from None
    return NpyHeader(tuple(int(s) for s in shape), np.dtype(dtype), bool(fortran), int(fh.tell()))


def _check(h: NpyHeader, spec: ArraySpec, available: int, where: str) -> None:
    if h.dtype.hasobject or h.dtype.fields is not None or h.dtype.kind not in spec.kinds:
        raise GenlsError(f"{where}: dtype {h.dtype}, expected {spec.describe()}")
    if len(h.shape) != spec.ndim:
        raise GenlsError(f"{where}: shape {h.shape} has {len(h.shape)} dimensions, expected {spec.ndim}")
    for axis, (size, bound) in enumerate(zip(h.shape, spec.max_shape)):
        if bound is not None and size > bound:
            raise GenlsError(f"{where}: shape {h.shape}: size {size} along axis {axis} is over genls' bound {bound}")
    if h.data_bytes != available:
        raise GenlsError(
            f"{where}: the header declares shape {h.shape} {h.dtype} ({h.data_bytes} bytes) but "
            f"the file holds {available} bytes of data (truncated or a forged header)"
        )


def npy_file_header(path: str | Path, spec: ArraySpec, what: str = "array") -> NpyHeader:
    """The header of the ``.npy`` file at ``path``, checked against ``spec`` and the file's size."""
    p = Path(path)
    where = f"{p}: {what}" if what else str(p)
    try:
        with open(p, "rb") as fh:
            h = read_npy_header(fh, where)
        size = p.stat().st_size
    except OSError as e:
        raise GenlsError(f"{where}: unreadable ({_first_line(e)})") from None
    _check(h, spec, size - h.header_bytes, where)
    return h


def load_npy(path: str | Path, spec: ArraySpec, what: str = "array") -> np.ndarray:
    """Read an ``.npy`` file after checking its header (:func:`npy_file_header`)."""
    npy_file_header(path, spec, what)
    try:
        return np.load(Path(path), allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise GenlsError(f"{path}: {what}: unreadable ({_first_line(e)})") from None


def npz_headers(path: str | Path, specs: Mapping[str, ArraySpec]) -> dict[str, NpyHeader]:
    """Check the members ``specs`` names in the ``.npz`` at ``path``; returns their headers.

    A missing member, an unreadable archive, a wrong dtype or dimension count, or a size the
    archive does not hold is a GenlsError naming the file and the member."""
    p = Path(path)
    try:
        with zipfile.ZipFile(p) as zf:
            return {name: _member_header(p, zf, name, spec) for name, spec in specs.items()}
    except zipfile.BadZipFile as e:
        raise GenlsError(f"{p}: not an .npz archive ({_first_line(e)})") from None
    except OSError as e:
        raise GenlsError(f"{p}: unreadable ({_first_line(e)})") from None


def _member_header(p: Path, zf: zipfile.ZipFile, name: str, spec: ArraySpec) -> NpyHeader:
    where = f"{p}: array '{name}'"
    try:
        info = zf.getinfo(f"{name}.npy")
    except KeyError:
        raise GenlsError(f"{p}: has no array '{name}' (holds {', '.join(_members(zf)) or 'nothing'})") from None
    if info.compress_type not in _ZIP_METHODS:
        raise GenlsError(
            f"{where}: zip compression method {info.compress_type}; genls reads stored or deflated "
            "members (as numpy writes them)"
        )
    limit = (
        info.compress_size
        if info.compress_type == zipfile.ZIP_STORED
        else info.compress_size * _DEFLATE_MAX_RATIO + 1024
    )
    if info.file_size > limit:
        raise GenlsError(
            f"{where}: the zip directory declares {info.file_size} bytes, more than its "
            f"{info.compress_size} {_ZIP_METHODS[info.compress_type]} bytes can hold"
        )
    try:
        with zf.open(info) as fh:
            h = read_npy_header(fh, where)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, zlib.error) as e:
        raise GenlsError(f"{where}: unreadable ({_first_line(e)})") from None
    _check(h, spec, info.file_size - h.header_bytes, where)
    return h


def load_npz(path: str | Path, specs: Mapping[str, ArraySpec]) -> dict[str, np.ndarray]:
    """The arrays ``specs`` names from the ``.npz`` at ``path``, each checked (see
    :func:`npz_headers`) before it is read."""
    p = Path(path)
    npz_headers(p, specs)
    try:
        with np.load(p, allow_pickle=False) as z:
            return {name: z[name] for name in specs}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError, zlib.error) as e:
        raise GenlsError(f"{p}: unreadable ({_first_line(e)})") from None


def _members(zf: zipfile.ZipFile) -> list[str]:
    return [n[:-4] for n in zf.namelist() if n.endswith(".npy")]


def _first_line(e: BaseException) -> str:
    s = str(e).strip()
    return s.splitlines()[0] if s else type(e).__name__
