"""3D decisions that rounding cannot change: every selection, count and level maximum of a 3D
query is the one the decoder gives in real arithmetic, on every CPU and for every path (exact,
grouped, cached) (docs/design.md, "Exactness under rounding").

Floating point differs between CPUs and between batches (BLAS blocking and kernels change with
the number of rows), by ~1e-7 in float32. So no decision is taken on a float32 number alone:

* :meth:`~genls_cli.models.numpy_decoder.NumpyDecoder.exact_dots` decodes in float64 with a
  proven bound (about 1e-10), so a margin m = φ·q − max_n φ·n is known as an interval
  [m − err, m + err] that contains the real margin;
* a threshold θ is the margin cut c = logit(θ)/τ (float64); an interval on one side of c decides
  the row; the rare interval that contains c is decided in exact integer arithmetic
  (:meth:`~genls_cli.models.numpy_decoder.NumpyDecoder.exact_ints`), and a real margin equal to c
  is not selected (selection is strictly "> θ");
* a reported float32 score is rounded toward the side of θ its decision is on (so
  ``score > θ`` is the selection), and a level's maximum is :func:`rounded`'s function of the real
  margin, so it is the same number everywhere and the best-level rule (:mod:`genls_cli.ties`)
  sees the same inputs.

The grouped evaluation and the feature cache produce intervals of their own (proven bounds
widened by their own floating-point error) and hand the rows they cannot settle to :func:`finish`.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np

from genls_cli.query.relevancy import Queries

ULP = 2.0**-23  # the largest float32 spacing in (0, 1]: how far a reported score is from its real value


def cut_of(threshold: float | None, queries: Queries) -> float | None:
    """The margin where relevancy equals ``threshold`` (None outside (0, 1): nothing to decide)."""
    if threshold is None or not 0.0 < threshold < 1.0:
        return None
    return math.log(threshold / (1.0 - threshold)) / queries.temperature


def decode(decoder, z: np.ndarray, queries: Queries) -> tuple[np.ndarray, np.ndarray]:
    """((n, Q) float64 margins of the latents z, (n, 1) a bound on their error): twice the
    dot products' bound (the query's and the worst negative's) plus float64 subtraction."""
    d, err = decoder.exact_dots(z, queries.texts_matrix())
    m = queries.margins_from_dots(d[:, : queries.num], d[:, queries.num :])
    return m, (2 * err + 4e-16 * (np.abs(m).max(1, initial=0.0) + 2))[:, None]


def exact_above(decoder, z_row: np.ndarray, queries: Queries, qi: int, c: float) -> bool:
    """Whether the real margin of query ``qi`` at one latent exceeds c, in exact arithmetic:
    φ·t = N_t / (√S·2^e) with integers N_t, S, so m > c ⇔ A > c·2^e·√S with A = N_q − max_n N_n,
    decided by comparing squares with the signs."""
    N, S, e = decoder.exact_ints(z_row, queries.texts_matrix())
    mask = queries.negative_mask()[qi]
    A = N[qi] - max(n for n, on in zip(N, mask) if on)
    fc = Fraction(c) * 2**e
    L, R = A * fc.denominator, fc.numerator  # m > c ⇔ L > R·√S
    if R >= 0:
        return L > 0 and L * L > R * R * S
    return L >= 0 or L * L < R * R * S


def above(decoder, z: np.ndarray, queries: Queries, lo: np.ndarray, hi: np.ndarray, c: float) -> np.ndarray:
    """(n, Q) bool: real margin > c, from intervals [lo, hi] that contain it; an interval with c
    inside (or on an end) is decided exactly."""
    out = lo > c
    for i, qi in zip(*np.nonzero((lo <= c) & (hi >= c))):
        out[i, qi] = exact_above(decoder, z[i], queries, int(qi), c)
    return out


def directed(rel: np.ndarray, chosen: np.ndarray, threshold: float) -> np.ndarray:
    """float32 scores moved by the fewest float32 steps to the side of ``threshold`` that the
    decisions ``chosen`` are on (only scores within a step or two of θ move)."""
    rel = np.asarray(rel, np.float32).copy()
    for _ in range(4):
        up = chosen & ~(rel > threshold)
        down = ~chosen & (rel > threshold)
        if not (up.any() or down.any()):
            return rel
        rel[up] = np.nextafter(rel[up], np.float32(2))
        rel[down] = np.nextafter(rel[down], np.float32(-1))
    return rel


def sigmoid64(queries: Queries, m: np.ndarray) -> np.ndarray:
    """Relevancy σ(τ m) in float64, accurate to a few ulps for every margin (no cancellation
    below 0.5: exp(x)/(1 + exp(x)) there)."""
    x = queries.temperature * np.asarray(m, np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        e = np.exp(-np.abs(x))
        return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


def rounded(decoder, z: np.ndarray, queries: Queries, qi: int, m: np.ndarray, err: np.ndarray) -> np.ndarray:
    """float32 relevancy of real margins known as m ± err (query ``qi``), rounded by one fixed
    rule: the float32 v with c(v⁻) < m ≤ c(v⁺), c(x) = logit(x)/τ in float64 of the midpoints
    x between v and its neighbours; ends that the interval cannot decide are decided exactly.
    A function of the real margin alone, so the same on every path and CPU."""
    tau = queries.temperature
    out = sigmoid64(queries, m).astype(np.float32)

    def c_of(a, b):  # the cut of the midpoint of float32 neighbours a < b (float64 arrays)
        x = (np.asarray(a, np.float64) + np.asarray(b, np.float64)) / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            c = np.log(x) / tau - np.log1p(-x) / tau
        return np.where(x >= 1, np.inf, np.where(x <= 0, -np.inf, c))

    lo_c = c_of(np.nextafter(out, np.float32(-1)), out)
    hi_c = c_of(out, np.nextafter(out, np.float32(2)))
    settled = (m - err > lo_c) & (m + err < hi_c)  # the usual case, decided at once

    def gt(i, c) -> bool:  # real margin > c
        if not math.isfinite(c):
            return c < 0
        if m[i] - err[i] > c:
            return True
        if m[i] + err[i] < c:
            return False
        return exact_above(decoder, z[i], queries, qi, c)

    for i in np.flatnonzero(~settled):
        v = out[i]
        for _ in range(64):
            if not gt(i, float(c_of(np.nextafter(v, np.float32(-1)), v))):
                v = np.nextafter(v, np.float32(-1))
            elif gt(i, float(c_of(v, np.nextafter(v, np.float32(2))))):
                v = np.nextafter(v, np.float32(2))
            else:
                break
        out[i] = v
    return out


def finish(
    decoder,
    z: np.ndarray,
    queries: Queries,
    lo: np.ndarray,
    hi: np.ndarray,
    rel: np.ndarray,
    decoded: np.ndarray,
    threshold: float | None,
    exact_max: bool,
) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Settle one level. ``lo``, ``hi`` (n, Q) float64: intervals that contain each latent's real
    margin (-inf/inf where unknown); ``rel`` (n, Q) float32 the scores reported for them;
    ``decoded`` (n,) bool: rows already decoded by :func:`decode`. Rows whose interval holds the
    threshold's cut, and with ``exact_max`` those that may hold a query's maximum, are decoded;
    then every decision is the real margin's (:func:`above`) and the maxima are :func:`rounded`.
    Returns (scores, decoded, (lo (Q,), hi (Q,)) each query's maximum relevancy as an interval
    of reported values, a point where exact)."""
    lo, hi, rel, decoded = lo.copy(), hi.copy(), rel.copy(), decoded.copy()
    n, Q = rel.shape
    c = cut_of(threshold, queries)

    def redo(rows: np.ndarray) -> None:
        rows = rows[~decoded[rows]]
        if len(rows):
            m, err = decode(decoder, z[rows], queries)
            lo[rows], hi[rows] = m - err, m + err
            rel[rows] = sigmoid64(queries, m).astype(np.float32)
            decoded[rows] = True

    if c is not None and n:
        redo(np.flatnonzero(((lo <= c) & (hi >= c)).any(1)))
    if exact_max and n:
        redo(np.flatnonzero((hi >= lo.max(0)[None]).any(1)))
    chosen = above(decoder, z, queries, lo, hi, c) if c is not None else None
    if chosen is not None:
        rel = directed(rel, chosen, threshold)
    if not n:
        return rel, decoded, (np.zeros(Q, np.float32), np.zeros(Q, np.float32))
    if not exact_max:
        span = (sigmoid64(queries, lo).max(0) - ULP, sigmoid64(queries, hi).max(0) + ULP)
        return rel, decoded, span
    top = np.zeros(Q, np.float32)
    for qi in range(Q):
        cand = np.flatnonzero(hi[:, qi] >= lo[:, qi].max())
        mid, err = (lo[cand, qi] + hi[cand, qi]) / 2, (hi[cand, qi] - lo[cand, qi]) / 2
        r = rounded(decoder, z[cand], queries, qi, mid, err)
        if chosen is not None:
            r = directed(r[:, None], chosen[cand, qi : qi + 1], threshold)[:, 0]
        top[qi] = r.max()
        col = np.minimum(rel[:, qi], top[qi])  # a score proven below the maximum is not reported above it
        col[cand] = r
        rel[:, qi] = col
    return rel, decoded, (top, top)
