"""Gaussian PLY files, laid out as 3D Gaussian Splatting writes them (docs/design.md, "Files").

One ``vertex`` element, float32 properties in 3DGS order::

    x y z nx ny nz f_dc_0..2 f_rest_0..(3*((d+1)^2-1)-1) opacity scale_0..2 rot_0..3

``f_rest`` is channel-major (all red coefficients, then green, then blue), opacity is stored as a
logit, scales as logs, rotations as wxyz quaternions. Language latents follow as
``lang_<level>_<i>`` (level s, m or l; i in 0..k-1). Metadata lives in ``comment genls key=value``
header lines, written only when the file carries latents: a plain 3DGS scene is written with no
comments at all, since some viewers (SIBR) reject header comments. Headers are ASCII: a value
that is not plain printable ASCII (a query in any script) is written as a JSON string with
``\\u`` escapes and decoded on reading (:func:`encode_meta_value`).

The reader checks before it allocates and where it reads: the element counts of the header
against the bytes after it, then every value (see :func:`check_values`), naming the file, the
vertex and the property (docs/design.md, "Errors, outputs and signals"). A 3D query reads only
the means, latents and metadata, through :func:`read_query_arrays`: the same checks of what it
returns, without plyfile (ten times faster on a 1M-Gaussian file).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from genls_cli.choices import LEVELS
from genls_cli.errors import GenlsError, require_file
from genls_cli.formats.atomic import atomic_path

F_REST_COUNTS = {0: 0, 9: 1, 24: 2, 45: 3}  # number of f_rest properties -> SH degree
MAX_HEADER_BYTES = 10_000  # the antimatter15 viewer reads only the first 10 KB (what genls writes)
MAX_READ_HEADER_BYTES = 1 << 20  # what genls reads: a header longer than 1 MiB is not a Gaussian PLY
# Value bounds of the reader (docs/design.md, "Errors, outputs and signals"): a log scale above
# log(float32 max) = 88.72 is an infinite scale once activated; a quaternion must have a norm
# whose square is a normal float32, as the rasterizer normalises it in float32.
MAX_LOG_SCALE = float(np.log(np.finfo(np.float32).max))
QUAT_NORM_RANGE = (1e-18, 1e18)
_PLY_SIZES = {
    "char": 1,
    "uchar": 1,
    "int8": 1,
    "uint8": 1,
    "short": 2,
    "ushort": 2,
    "int16": 2,
    "uint16": 2,
    "int": 4,
    "uint": 4,
    "int32": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}
_LANG_RE = re.compile(r"^lang_([a-z]+)_(\d+)$")
_META_KEY_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


@dataclass
class GaussianCloud:
    """Gaussians with stored (pre-activation) parameters, as numpy float32 arrays."""

    means: np.ndarray  # (N, 3)
    sh: np.ndarray  # (N, K, 3), K = (degree+1)^2, coefficient 0 is the DC term
    opacity_logits: np.ndarray  # (N,)
    log_scales: np.ndarray  # (N, 3)
    quats: np.ndarray  # (N, 4) wxyz, not necessarily normalised
    lang: dict[str, np.ndarray] = field(default_factory=dict)  # level -> (N, k)
    meta: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        shapes = {
            "means": (self.means, (n, 3)),
            "opacity_logits": (self.opacity_logits, (n,)),
            "log_scales": (self.log_scales, (n, 3)),
            "quats": (self.quats, (n, 4)),
        }
        for name, (arr, shape) in shapes.items():
            if arr.shape != shape:
                raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise ValueError(f"sh has shape {self.sh.shape}, expected ({n}, K, 3)")
        if self.sh.shape[1] not in (1, 4, 9, 16):
            raise ValueError(f"sh has {self.sh.shape[1]} coefficients; expected 1, 4, 9 or 16")
        dims = {v.shape[1] for v in self.lang.values()}
        for level, v in self.lang.items():
            if level not in LEVELS:
                raise ValueError(f"unknown language level {level!r}; expected one of {LEVELS}")
            if v.ndim != 2 or v.shape[0] != n:
                raise ValueError(f"lang[{level!r}] has shape {v.shape}, expected ({n}, k)")
        if len(dims) > 1:
            raise ValueError(f"language levels have different latent sizes {sorted(dims)}")

    @property
    def num(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return int(round(self.sh.shape[1] ** 0.5)) - 1

    @property
    def lang_dim(self) -> int:
        return next(iter(self.lang.values())).shape[1] if self.lang else 0

    @property
    def levels(self) -> tuple[str, ...]:
        return tuple(level for level in LEVELS if level in self.lang)

    def opacities(self) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self.opacity_logits))

    def scales(self) -> np.ndarray:
        return np.exp(self.log_scales)

    def colors(self) -> np.ndarray:
        """The view-independent colour of the DC term, clipped to [0, 1]."""
        from genls_cli.ops.sh import SH_C0  # here: the op layer loads torch, reading a PLY does not

        return np.clip(self.sh[:, 0, :] * SH_C0 + 0.5, 0.0, 1.0)

    def subset(self, index: np.ndarray) -> GaussianCloud:
        return GaussianCloud(
            means=self.means[index],
            sh=self.sh[index],
            opacity_logits=self.opacity_logits[index],
            log_scales=self.log_scales[index],
            quats=self.quats[index],
            lang={k: v[index] for k, v in self.lang.items()},
            meta=dict(self.meta),
        )


def rgb_to_sh_dc(rgb: np.ndarray) -> np.ndarray:
    from genls_cli.ops.sh import SH_C0  # here: the op layer loads torch, reading a PLY does not

    return (rgb - 0.5) / SH_C0


def property_names(sh_degree: int, levels: tuple[str, ...] = (), lang_dim: int = 0) -> list[str]:
    """The vertex property names genls writes, in order."""
    n_rest = 3 * ((sh_degree + 1) ** 2 - 1)
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(n_rest)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    for level in levels:
        names += [f"lang_{level}_{i}" for i in range(lang_dim)]
    return names


def vertex_table(cloud: GaussianCloud) -> tuple[list[str], np.ndarray]:
    """(property names, (N, P) float32 rows): the vertex data as a PLY stores it."""
    n = cloud.num
    names = property_names(cloud.sh_degree, cloud.levels, cloud.lang_dim)
    columns = [cloud.means, np.zeros((n, 3), np.float32), cloud.sh[:, 0, :]]
    columns.append(cloud.sh[:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * (cloud.sh.shape[1] - 1)))
    columns += [cloud.opacity_logits[:, None], cloud.log_scales, cloud.quats]
    columns += [cloud.lang[level] for level in cloud.levels]
    data = np.ascontiguousarray(np.concatenate([np.asarray(c, np.float32) for c in columns], 1))
    assert data.shape[1] == len(names)
    return names, data


def write_ply(path: str | Path, cloud: GaussianCloud) -> None:
    """Write ``cloud`` atomically as a binary little-endian Gaussian PLY."""
    names, data = vertex_table(cloud)

    lines = ["ply", "format binary_little_endian 1.0"]
    if cloud.lang:
        meta = dict(cloud.meta)
        meta["lang_dim"] = str(cloud.lang_dim)
        meta["levels"] = ",".join(cloud.levels)
        for key, value in meta.items():
            if not _META_KEY_RE.match(key):
                raise ValueError(f"metadata key {key!r} cannot be stored in a PLY comment")
            lines.append(f"comment genls {key}={encode_meta_value(str(value))}")
    lines.append(f"element vertex {len(data)}")
    lines += [f"property float {name}" for name in names]
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii")
    if len(header) > MAX_HEADER_BYTES:
        raise GenlsError(
            f"{path}: its PLY header would be {len(header)} bytes, over the {MAX_HEADER_BYTES} "
            "that viewers read (metadata too long)"
        )
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header)
            f.write(data.astype("<f4", copy=False).tobytes())


def encode_meta_value(value: str) -> str:
    """A metadata value as it is written after ``key=`` in an ASCII PLY comment: as is when it is
    printable ASCII without surrounding blanks and does not start with a double quote, else as a
    JSON string (``"th\\u00e9i\\u00e8re"``). :func:`decode_meta_value` inverts it exactly."""
    plain = value.isascii() and value.isprintable() and value == value.strip() and not value.startswith('"')
    return value if plain else json.dumps(value, ensure_ascii=True)


def decode_meta_value(text: str) -> str:
    """Inverse of :func:`encode_meta_value` (a value in double quotes is a JSON string)."""
    if text.startswith('"'):
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            return text
        if isinstance(value, str):
            return value
    return text


def check_declared_sizes(p: Path) -> None:
    """Refuse a PLY whose header declares more data than the file holds, before plyfile reads it
    (it would allocate what the header declares): the element counts times the smallest row
    each can have (a list counts only its length field; an ASCII value at least 2 characters)
    must fit in the bytes after ``end_header``."""
    with open(p, "rb") as f:
        head = f.read(MAX_READ_HEADER_BYTES)
    at = head.find(b"end_header")
    if at < 0:
        if p.stat().st_size > MAX_READ_HEADER_BYTES and head.startswith(b"ply"):
            raise GenlsError(f"{p}: no end_header in the first {MAX_READ_HEADER_BYTES} bytes")
        return  # not a PLY at all: plyfile says what is wrong
    nl = head.find(b"\n", at)
    if nl < 0:
        return
    binary, elements = True, []
    for raw in head[:at].split(b"\n"):
        words = raw.decode("ascii", "replace").split()
        if len(words) >= 2 and words[0] == "format":
            binary = words[1] != "ascii"
        elif len(words) >= 3 and words[0] == "element":
            if not words[2].isdigit():
                return  # malformed: plyfile says what is wrong
            elements.append([words[1], int(words[2]), 0])
        elif len(words) >= 3 and words[0] == "property" and elements:
            kind = words[2] if words[1] == "list" else words[1]
            elements[-1][2] += _PLY_SIZES.get(kind, 1) if binary else 2
    need = sum(count * row for _, count, row in elements)
    have = p.stat().st_size - (nl + 1)
    if need > have:
        what = ", ".join(f"{count} {name} elements of {row} bytes" for name, count, row in elements if count)
        raise GenlsError(
            f"{p}: the header declares {what} ({need} bytes at least) but {have} bytes follow "
            "it (a truncated file or a forged element count)"
        )


def check_columns(p: Path, data, names: list[str], row: str = "vertex") -> None:
    """Refuse NaN or inf in any column of ``names`` and a log scale whose exp overflows
    (> MAX_LOG_SCALE), naming the first bad ``row`` (the lowest row; then the first property
    name in sort order). ``data[name]`` is the column of property ``name``."""
    bad: list[tuple[int, str, str]] = []
    for name in names:
        col = np.asarray(data[name], np.float32)
        wrong = ~np.isfinite(col)
        why = "is not finite (NaN or inf)"
        if name.startswith("scale_") and not wrong.any():
            wrong = col > MAX_LOG_SCALE
            why = f"is a log scale whose exp overflows float32 (log scales must be <= {MAX_LOG_SCALE:.2f})"
        if wrong.any():
            r = int(np.argmax(wrong))
            bad.append((r, name, f"{name} = {col[r]:g} {why}"))
    if bad:
        r, _, msg = min(bad)
        raise GenlsError(f"{p}: {row} {r}: {msg}")


def check_values(p: Path, data, names: list[str], row: str = "vertex") -> None:
    """Refuse values the float32 pipeline cannot use, naming the first bad ``row`` and property:
    NaN or inf anywhere, a log scale whose exp overflows (:func:`check_columns`), a quaternion
    whose norm is outside QUAT_NORM_RANGE. ``data[name]`` is the column of property ``name``."""
    check_columns(p, data, names, row)
    rot = np.stack([np.asarray(data[f"rot_{i}"], np.float64) for i in range(4)], 1)
    norm = np.linalg.norm(rot, axis=1)
    lo, hi = QUAT_NORM_RANGE
    wrong = (norm < lo) | (norm > hi)
    if wrong.any():
        r = int(np.argmax(wrong))
        raise GenlsError(
            f"{p}: {row} {r}: the quaternion rot_0..rot_3 has norm {norm[r]:g}; a rotation "
            f"needs a norm in [{lo:g}, {hi:g}]"
        )


def check_cloud_values(p: Path, cloud: GaussianCloud, row: str = "Gaussian") -> None:
    """:func:`check_values` for Gaussians not read from a PLY (a checkpoint's)."""
    names, data = vertex_table(cloud)
    check_values(p, {name: data[:, i] for i, name in enumerate(names)}, names, row)


GAUSSIAN_PROPERTIES = (
    "x",
    "y",
    "z",
    "f_dc_0",
    "f_dc_1",
    "f_dc_2",
    "opacity",
    "scale_0",
    "scale_1",
    "scale_2",
    "rot_0",
    "rot_1",
    "rot_2",
    "rot_3",
)


def gaussian_layout(
    p: Path, names: list[str], n: int, allow_empty: bool = False
) -> tuple[list[str], dict[str, list[str]]]:
    """The checks of a vertex element's property names (and count ``n``) that make it a Gaussian
    PLY: the required properties, f_rest properties of an SH degree 0-3 numbered from 0, at least
    one vertex unless ``allow_empty``, ``lang_<level>_<i>`` of known levels numbered from 0 with
    one latent size. Returns (the f_rest names in order, {level: its lang names in order}) with
    the levels in LEVELS order."""
    missing = [r for r in GAUSSIAN_PROPERTIES if r not in names]
    if missing:
        raise GenlsError(f"{p}: not a Gaussian PLY, missing properties {', '.join(missing)}")
    n_rest = sum(1 for name in names if name.startswith("f_rest_"))
    if n_rest not in F_REST_COUNTS:
        raise GenlsError(f"{p}: {n_rest} f_rest properties; expected 0, 9, 24 or 45 (SH degree 0-3)")
    rest_names = [f"f_rest_{i}" for i in range(n_rest)]
    if any(r not in names for r in rest_names):
        raise GenlsError(f"{p}: f_rest properties are not numbered 0..{n_rest - 1}")
    if n == 0 and not allow_empty:
        raise GenlsError(f"{p}: the PLY contains no Gaussians")

    lang_idx: dict[str, list[int]] = {}
    for name in names:
        m = _LANG_RE.match(name)
        if m:
            level, i = m.group(1), int(m.group(2))
            if level not in LEVELS:
                raise GenlsError(f"{p}: property {name!r} names unknown level {level!r} (expected s, m, l)")
            lang_idx.setdefault(level, []).append(i)
    lang: dict[str, list[str]] = {}
    for level in LEVELS:
        if level not in lang_idx:
            continue
        idx = sorted(lang_idx[level])
        if idx != list(range(len(idx))):
            raise GenlsError(f"{p}: lang_{level}_* properties are not numbered 0..{len(idx) - 1}")
        lang[level] = [f"lang_{level}_{i}" for i in idx]
    dims = {len(v) for v in lang.values()}
    if len(dims) > 1:
        raise GenlsError(f"{p}: language levels have different latent sizes {sorted(dims)}")
    return rest_names, lang


def genls_meta(p: Path, comments: list[str], lang_dim: int) -> dict[str, str]:
    """The ``genls key=value`` header comments (each comment as plyfile gives it: the text after
    ``comment ``), refusing a ``lang_dim`` that is not the file's latent size (0: no latents)."""
    meta: dict[str, str] = {}
    for comment in comments:
        parts = comment.split(None, 1)
        if len(parts) == 2 and parts[0] == "genls" and "=" in parts[1]:
            key, value = parts[1].split("=", 1)
            meta[key.strip()] = decode_meta_value(value.strip())
    if lang_dim and "lang_dim" in meta and meta["lang_dim"] != str(lang_dim):
        raise GenlsError(f"{p}: header says lang_dim={meta['lang_dim']} but the file has {lang_dim} latent channels")
    return meta


def read_ply(path: str | Path, allow_empty: bool = False) -> GaussianCloud:
    """Read a Gaussian PLY written by genls, 3DGS or a compatible tool.

    Every problem with the file raises GenlsError naming the file and what is wrong.
    """
    from plyfile import PlyData

    p = require_file(path, "PLY file")
    check_declared_sizes(p)
    try:
        ply = PlyData.read(str(p))
        vertex = ply["vertex"]
        data = vertex.data
    except KeyError:
        raise GenlsError(f"{p}: PLY has no 'vertex' element") from None
    except Exception as e:  # plyfile raises many types for malformed files
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise GenlsError(f"{p}: not a valid PLY file ({msg})") from None
    if len(data) != vertex.count:
        raise GenlsError(f"{p}: truncated PLY ({len(data)} of {vertex.count} vertices)")

    names = list(data.dtype.names or ())
    props = {prop.name: prop for prop in vertex.properties}
    for name in names:
        if data.dtype[name].kind != "f" or data.dtype[name].shape != ():
            raise GenlsError(
                f"{p}: property {name!r} has type {props[name].val_dtype if name in props else data.dtype[name]}"
                ", expected float"
            )
    n = len(data)
    rest_names, lang_names = gaussian_layout(p, names, n, allow_empty)

    def cols(keys: list[str]) -> np.ndarray:
        if not keys:
            return np.zeros((n, 0), np.float32)
        return np.stack([np.asarray(data[k], np.float32) for k in keys], axis=1)

    degree = F_REST_COUNTS[len(rest_names)]
    k = (degree + 1) ** 2
    sh = np.empty((n, k, 3), np.float32)
    sh[:, 0, :] = cols(["f_dc_0", "f_dc_1", "f_dc_2"])
    sh[:, 1:, :] = cols(rest_names).reshape(n, 3, k - 1).transpose(0, 2, 1)
    lang = {level: cols(keys) for level, keys in lang_names.items()}
    meta = genls_meta(p, ply.comments, next((len(v) for v in lang_names.values()), 0))

    check_values(p, data, names)
    cloud = GaussianCloud(
        means=cols(["x", "y", "z"]),
        sh=sh,
        opacity_logits=np.asarray(data["opacity"], np.float32).copy(),
        log_scales=cols(["scale_0", "scale_1", "scale_2"]),
        quats=cols(["rot_0", "rot_1", "rot_2", "rot_3"]),
        lang=lang,
        meta=meta,
    )
    return cloud


# ---------------------------------------------------------------------------- the 3D query's read

_FLOAT_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8"}
_CHUNK_BYTES = 1 << 22  # rows read at a time: a few MB stay in cache while their columns are copied out


NONFINITE_OPACITY = "_nonfinite_opacity"  # QueryArrays.meta key (not a header entry): how many opacities are not finite


class QueryArrays(NamedTuple):
    """What a 3D query reads of a language PLY (:func:`read_query_arrays`)."""

    num: int
    means: np.ndarray  # (N, 3) float32
    lang: dict[str, np.ndarray]  # level -> (N, k) float32, levels in LEVELS order
    meta: dict[str, str]


@dataclass
class _PlainHeader:
    offset: int  # of the vertex data
    count: int
    properties: list[tuple[str, str]]  # (name, numpy dtype), in file order
    comments: list[str]  # as plyfile gives them (the text after "comment "), before the element


def _plain_header(p: Path) -> _PlainHeader | None:
    """The header of a binary little-endian PLY whose one element is ``vertex`` with float or
    double scalar properties only (what genls, 3DGS and most tools write), read line for line
    the way plyfile reads it; None for any other header (read_ply then reads the file)."""
    with open(p, "rb") as f:
        head = f.read(MAX_READ_HEADER_BYTES)
    if not head.startswith(b"ply\n"):
        return None
    at = head.find(b"\nend_header\n")
    if at < 0:
        return None
    try:
        lines = head[4:at].decode("ascii").split("\n")
    except UnicodeDecodeError:
        return None
    fmt, count, props, comments = None, None, [], []
    for raw in lines:
        line = raw.strip()
        keyword = line.split(None, 1)[0] if line else ""
        fields = line[len(keyword) + 1 :].strip().split()
        if keyword == "comment":
            if count is None:
                comments.append(line[len(keyword) + 1 :])
        elif keyword == "format" and fmt is None and count is None:
            fmt = fields
        elif keyword == "element" and count is None and fmt is not None:
            if len(fields) != 2 or fields[0] != "vertex" or not fields[1].isdigit():
                return None
            count = int(fields[1])
        elif keyword == "property" and count is not None:
            if len(fields) != 2 or fields[0] not in _FLOAT_TYPES:
                return None
            props.append((fields[1], _FLOAT_TYPES[fields[0]]))
        else:
            return None  # an empty line, obj_info, a second element, a list or integer property ...
    if fmt != ["binary_little_endian", "1.0"] or count is None or len({n for n, _ in props}) != len(props):
        return None
    return _PlainHeader(at + len(b"\nend_header\n"), count, props, comments)


def _read_columns(p: Path, head: _PlainHeader, groups: list[list[str]], outs: list | None = None) -> list[np.ndarray]:
    """Float32 (N, len(g)) arrays of the property columns of each group ``g``, read in chunks of
    rows into ``outs`` (new arrays by default); a run of properties adjacent in the file and of
    one type is copied as one block."""
    dtype = np.dtype([(name, t) for name, t in head.properties])
    where = {name: (i, dtype.fields[name][1], np.dtype(t)) for i, (name, t) in enumerate(head.properties)}
    n, row = head.count, dtype.itemsize
    outs = [np.empty((n, len(g)), np.float32) for g in groups] if outs is None else outs
    runs = []  # (out, first column, columns, byte offset in a row, type)
    for out, g in zip(outs, groups):
        j = 0
        while j < len(g):
            i, off, t = where[g[j]]
            m = 1
            while j + m < len(g) and where[g[j + m]][0] == i + m and where[g[j + m]][2] == t:
                m += 1
            runs.append((out, j, m, off, t))
            j += m
    rows = max(1, _CHUNK_BYTES // row)
    buf = np.empty(min(rows, n) * row, np.uint8)
    # a double beyond float32 becomes inf here, which read_query_arrays then reports as read_ply does
    with open(p, "rb", buffering=0) as f, np.errstate(over="ignore"):
        f.seek(head.offset)
        for s in range(0, n, rows):
            c = min(rows, n - s)
            view, got = memoryview(buf)[: c * row], 0
            while got < len(view):  # the file shrank since check_declared_sizes if a read comes back empty
                more = f.readinto(view[got:])
                if not more:
                    raise GenlsError(f"{p}: truncated PLY ({s + got // row} of {n} vertices)")
                got += more
            for out, j, m, off, t in runs:
                out[s : s + c, j : j + m] = np.ndarray((c, m), t, buf, off, (row, t.itemsize))
    return outs


def read_query_arrays(path: str | Path, alloc: Callable | None = None) -> QueryArrays:
    """The means, the latents of each level and the genls metadata of a language PLY: what a 3D
    query reads (the PLY sidecar, :mod:`genls_cli.formats.sidecar`), ten times faster than
    :func:`read_ply` on a 1M-Gaussian file.

    A binary little-endian PLY whose one element is ``vertex`` with float or double scalar
    properties is read here, without plyfile: the header line by line, then the columns it
    returns, chunk by chunk. It gets the same checks as read_ply, by the same functions: the
    declared sizes (:func:`check_declared_sizes`), the property names (:func:`gaussian_layout`),
    the header's lang_dim (:func:`genls_meta`) and finite values (:func:`check_columns`), the
    last for the columns returned only: the SH, opacity, scale and rotation values a 3D query
    never reads are not checked here, and read_ply checks them when the full cloud is needed
    (``LangField.cloud``, e.g. ``genls query -o``). Any other PLY (ASCII, big endian, integer
    or list properties, more elements ...) goes through read_ply, errors included.

    ``alloc(name, shape)`` gives the float32 arrays the means ("means") and the latents
    ("lang_<level>") are read into (the sidecar's memory-mapped files: filled in place, never
    copied); by default new arrays.
    """
    p = require_file(path, "PLY file")
    head = _plain_header(p)
    if head is None:
        cloud = read_ply(p)
        return QueryArrays(cloud.num, cloud.means, dict(cloud.lang), dict(cloud.meta))
    check_declared_sizes(p)
    names = [name for name, _ in head.properties]
    _, lang_names = gaussian_layout(p, names, head.count)
    meta = genls_meta(p, head.comments, next((len(v) for v in lang_names.values()), 0))
    groups = [["x", "y", "z"], *lang_names.values()]
    n = head.count
    make = alloc or (lambda name, shape: np.empty(shape, np.float32))
    outs = [make("means", (n, 3)), np.empty((n, 1), np.float32)]
    outs += [make(f"lang_{lv}", (n, len(g))) for lv, g in lang_names.items()]
    means, opacity, *latents = _read_columns(p, head, [groups[0], ["opacity"], *groups[1:]], outs)
    arrays = [means, *latents]
    if not all(np.isfinite(a).all() for a in arrays):
        check_columns(
            p,
            {name: a[:, j] for g, a in zip(groups, arrays) for j, name in enumerate(g)},
            [name for g in groups for name in g],
        )
    bad = int((~np.isfinite(opacity)).sum())
    if bad:  # a 3D query does not need opacities, but the file is damaged: open_language_field says so
        meta = {**meta, NONFINITE_OPACITY: str(bad)}
    return QueryArrays(head.count, means, dict(zip(lang_names, latents)), meta)
