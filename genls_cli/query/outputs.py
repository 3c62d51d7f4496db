"""Query outputs: LERF's localization point, heatmap and mask images, file names (2D and 3D)."""

from __future__ import annotations

import unicodedata
from pathlib import Path

import numpy as np

LOCALIZATION_FILTER = 30  # LERF: a 30x30 mean filter before the argmax


def localization_point(rel_by_level: dict[str, np.ndarray], size: int = LOCALIZATION_FILTER) -> dict:
    """LERF's localization over levels, by the rule the evaluation scores with
    (:func:`genls_cli.query.map_filters.best_smoothed_level`: LangSplat's 30x30 mean with reflected
    borders, as :func:`genls_cli.evaluation.lerf.localize`): the level whose smoothed relevancy has
    the highest maximum (ties as :mod:`genls_cli.ties` breaks them, within
    :func:`~genls_cli.query.map_filters.tie_tolerance`). The pixels tied with that maximum are its
    ``ties`` (the smoothed map has plateaus wherever the window covers a whole small region), and
    one point is reported: among the tied pixels those whose raw relevancy is within the same
    tolerance of the highest, the first in row-major order. Returns {"level", "point": [x, y] (pixel centre),
    "ties", "ties_bbox": [x0, y0, x1, y1], "smoothed_max", "per_level"}."""
    import torch

    from genls_cli.query.map_filters import best_smoothed_level, tie_tolerance, tied_pixels
    from genls_cli.ties import first_best

    names = list(rel_by_level)
    stack = torch.from_numpy(np.stack([np.asarray(rel_by_level[lv], np.float32) for lv in names]))
    filtered, level, best_val = best_smoothed_level(stack, size)
    best = names[level]
    tied = tied_pixels(filtered[level], size)
    raw = np.where(tied, rel_by_level[best], -np.inf)
    y, x = np.unravel_index(first_best(raw, tie_tolerance(size)), raw.shape)
    ys, xs = np.nonzero(tied)
    maxima = filtered.amax(dim=(-2, -1)).tolist()
    return {
        "level": best,
        "point": [float(x) + 0.5, float(y) + 0.5],
        "ties": int(tied.sum()),
        "ties_bbox": [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())],
        "smoothed_max": round(best_val, 6),
        "per_level": {lv: round(m, 6) for lv, m in zip(names, maxima)},
    }


def heatmap_rgb(rel: np.ndarray) -> np.ndarray:
    """(H, W) relevancy in [0, 1] -> (H, W, 3) uint8 RGB with the turbo colormap (absolute scale,
    so heatmaps of different views and queries compare)."""
    import cv2

    u8 = np.clip(np.round(rel * 255.0), 0, 255).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)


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
