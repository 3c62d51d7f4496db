"""Query outputs: LERF's localization point, heatmap and mask images, file names (2D and 3D)."""

from __future__ import annotations

import unicodedata
from pathlib import Path

import numpy as np

LOCALIZATION_FILTER = 30  # LERF: a 30x30 mean filter before the argmax


def smooth(rel: np.ndarray, size: int = LOCALIZATION_FILTER) -> np.ndarray:
    """(H, W) -> the size x size mean filter (cut to the image size), borders reflected."""
    import cv2

    h, w = rel.shape
    kx, ky = max(1, min(size, w)), max(1, min(size, h))
    return cv2.blur(np.ascontiguousarray(rel, np.float32), (kx, ky), borderType=cv2.BORDER_REFLECT_101)


def localize(rel_by_level: dict[str, np.ndarray], size: int = LOCALIZATION_FILTER) -> dict:
    """LERF's localization over levels: the level whose smoothed relevancy has the highest
    maximum, and the pixels reaching it (``ties``: the smoothed map has plateaus wherever the
    window covers a whole small region). One point is reported: among the tied pixels the one
    with the highest raw relevancy, the first in row-major order. Returns {"level", "point":
    [x, y] (pixel centre), "ties", "ties_bbox": [x0, y0, x1, y1], "smoothed_max", "per_level"}."""
    best, best_val, best_map = None, -np.inf, None
    per = {}
    for lv, rel in rel_by_level.items():
        sm = smooth(rel, size)
        m = float(sm.max())
        per[lv] = round(m, 6)
        if m > best_val:
            best, best_val, best_map = lv, m, sm
    tied = best_map >= best_val - 1e-6 * max(abs(best_val), 1e-12)
    raw = np.where(tied, rel_by_level[best], -np.inf)
    y, x = np.unravel_index(int(np.argmax(raw)), raw.shape)
    ys, xs = np.nonzero(tied)
    return {"level": best, "point": [float(x) + 0.5, float(y) + 0.5], "ties": int(tied.sum()),
            "ties_bbox": [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())],
            "smoothed_max": round(best_val, 6), "per_level": per}


def heatmap_rgb(rel: np.ndarray) -> np.ndarray:
    """(H, W) relevancy in [0, 1] -> (H, W, 3) uint8 RGB with the turbo colormap (absolute scale,
    so heatmaps of different views and queries compare)."""
    import cv2

    u8 = np.clip(np.round(rel * 255.0), 0, 255).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)


def write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    from genls_cli.errors import GenlsError
    from genls_cli.formats.atomic import atomic_path

    data = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), data):
            raise GenlsError(f"{path}: could not write image")


SLUG_BYTES = 120  # UTF-8 bytes of a query's part of a file name (file systems allow 255 per name)


def slug(text: str, taken: set[str] | None = None) -> str:
    """A file-name version of a query, unique within ``taken``: letters, marks and digits of any
    script are kept (NFC, lower case: 'Théière' -> 'théière', '赤いポット' as is); every run of
    other characters (spaces, punctuation, '/', controls) becomes '_'; at most SLUG_BYTES bytes."""
    s = unicodedata.normalize("NFC", text).lower()
    s = "".join(c if unicodedata.category(c)[0] in "LMN" else " " for c in s)
    s = "_".join(s.split())
    while len(s.encode("utf-8")) > SLUG_BYTES:
        s = s[:-1]
    s = s.strip("_") or "query"
    if taken is not None:
        base, i = s, 2
        while s in taken:
            s = f"{base}_{i}"
            i += 1
        taken.add(s)
    return s


def selection_paths(output, texts: list[str]) -> list:
    """The PLY of each query's selection: ``output`` for one query, ``OUTPUT_<query slug>.ply``
    per query for several."""
    output = Path(output)
    if len(texts) == 1:
        return [output]
    taken: set[str] = set()
    suffix = output.suffix or ".ply"
    return [output.with_name(f"{output.stem}_{slug(t, taken)}{suffix}") for t in texts]
