"""The rasterizer constants, read from ``csrc/genls_constants.h`` so that all backends share them."""

from __future__ import annotations

import re
from pathlib import Path

HEADER = Path(__file__).with_name("csrc") / "genls_constants.h"
_DEFINE = re.compile(r"^#define\s+GENLS_([A-Z0-9_]+)\s+([0-9.eE+\-f/() ]+?)\s*(//.*)?$")


def parse_header(path: Path, prefix: str = "GENLS_") -> dict[str, float]:
    """The numeric ``#define GENLS_NAME value`` lines of a header, as {NAME: value}."""
    return _parse(path.read_text())


def _parse(text: str) -> dict[str, float]:
    values = {}
    for line in text.splitlines():
        m = _DEFINE.match(line.strip())
        if not m:
            continue
        expr = m.group(2).replace("f", "").strip()
        if "/" in expr:
            num, den = expr.strip("() ").split("/")
            value = float(num) / float(den)
        else:
            value = float(expr)
        values[m.group(1)] = value
    return values


_VALUES = _parse(HEADER.read_text())
TILE_SIZE = int(_VALUES["TILE_SIZE"])
NEAR_PLANE = _VALUES["NEAR_PLANE"]
FAR_PLANE = _VALUES["FAR_PLANE"]
EPS2D = _VALUES["EPS2D"]
FOV_MARGIN = _VALUES["FOV_MARGIN"]
ALPHA_MIN = _VALUES["ALPHA_MIN"]
ALPHA_MAX = _VALUES["ALPHA_MAX"]
T_MIN = _VALUES["T_MIN"]
EXTENT_MAX = _VALUES["EXTENT_MAX"]
