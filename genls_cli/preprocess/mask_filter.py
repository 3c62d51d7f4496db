"""LangSplat's mask filter (its ``mask_nms``), vectorised: one matrix product, exact counts.

Masks are ranked by score (stability x predicted IoU), descending; ties keep the original order.
With inter = |a AND b| and the ratios r_a = inter/area_a, r_b = inter/area_b, a mask a is dropped

* if its IoU with any higher-ranked mask is > ``iou_thr`` (an IoU of 0/0, two empty masks,
  drops it too, as the NaN does in LangSplat);
* if its score is <= ``score_thr`` (when no mask passes this rule, the top 3 by rank pass it);
* if some other mask b, ranked higher or lower, has r_a >= 0.85, r_b < 0.5 and
  1 - r_a r_b > 1 - ``inner_thr``: a lies mostly inside a much larger mask. (With LangSplat's
  inner_thr 0.5 the last condition always holds under the first two.)

All pair counts come from one product of the flattened masks (int8 on the CPU, where oneDNN has
an exact int32 kernel; float32 in chunks of < 2^24 pixels elsewhere and as the fallback, exact
too), so the result is identical to LangSplat's double loop over full-resolution masks.
"""

from __future__ import annotations

INSIDE_RATIO = 0.85  # r_a >= this: a is mostly covered by b
OUTSIDE_RATIO = 0.5  # r_b < this: b is much larger than the overlap
_EXACT_F32 = 1 << 24  # integers below this add exactly in float32


def mask_filter(
    masks, scores, iou_thr: float = 0.8, score_thr: float = 0.7, inner_thr: float = 0.5, method: str = "auto"
):
    """Indices (int64, ascending: SAM's original order) of the masks LangSplat's rule keeps.

    ``masks``: (N, H, W) bool tensor (any device; the work happens there); ``scores``: (N,).
    ``method``: 'auto', 'int8' or 'float' for the pair counts (all exact; for tests).
    """
    import torch

    n = int(masks.shape[0])
    device = masks.device
    if n == 0:
        return torch.zeros(0, dtype=torch.long, device=device)
    scores = torch.as_tensor(scores, device=device).to(torch.float64).reshape(-1)
    if scores.shape[0] != n:
        raise ValueError(f"{n} masks but {scores.shape[0]} scores")

    inter = pair_intersections(masks.reshape(n, -1), method=method)  # (n, n) int64
    order = torch.sort(scores, descending=True, stable=True).indices
    inter = inter[order][:, order].to(torch.float64)
    area = inter.diagonal()
    s = scores[order]

    # IoU with every higher-ranked mask (upper triangle: row ranked above column).
    union = area[:, None] + area[None, :] - inter
    iou = inter / union  # 0/0 -> NaN, which fails "<= iou_thr" as in LangSplat
    higher = torch.ones(n, n, dtype=torch.bool, device=device).triu_(1)
    duplicate = (higher & ~(iou <= iou_thr)).any(dim=0)

    # Mostly inside another mask: r_row[a, b] = inter/area_a, r_col[a, b] = inter/area_b.
    r_row = inter / area[:, None]
    r_col = inter / area[None, :]
    inside = (r_row >= INSIDE_RATIO) & (r_col < OUTSIDE_RATIO) & (1 - r_row * r_col > 1 - inner_thr)
    inside.fill_diagonal_(False)
    nested = inside.any(dim=1)

    confident = s > score_thr
    if not bool(confident.any()):
        confident[: min(3, n)] = True

    keep_ranked = confident & ~duplicate & ~nested
    return torch.sort(order[keep_ranked]).values


def pair_intersections(flat, method: str = "auto"):
    """(N, P) bool -> (N, N) int64 with entry [i, j] = number of pixels set in both i and j."""
    import torch

    if flat.dtype != torch.bool:
        flat = flat != 0
    flat = flat.contiguous()
    if method not in ("auto", "int8", "float"):
        raise ValueError(f"method {method}: expected auto, int8 or float")
    if method in ("auto", "int8") and flat.device.type == "cpu":
        counts = _int8_intersections(flat)
        if counts is not None:
            return counts
        if method == "int8":
            raise RuntimeError("the int8 matrix product is not usable here")
    return _float_intersections(flat)


def _int8_intersections(flat):
    """oneDNN's exact int8 x int8 -> int32 product (AMX/VNNI), or None when unusable.

    ``torch._int_mm`` is private and returns garbage on this torch for an inner size of 1, so
    narrow inputs are padded with zero pixels and the result is checked against two facts that
    cost O(N*P): the diagonal equals the mask areas, and the matrix is symmetric.
    """
    import torch

    n, p = flat.shape
    if p >= 2**31:
        return None
    if p < 64:
        flat = torch.cat([flat, flat.new_zeros(n, 64 - p)], dim=1)
    as_int8 = flat.view(torch.int8)
    try:
        counts = torch._int_mm(as_int8, as_int8.T).to(torch.int64)
    except (RuntimeError, AttributeError):
        return None
    import numpy as np

    areas = torch.from_numpy(np.count_nonzero(flat.numpy(), axis=1).astype(np.int64))  # 10x torch's bool sum
    if not (torch.equal(counts.diagonal(), areas) and torch.equal(counts, counts.T)):
        return None
    return counts


def _float_intersections(flat):
    import torch

    n, p = flat.shape
    out = torch.zeros(n, n, dtype=torch.int64, device=flat.device)
    chunk = min(_EXACT_F32 - 1, max(1, (1 << 26) // n))  # also bounds the float copy to 256 MB
    for start in range(0, p, chunk):
        x = flat[:, start : start + chunk].to(torch.float32)
        out += (x @ x.T).round_().to(torch.int64)
    return out
