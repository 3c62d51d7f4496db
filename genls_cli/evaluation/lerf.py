"""LERF-OVS scores of one (frame, label) pair from its per-level relevancy maps.

Both functions take ``relevancy`` as an (L, H, W) tensor: one map per language level, in level
order (s, m, l; ties between levels go to the first). They follow LangSplat's
``eval/evaluate_iou_loc.py`` (see :mod:`genls_cli.query.map_filters` for the filters).

Localization (:func:`localize`)
    per level, the ``mean_size`` x ``mean_size`` mean of the relevancy; the level with the highest
    maximum; *all* pixels equal to that maximum; a hit when any of them lies inside any of the
    label's boxes, inclusive on all four sides, a pixel (row i, column j) being the point
    x = j, y = i (LangSplat compares integer pixel indices with the box corners). "Equal" and
    "highest" follow :mod:`genls_cli.ties`: values within
    :func:`~genls_cli.query.map_filters.tie_tolerance` of the maximum are tied (LangSplat's exact
    float equality depends on the CPU's rounding), levels in level order.

IoU (:func:`lerf_iou`)
    per level s = 0.5 (mean + raw); the level with the highest max(s); on that level
    p = clip(2 (s - min) / (max - min + 1e-9) - 1, 0, 1), mask = p > ``threshold`` (0.4),
    then the majority filter (7); IoU = |mask ∧ gt| / |mask ∨ gt| with gt the union of the
    label's polygons.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from genls_cli.query.map_filters import (
    best_smoothed_level,
    majority_filter,
    mean_filter,
    minmax_normalize,
    tie_tolerance,
    tied_pixels,
)
from genls_cli.ties import first_best

MEAN_SIZE = 30
SMOOTH_SIZE = 7
MASK_THRESHOLD = 0.4

Box = tuple[float, float, float, float]


@dataclass
class Localization:
    hit: bool
    level: int  # index into the levels of the relevancy stack
    score: float  # the chosen level's maximum of the mean-filtered relevancy
    points: torch.Tensor  # (P, 2) int64 (x, y) of every pixel equal to that maximum
    filtered: torch.Tensor  # (H, W) the chosen level's mean-filtered relevancy


@dataclass
class IoUResult:
    iou: float
    level: int
    score: float  # the chosen level's maximum of 0.5 (mean + raw)
    mask: torch.Tensor  # (H, W) bool, the predicted mask after the majority filter
    heat: torch.Tensor  # (H, W) the chosen level's 0.5 (mean + raw)


def _check(relevancy: torch.Tensor) -> torch.Tensor:
    rel = torch.as_tensor(relevancy)
    if rel.ndim != 3 or rel.shape[0] < 1:
        raise ValueError(f"relevancy must be (levels, H, W), got {tuple(rel.shape)}")
    return rel.to(torch.float32)


def points_in_boxes(points: torch.Tensor, boxes: Sequence[Box]) -> bool:
    """Whether any (x, y) point lies in any box [x1, y1, x2, y2] (corners in any order), inclusive."""
    if len(points) == 0 or len(boxes) == 0:
        return False
    b = torch.as_tensor([list(map(float, bx)) for bx in boxes], dtype=torch.float64, device=points.device)
    x_lo, x_hi = torch.minimum(b[:, 0], b[:, 2]), torch.maximum(b[:, 0], b[:, 2])
    y_lo, y_hi = torch.minimum(b[:, 1], b[:, 3]), torch.maximum(b[:, 1], b[:, 3])
    x = points[:, 0:1].to(torch.float64)
    y = points[:, 1:2].to(torch.float64)
    inside = (x >= x_lo) & (x <= x_hi) & (y >= y_lo) & (y <= y_hi)  # (P, B)
    return bool(inside.any())


def localize(relevancy: torch.Tensor, boxes: Sequence[Box], mean_size: int = MEAN_SIZE) -> Localization:
    """LERF-OVS localization of one label (see the module docstring)."""
    filtered, level, score = best_smoothed_level(_check(relevancy), mean_size)
    best = filtered[level]
    rows, cols = np.nonzero(tied_pixels(best, mean_size))  # row-major
    points = torch.stack([torch.from_numpy(cols), torch.from_numpy(rows)], dim=1).to(best.device)
    return Localization(points_in_boxes(points, boxes), level, score, points, best)


def iou(pred: torch.Tensor, gt: torch.Tensor, eps: float = 0.0) -> float:
    """|pred ∧ gt| / (|pred ∨ gt| + eps); 0 / 0 is 0."""
    pred, gt = torch.as_tensor(pred).bool(), torch.as_tensor(gt).bool().to(pred.device)
    inter = int((pred & gt).sum())
    union = int((pred | gt).sum())
    return inter / (union + eps) if union + eps > 0 else 0.0


def lerf_mask(heat: torch.Tensor, threshold: float = MASK_THRESHOLD, smooth_size: int = SMOOTH_SIZE) -> torch.Tensor:
    """(H, W) 0.5 (mean + raw) -> the predicted bool mask: min-max normalise, clip(2x - 1, 0, 1)
    > threshold, majority filter."""
    p = torch.clamp(2.0 * minmax_normalize(heat) - 1.0, 0.0, 1.0)
    return majority_filter(p > threshold, smooth_size)


def lerf_iou(
    relevancy: torch.Tensor,
    gt_mask: torch.Tensor,
    mean_size: int = MEAN_SIZE,
    threshold: float = MASK_THRESHOLD,
    smooth_size: int = SMOOTH_SIZE,
) -> IoUResult:
    """LERF-OVS IoU of one label (see the module docstring)."""
    rel = _check(relevancy)
    heat = 0.5 * (mean_filter(rel, mean_size) + rel)
    scores = heat.amax(dim=(-2, -1))
    level = first_best(scores.cpu().numpy(), tie_tolerance(mean_size))
    mask = lerf_mask(heat[level], threshold, smooth_size)
    gt = torch.as_tensor(gt_mask).bool().to(mask.device)
    if gt.shape != mask.shape:
        raise ValueError(f"ground-truth mask is {tuple(gt.shape)}, relevancy is {tuple(mask.shape)}")
    return IoUResult(iou(mask, gt), level, float(scores[level]), mask, heat[level])
