"""3D-OVS mIoU of one (view, class) pair: a mask from that class's relevancy alone.

LangSplat released no 3D-OVS evaluation (its issues #36, #68). genls follows the one Occam's LGS
published (``eval/evaluate_iou_3dovs.py`` and ``eval/eval_utils.py`` of Shu1L0n9/OccamLGS, run by
its ``eval_3DOVS.sh`` with ``--stability_thresh 0.4 --min_mask_size 0.005 --max_mask_size 0.9``;
the argparse defaults 0.3, 0.001, 0.95 are not what its script runs). The queried class alone
decides its mask — there is no argmax over the scene's classes.

Dynamic threshold (:func:`dynamic_threshold`), per level of the raw relevancy (no mean filter):

1. x = (r - min) / (max - min + 1e-9);
2. for t in 0.01, 0.02, ..., 0.99 (``numpy.arange(0.01, 1, 0.01)``): score(t) = mean of x over
   the pixels with x > t (0 when none), area(t) = their fraction of the image;
3. g_s = |d score / dt|, g_a = |d area / dt| (``numpy.gradient`` against t: central differences
   inside, one-sided at both ends), each median-filtered with a window of 5 (zero padding at the
   ends, as ``scipy.signal.medfilt``);
4. stable(t) = g_s < ``stability`` (0.4) and g_a < ``stability`` and
   ``min_area`` (0.005) < area(t) < ``max_area`` (0.9);
5. runs of consecutive stable thresholds at least 5 long; the LAST one wins. Its end index e is,
   as in Occam's code, the first unstable index after the run — or the last index when the run
   reaches t = 0.99; its start is s;
6. the level's threshold is (t[s] + t[e]) / 2 and its slope (score[e] - score[s]) /
   (t[e] - t[s] + 1e-9); a level without such a run gets slope 999 and threshold 0.5;
7. the level with the lowest slope wins; slopes within :func:`slope_tolerance` of the lowest are
   tied and the first of them wins (:mod:`genls_cli.ties`).

Where Occam's code asserts (no threshold at all gives an area in range) genls treats the level
as having no stable run (slope 999, threshold 0.5) instead of stopping the evaluation.

The mask is x > threshold on the chosen level, then the majority filter (7x7, LangSplat's
smoothing), and IoU = |mask ∧ gt| / (|mask ∨ gt| + 1e-9).

With a fixed threshold instead (``threshold=T``) the level is the one with the highest raw
relevancy maximum (LangSplat's level rule) and the mask is x > T on it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from genls_cli.evaluation.lerf import SMOOTH_SIZE, iou
from genls_cli.query.map_filters import majority_filter, minmax_normalize
from genls_cli.ties import first_best, sum_tolerance

STABILITY = 0.4
MIN_AREA = 0.005
MAX_AREA = 0.9
MIN_RUN = 5
NO_RUN_SLOPE = 999.0
NO_RUN_THRESHOLD = 0.5


def slope_tolerance() -> float:
    """Slopes closer than this are tied: a normalised value x = (r − min)/(max − min) is three
    float32 operations from the map (error ≤ γ_3 each), a score is a mean of such values, and a
    slope divides the difference of two scores by at least the width of a shortest run."""
    ts = thresholds()
    return 2 * sum_tolerance(3, 1.0) / float(ts[MIN_RUN - 1] - ts[0])


def thresholds() -> np.ndarray:
    """Occam's sweep, ``numpy.arange(0.01, 1, 0.01)`` (99 values)."""
    return np.arange(0.01, 1, 0.01)


@dataclass
class LevelCurve:
    scores: np.ndarray  # mean normalised relevancy above each threshold
    areas: np.ndarray  # fraction of pixels above each threshold
    stable: np.ndarray  # bool per threshold
    run: tuple[int, int] | None  # (s, e) of the chosen run, e as described in the module docstring
    slope: float
    threshold: float


@dataclass
class OvsResult:
    iou: float
    level: int
    threshold: float
    mask: torch.Tensor  # (H, W) bool after the majority filter
    normalized: torch.Tensor  # (H, W) the chosen level's min-max normalised relevancy
    curves: list[LevelCurve] = field(default_factory=list)  # empty with a fixed threshold


def curves_above(x: torch.Tensor, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each t: (mean of the values > t, or 0 when none; fraction of values > t)."""
    v = torch.sort(x.reshape(-1)).values.to(torch.float64).cpu().numpy()
    n = v.size
    le = np.searchsorted(v, ts, side="right")  # count of values <= t
    count = n - le
    csum = np.concatenate([[0.0], np.cumsum(v)])
    total = csum[-1]
    above = total - csum[le]
    with np.errstate(invalid="ignore", divide="ignore"):
        scores = np.where(count > 0, above / np.maximum(count, 1), 0.0)
    return scores, count / float(n)


def gradient(f: np.ndarray, t: np.ndarray) -> np.ndarray:
    """d f / d t on the (possibly uneven) grid t: second-order central differences inside,
    first-order one-sided differences at both ends (``numpy.gradient(f, t)``)."""
    f = np.asarray(f, np.float64)
    t = np.asarray(t, np.float64)
    out = np.empty_like(f)
    h1 = t[1:-1] - t[:-2]
    h2 = t[2:] - t[1:-1]
    out[1:-1] = (h1**2 * f[2:] - h2**2 * f[:-2] + (h2**2 - h1**2) * f[1:-1]) / (h1 * h2 * (h1 + h2))
    out[0] = (f[1] - f[0]) / (t[1] - t[0])
    out[-1] = (f[-1] - f[-2]) / (t[-1] - t[-2])
    return out


def median5(f: np.ndarray) -> np.ndarray:
    """Median over a window of 5 with two zeros padded at each end (``scipy.signal.medfilt``)."""
    p = np.concatenate([[0.0, 0.0], np.asarray(f, np.float64), [0.0, 0.0]])
    windows = np.lib.stride_tricks.sliding_window_view(p, 5)
    return np.median(windows, axis=1)


def last_stable_run(stable: np.ndarray, min_run: int = MIN_RUN) -> tuple[int, int] | None:
    """Occam's run search: the last run of >= ``min_run`` consecutive True values, as (s, e)
    with e the index just after the run, or the last index when the run reaches the end."""
    runs = []
    start = None
    n = len(stable)
    for i in range(n):
        if stable[i]:
            if start is None:
                start = i
        else:
            if start is not None and i - start >= min_run:
                runs.append((start, i))
            start = None
    if start is not None and n - start >= min_run:
        runs.append((start, n - 1))
    return runs[-1] if runs else None


def level_curve(
    x: torch.Tensor, stability: float = STABILITY, min_area: float = MIN_AREA, max_area: float = MAX_AREA
) -> LevelCurve:
    """Steps 2-6 of the dynamic threshold for one level's normalised relevancy ``x``."""
    ts = thresholds()
    scores, areas = curves_above(x, ts)
    gs = median5(np.abs(gradient(scores, ts)))
    ga = median5(np.abs(gradient(areas, ts)))
    valid = (areas > min_area) & (areas < max_area)
    stable = (gs < stability) & (ga < stability) & valid
    run = last_stable_run(stable)
    if run is None:
        return LevelCurve(scores, areas, stable, None, NO_RUN_SLOPE, NO_RUN_THRESHOLD)
    s, e = run
    slope = float((scores[e] - scores[s]) / (ts[e] - ts[s] + 1e-9))
    return LevelCurve(scores, areas, stable, run, slope, float((ts[s] + ts[e]) / 2))


def dynamic_threshold(
    relevancy: torch.Tensor, stability: float = STABILITY, min_area: float = MIN_AREA, max_area: float = MAX_AREA
) -> tuple[int, float, list[LevelCurve]]:
    """(chosen level, its threshold, every level's curve) for (L, H, W) raw relevancy."""
    norm = minmax_normalize(relevancy)
    curves = [level_curve(norm[i], stability, min_area, max_area) for i in range(norm.shape[0])]
    level = first_best([c.slope for c in curves], slope_tolerance(), lowest=True)
    return level, curves[level].threshold, curves


def ovs_iou(
    relevancy: torch.Tensor,
    gt_mask: torch.Tensor,
    threshold: float | None = None,
    smooth_size: int = SMOOTH_SIZE,
    stability: float = STABILITY,
    min_area: float = MIN_AREA,
    max_area: float = MAX_AREA,
) -> OvsResult:
    """3D-OVS IoU of one class in one view (see the module docstring); ``threshold`` None = dynamic."""
    rel = torch.as_tensor(relevancy).to(torch.float32)
    if rel.ndim != 3 or rel.shape[0] < 1:
        raise ValueError(f"relevancy must be (levels, H, W), got {tuple(rel.shape)}")
    norm = minmax_normalize(rel)
    if threshold is None:
        level, thr, curves = dynamic_threshold(rel, stability, min_area, max_area)
    else:
        maxima = rel.amax(dim=(-2, -1)).cpu().numpy()
        level, thr, curves = first_best(maxima, sum_tolerance(1, 1.0)), float(threshold), []
    mask = majority_filter(norm[level] > thr, smooth_size)
    gt = torch.as_tensor(gt_mask).bool().to(mask.device)
    if gt.shape != mask.shape:
        raise ValueError(f"ground-truth mask is {tuple(gt.shape)}, relevancy is {tuple(mask.shape)}")
    return OvsResult(iou(mask, gt, eps=1e-9), level, thr, mask, norm[level], curves)
