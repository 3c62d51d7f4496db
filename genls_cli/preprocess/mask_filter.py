"""LangSplat's mask filter (its ``mask_nms``), vectorised: one matrix product, exact counts.

Masks are ranked by score (stability x predicted IoU), descending; ties keep the original order.
With inter = |a AND b| and the ratios r_a = inter/area_a, r_b = inter/area_b, a mask a is dropped

* if its IoU with any higher-ranked mask is > ``iou_thr`` (an IoU of 0/0, two empty masks,
  drops it too, as the NaN does in LangSplat);
* if its score is <= ``score_thr`` (when no mask passes this rule, the top 3 by rank pass it);
* if some other mask b, ranked higher or lower, has r_a >= 0.85, r_b < 0.5 and
  1 - r_a r_b > 1 - ``inner_thr``: a lies mostly inside a much larger mask. (With LangSplat's
  inner_thr 0.5 the last condition always holds under the first two.)

All pair counts are float32 matrix products, which are exact for counts below 2^24 (every partial
sum is an integer below 2^24): the image is cut into 64x64 tiles and, per tile, only the masks
that touch it are multiplied (SAM's masks are compact blobs, so a tile meets few of them: for 300
masks of 738x994 that is about 1/50 of the dense product). The result is identical to
LangSplat's double loop over full-resolution masks, and the speed depends on no instruction set:
float32 GEMM is fast on every CPU and GPU (an int8 product, torch._int_mm, was 15x slower than
float32 on an AVX2 CPU without VNNI).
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
    ``method``: 'auto' (tiles) or 'float' (one dense product) for the pair counts (both exact).
    """
    import torch

    n = int(masks.shape[0])
    device = masks.device
    if n == 0:
        return torch.zeros(0, dtype=torch.long, device=device)
    scores = torch.as_tensor(scores, device=device).to(torch.float64).reshape(-1)
    if scores.shape[0] != n:
        raise ValueError(f"{n} masks but {scores.shape[0]} scores")

    inter = pair_intersections(masks, method=method)  # (n, n) int64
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


TILE = 64  # pixels per tile side: 4096 per tile, counts far below 2^24


def pair_intersections(masks, method: str = "auto"):
    """(N, P) or (N, H, W) bool -> (N, N) int64 with entry [i, j] = number of pixels set in both
    i and j. 'auto': per tile, the product of the masks that touch it; 'float': one dense
    product in chunks of < 2^24 pixels."""
    import torch

    if masks.dtype != torch.bool:
        masks = masks != 0
    if method not in ("auto", "float"):
        raise ValueError(f"method {method}: expected auto or float")
    n = int(masks.shape[0])
    if method == "float":
        return _float_intersections(masks.reshape(n, -1).contiguous())
    if masks.ndim == 2:  # flat: tiles of TILE² consecutive pixels
        masks = masks.reshape(n, 1, -1)
        th, tw = 1, TILE * TILE
    else:
        masks = masks.reshape(n, masks.shape[-2], masks.shape[-1])
        th = tw = TILE
    return _tiled_intersections(masks, th, tw)


def _tiled_intersections(masks, th: int, tw: int):
    """Per th x tw tile, the float32 product of the masks whose bounding box meets it."""
    import torch

    n, h, w = masks.shape
    out = torch.zeros(n, n, dtype=torch.int64, device=masks.device)
    if n == 0 or h * w == 0:
        return out
    ny, nx = -(-h // th), -(-w // tw)

    def bands(any_along, size, count):  # (n, count): the mask has a pixel in band i
        pad = any_along.new_zeros(n, count * size - any_along.shape[1])
        return torch.cat([any_along, pad], 1).reshape(n, count, size).any(dim=2)

    if masks.device.type == "cpu":  # numpy's any over a strided axis is ~20x torch's
        a = masks.numpy()
        rows, cols = torch.from_numpy(a.any(axis=2)), torch.from_numpy(a.any(axis=1))
    else:
        rows, cols = masks.any(dim=2), masks.any(dim=1)
    in_row, in_col = bands(rows, th, ny), bands(cols, tw, nx)
    for ty in range(ny):
        for tx in range(nx):
            idx = torch.nonzero(in_row[:, ty] & in_col[:, tx]).reshape(-1)
            if not len(idx):
                continue
            tile = masks[:, ty * th : (ty + 1) * th, tx * tw : (tx + 1) * tw].index_select(0, idx)
            block = tile.reshape(len(idx), -1).to(torch.float32)
            out[idx[:, None], idx[None, :]] += (block @ block.T).round_().to(torch.int64)
    return out


def _float_intersections(flat):
    import torch

    n, p = flat.shape
    out = torch.zeros(n, n, dtype=torch.int64, device=flat.device)
    chunk = min(_EXACT_F32 - 1, max(1, (1 << 26) // max(n, 1)))  # also bounds the float copy to 256 MB
    for start in range(0, p, chunk):
        x = flat[:, start : start + chunk].to(torch.float32)
        out += (x @ x.T).round_().to(torch.int64)
    return out
