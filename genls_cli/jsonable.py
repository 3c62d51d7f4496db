"""The one conversion of numpy values and paths to JSON values (torch- and numpy-free at import)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def json_default(o: Any):
    """``json.dumps(default=...)`` for files genls writes: numpy scalars and arrays, paths;
    anything else raises TypeError (metadata must not silently become a string)."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def json_default_report(o: Any):
    """``json_default`` for ``--json`` reports: anything else is printed as its ``str``."""
    try:
        return json_default(o)
    except TypeError:
        return str(o)
