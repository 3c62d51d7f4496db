"""safetensors files: the header checked against the file before any tensor is read.

A safetensors file is an 8-byte little-endian header length, a JSON header naming each tensor's
dtype, shape and byte range, then the data. :func:`read_header` parses the header alone and
checks that every tensor's byte range lies inside the file, that its size is its shape times its
dtype's size, and that the ranges cover the data exactly. The callers then compare the shapes
with what they expect (an autoencoder's architecture, a checkpoint's Gaussian count) before they
read a tensor or build a module, so a forged header can neither make genls allocate what the
file does not hold nor name a model larger than its weights (docs/design.md, "Errors, outputs
and signals").
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from pathlib import Path

MAX_HEADER_BYTES = 100_000_000  # the safetensors library's own limit
DTYPE_SIZES = {
    "BOOL": 1,
    "U8": 1,
    "I8": 1,
    "F8_E5M2": 1,
    "F8_E4M3": 1,
    "I16": 2,
    "U16": 2,
    "F16": 2,
    "BF16": 2,
    "I32": 4,
    "U32": 4,
    "F32": 4,
    "I64": 8,
    "U64": 8,
    "F64": 8,
}
_DTYPE_NAMES = {
    "bool": "BOOL",
    "uint8": "U8",
    "int8": "I8",
    "int16": "I16",
    "float16": "F16",
    "bfloat16": "BF16",
    "int32": "I32",
    "float32": "F32",
    "int64": "I64",
    "float64": "F64",
}


@dataclass(frozen=True)
class TensorInfo:
    dtype: str  # safetensors' name: F32, I64, ...
    shape: tuple[int, ...]

    def describe(self) -> str:
        return f"{self.shape} {self.dtype}"


def dtype_name(dtype) -> str:
    """safetensors' name of a torch or numpy dtype (F32 for torch.float32 and np.float32)."""
    name = str(dtype).removeprefix("torch.")
    return _DTYPE_NAMES.get(name, name)


def read_header(path: str | Path) -> tuple[dict[str, TensorInfo], dict[str, str]]:
    """({tensor name: TensorInfo}, metadata) of the safetensors file at ``path``; reads only the
    header. Raises ValueError saying what is wrong (the caller names the file and its role)."""
    p = Path(path)
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise ValueError(f"{size} bytes, shorter than a safetensors header")
        (n,) = struct.unpack("<Q", head)
        if n > MAX_HEADER_BYTES or n > size - 8:
            raise ValueError(f"the header length {n} is more than the file's {size} bytes hold")
        raw = f.read(n)
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"the header is not JSON ({e})") from None
    if not isinstance(doc, dict):
        raise ValueError("the header is not a JSON object")
    meta = doc.pop("__metadata__", None) or {}
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise ValueError("the header's __metadata__ is not a map of strings")
    data_bytes = size - 8 - n
    tensors, ranges = {}, []
    for name, entry in doc.items():
        tensors[name] = _tensor(name, entry, data_bytes)
        ranges.append(tuple(entry["data_offsets"]))
    covered = 0
    for begin, end in sorted(ranges):
        if begin != covered:
            raise ValueError(
                f"the tensors' byte ranges {'overlap' if begin < covered else 'leave a gap'} "
                f"at byte {min(begin, covered)} of the data"
            )
        covered = end
    if covered != data_bytes:
        raise ValueError(f"the tensors cover {covered} bytes but the file holds {data_bytes} bytes of data")
    return tensors, meta


def _tensor(name: str, entry, data_bytes: int) -> TensorInfo:
    if not isinstance(entry, dict):
        raise ValueError(f"tensor {name!r}: the header entry is not an object")
    dtype, shape, offsets = entry.get("dtype"), entry.get("shape"), entry.get("data_offsets")
    if dtype not in DTYPE_SIZES:
        raise ValueError(f"tensor {name!r}: unknown dtype {dtype!r}")
    if not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise ValueError(f"tensor {name!r}: shape {shape!r} is not a list of sizes")
    if (
        not isinstance(offsets, list)
        or len(offsets) != 2
        or not all(isinstance(o, int) and not isinstance(o, bool) for o in offsets)
        or not 0 <= offsets[0] <= offsets[1] <= data_bytes
    ):
        raise ValueError(f"tensor {name!r}: byte range {offsets!r} is outside the file's {data_bytes} bytes of data")
    need = math.prod(shape) * DTYPE_SIZES[dtype]
    if need != offsets[1] - offsets[0]:
        raise ValueError(
            f"tensor {name!r}: shape {tuple(shape)} {dtype} is {need} bytes but its byte range holds "
            f"{offsets[1] - offsets[0]}"
        )
    return TensorInfo(dtype, tuple(shape))


def load_tensors(path: str | Path, names=None, framework: str = "pt") -> dict:
    """The tensors (all, or ``names``) of a file whose header :func:`read_header` accepted, as
    torch tensors (``framework="pt"``) or numpy arrays (``"np"``: torch is not imported).
    Raises ValueError when the library cannot read them."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework=framework, device="cpu") as f:
            return {k: f.get_tensor(k) for k in (f.keys() if names is None else names)}
    except (SafetensorError, OSError) as e:
        raise ValueError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
