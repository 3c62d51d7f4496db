"""The rules of 2D relevancy maps that a 2D query and the evaluation share: the two image filters
of LangSplat's LERF-OVS evaluation, vectorised and exactly specified, and the choice of the level
whose smoothed map peaks highest (:func:`best_smoothed_level`: a 2D query's localization point,
:func:`genls_cli.evaluation.lerf.localize`). The query package owns them because the evaluation
builds on the query (its maps are a query's), never the reverse.

Both work on torch tensors of shape (..., H, W) on any device, with box sums from an integral
image (no per-pixel loop, no FFT).

``mean_filter(x, size)`` — LangSplat smooths relevancy with ``cv2.filter2D(x, -1,
np.ones((30, 30)) / 900)``. That call fixes three things genls reproduces:

* the window: OpenCV puts the anchor of an even kernel at ``size // 2``, so output pixel (i, j)
  averages input rows ``i - size//2 .. i + size - 1 - size//2`` (for 30: i-15 .. i+14), and the
  same for columns;
* the border: ``BORDER_DEFAULT`` = ``BORDER_REFLECT_101`` (``gfedcb|abcdefgh|gfedcba``, the edge
  pixel not repeated); the divisor is always size², the reflected pixels are counted;
* the output type: float32.

genls sums in float64 and rounds once to float32, so equal true window means (a plateau) give
bit-identical outputs, which matters because localization takes *all* pixels equal to the
maximum. On such inputs cv2 agrees to float32 rounding (tests compare against it).

``majority_filter(mask, size)`` — LangSplat's ``smooth()`` (eval/utils.py, ``scale = 3``, i.e.
7x7): output pixel (i, j) is ``argmax(bincount(window))`` over the window
``mask[max(0, i-3) : min(i+4, H-1), max(0, j-3) : min(j+4, W-1)]``. Two consequences, kept:

* ties go to 0 (``argmax`` returns the first maximum): a pixel becomes 1 only when its window
  holds strictly more ones than zeros;
* the slice ends at ``H-1`` / ``W-1`` exclusive, so the last row and the last column of the
  mask are never counted in any window (and an empty window gives 0).
"""

from __future__ import annotations

import torch


def reflect101_index(start: int, stop: int, n: int, device=None) -> torch.Tensor:
    """Indices ``start..stop-1`` folded into ``0..n-1`` as OpenCV's BORDER_REFLECT_101 does
    (any distance outside, by repeated reflection; n == 1 maps everything to 0)."""
    idx = torch.arange(start, stop, device=device)
    if n == 1:
        return torch.zeros_like(idx)
    period = 2 * (n - 1)
    m = torch.remainder(idx, period)
    return torch.where(m >= n, period - m, m)


def _integral(x: torch.Tensor) -> torch.Tensor:
    """(..., H, W) -> (..., H+1, W+1) float64 inclusive prefix sums with a zero first row/column."""
    s = x.to(torch.float64).cumsum(-2).cumsum(-1)
    return torch.nn.functional.pad(s, (1, 0, 1, 0))


def mean_filter(x: torch.Tensor, size: int = 30) -> torch.Tensor:
    """``cv2.filter2D(x, -1, ones((size, size)) / size**2)`` with the default border, as float32.

    ``x``: (..., H, W). ``size`` 1 returns ``x`` unchanged (as float32).
    """
    if size < 1:
        raise ValueError(f"mean filter size must be >= 1, got {size}")
    x = torch.as_tensor(x)
    h, w = x.shape[-2:]
    if size == 1:
        return x.to(torch.float32).clone()
    a = size // 2
    rows = reflect101_index(-a, h + size - 1 - a, h, x.device)
    cols = reflect101_index(-a, w + size - 1 - a, w, x.device)
    padded = x.to(torch.float64).index_select(-2, rows).index_select(-1, cols)  # (..., H+size-1, W+size-1)
    s = _integral(padded)
    box = s[..., size:, size:] - s[..., :-size, size:] - s[..., size:, :-size] + s[..., :-size, :-size]
    return (box / float(size * size)).to(torch.float32)


def majority_filter(mask: torch.Tensor, size: int = 7) -> torch.Tensor:
    """LangSplat's ``smooth()`` generalised to an odd window ``size`` (7 in its evaluation):
    1 where the clipped window (see the module docstring) holds strictly more ones than zeros.

    ``mask``: (..., H, W) bool or 0/1; returns bool of the same shape. ``size`` 0 disables the
    filter (returns the mask as bool).
    """
    mask = torch.as_tensor(mask)
    if size == 0:
        return mask.bool().clone()
    if size < 0 or size % 2 == 0:
        raise ValueError(f"majority filter size must be odd (or 0 to disable), got {size}")
    r = size // 2
    h, w = mask.shape[-2:]
    dev = mask.device
    s = _integral(mask.bool())
    i = torch.arange(h, device=dev)
    j = torch.arange(w, device=dev)
    r0, r1 = (i - r).clamp_min(0), (i + r + 1).clamp_max(max(h - 1, 0))
    c0, c1 = (j - r).clamp_min(0), (j + r + 1).clamp_max(max(w - 1, 0))
    r1 = torch.maximum(r1, r0)  # empty window (H == 1): area 0
    c1 = torch.maximum(c1, c0)
    R0, R1 = r0[:, None].expand(h, w), r1[:, None].expand(h, w)
    C0, C1 = c0[None, :].expand(h, w), c1[None, :].expand(h, w)

    def at(rr, cc):
        return s[..., rr, cc]

    ones = at(R1, C1) - at(R0, C1) - at(R1, C0) + at(R0, C0)
    area = ((R1 - R0) * (C1 - C0)).to(torch.float64)
    return 2.0 * ones > area


def minmax_normalize(x: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """(x - min) / (max - min + eps) over the last two dims, float32 (LangSplat and Occam's LGS)."""
    x = torch.as_tensor(x).to(torch.float32)
    lo = x.amin(dim=(-2, -1), keepdim=True)
    y = x - lo
    return y / (y.amax(dim=(-2, -1), keepdim=True) + eps)


def best_smoothed_level(relevancy: torch.Tensor, size: int) -> tuple[torch.Tensor, int, float]:
    """LERF's choice of level: each (L, H, W) level's ``size`` x ``size`` :func:`mean_filter`, and
    the level whose filtered map has the highest maximum (levels within :func:`tie_tolerance` of
    it are tied: the first of them). Returns (the filtered
    maps, that level's index, its maximum)."""
    from genls_cli.ties import first_best

    filtered = mean_filter(relevancy, size)
    maxima = filtered.amax(dim=(-2, -1))
    level = first_best(maxima.cpu().numpy(), tie_tolerance(size))  # the first of the tied levels
    return filtered, level, float(maxima[level])


def tie_tolerance(size: int) -> float:
    """How close two mean-filtered relevancies (in [0, 1]) must be to count as equal
    (:mod:`genls_cli.ties`): the float32 error bound γ_n of the window's n = ``size``² terms
    (relevancy maps are float32; the same map from another CPU's kernels differs by ~1e-7, far
    inside it)."""
    from genls_cli.ties import sum_tolerance

    return sum_tolerance(max(size, 1) ** 2 + 1, 1.0)


def tied_pixels(level_map: torch.Tensor, size: int):
    """(H, W) numpy bool: the pixels of one level's filtered map tied with its maximum."""
    from genls_cli.ties import tied

    return tied(level_map.detach().cpu().numpy(), tie_tolerance(size))
