"""Safe loading of PyTorch checkpoints written by other projects (docs/design.md, "Importing
LangSplat-family results").

``torch.load(weights_only=True, map_location="cpu", mmap=True)`` and nothing else: the restricted
unpickler rebuilds tensors, parameters and plain containers only, so a file that needs a class
is refused instead of run; ``mmap`` maps the tensors' storages from the file rather than reading
them, so a checkpoint cannot make genls allocate more than the file holds before its shapes are
checked. That needs torch.save's zip format (PyTorch >= 1.6); the legacy format is refused.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from genls_cli.errors import GenlsError, require_file

_GLOBAL = re.compile(r"Unsupported global: GLOBAL ([\w.]+)")


def load_torch_file(path: str | Path, what: str = "checkpoint") -> Any:
    """The object a ``torch.save`` file holds (tensors on the CPU, mapped from the file), or a
    one-line GenlsError naming the file: missing, empty, not a zip-format torch file, truncated
    or corrupt, or needing more than weights (an arbitrary class) to load."""
    p = require_file(path, what)
    with open(p, "rb") as f:
        head = f.read(4)
    if not head:
        raise GenlsError(f"{p}: an empty file, not a {what}")
    if head[:1] == b"\x80":
        raise GenlsError(
            f"{p}: a {what} in PyTorch's legacy (pre-1.6) pickle format, which genls does not read "
            "(its tensors cannot be mapped, only unpickled); load and torch.save it again with a current PyTorch"
        )
    if head != b"PK\x03\x04":
        raise GenlsError(f"{p}: not a PyTorch {what} (torch.save writes a zip archive)")
    import zipfile

    try:  # the central directory and every member's extent, before torch maps anything
        with zipfile.ZipFile(p) as z:
            size = p.stat().st_size
            if any(i.header_offset + i.compress_size > size for i in z.infolist()):
                raise zipfile.BadZipFile("a member runs past the end of the file")
    except (zipfile.BadZipFile, OSError, ValueError) as e:
        raise GenlsError(f"{p}: a truncated or corrupt {what} ({e})") from None
    import torch

    try:
        return torch.load(p, map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError, EOFError, ... for bad files
        text = str(e)
        cls = _GLOBAL.search(text)
        if cls:
            raise GenlsError(
                f"{p}: loading it needs the class {cls.group(1)}; genls loads weights only "
                "(tensors and plain containers) and never unpickles arbitrary objects"
            ) from None
        if "weights only load failed" in text.lower():
            raise GenlsError(
                f"{p}: holds objects other than tensors and plain containers; genls loads weights only"
            ) from None
        first = text.strip().splitlines()[0] if text.strip() else type(e).__name__
        if "central directory" in first or "zip archive" in first:
            first = "truncated or corrupt zip archive"
        elif "not resizable" in first or "out of bounds for storage" in first:
            first = "a tensor claims more data than the file holds: truncated or forged"
        raise GenlsError(f"{p}: unreadable {what} ({first[:200]})") from None
