"""Tie rules: how every argmax of LangSplat's protocols breaks ties and near-ties, in one place.

Scores computed in floating point differ between CPUs and code paths in their last bits (torch's
AVX-512, AVX2 and default kernels, BLAS blocking, the order of a sum). An argmax over values
closer than that difference picks an accident. The rule, everywhere:

    candidates closer to the best than ``tolerance`` are tied, and the tie goes to the first
    of them in a fixed order (level order s, m, l; pixels in row-major order; classes and
    thresholds as listed).

The tolerance is derived from the arithmetic that made the values, not tuned:
:func:`sum_tolerance` is the forward error bound γ_n·Σ|x_i| of an n-term float32 sum (any order);
a mean of n values in [0, m] is within γ_n·m of its real value. Exact ties (equal values) are
always tied, so an input with two equal pixels or two equal levels gives the first on every CPU.

The 3D query decides on the real-arithmetic values instead (:mod:`genls_cli.query.exactness`):
there the candidates are proven, not near, and the level rule is :func:`genls_cli.query.selection.select`'s.
"""

from __future__ import annotations

import numpy as np

U32 = 2.0**-24  # float32's unit roundoff


def sum_tolerance(n: int, magnitude: float) -> float:
    """γ_n·``magnitude`` for float32: how far an n-term float32 sum of terms whose absolute
    values add up to ``magnitude`` can be from its real value, in any summation order."""
    n = max(int(n), 1)
    return n * U32 / (1.0 - n * U32) * float(magnitude)


def tied(values, tolerance: float, lowest: bool = False) -> np.ndarray:
    """Bool mask of the values within ``tolerance`` of the best (the largest, or the smallest with
    ``lowest``); NaN is never tied."""
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return np.zeros(v.shape, bool)
    if lowest:
        best = np.nanmin(v)
        return v <= best + tolerance
    best = np.nanmax(v)
    return v >= best - tolerance


def first_best(values, tolerance: float, lowest: bool = False) -> int:
    """The index (flat, row-major) of the first value within ``tolerance`` of the best."""
    return int(np.flatnonzero(tied(values, tolerance, lowest).ravel())[0])
