"""3D relevancy without decoding every latent: near-identical latents grouped, the decoder
linearised at each group's centre with a proven remainder bound, and only the latents the bound
cannot settle decoded exactly.

Why it pays: lift's latent for a Gaussian is the normalised weighted mean of the mask latents of
the pixels it covers, so every Gaussian that sees one mask in every view gets that mask's latent
(up to float rounding): on the synthetic lift scene of the tests 73% (level m) and 99.7% (level l)
of the latents fall in groups of 8 or more within 1e-6. Such a group costs about 10 + T decoder
passes (T texts) instead of one per member.

The bound (``docs/design.md``, "Relevancy and queries"). The decoder is f(u) = W_L σ(… σ(W_1 u +
b_1) …) + b_L with ReLU σ, applied to u = z/|z|; the feature is φ = f/|f|. For a group with
centre v and radius ρ (|u − v| ≤ ρ for every member, measured), δ = u − v, write layer l's
output as h_l(u) = h_l(v) + J_l δ + e_l with J_l the Jacobian at v. Neuron i of layer l moves
by at most dev_i = ρ|(W_l J_{l−1})_i| + min((|W_l| ē_{l−1})_i, |W_l,i| η_{l−1}); if |p_i(v)| >
dev_i it keeps its side of 0 on the whole ball and ReLU is exactly linear there; otherwise
relu(p + d) − relu(p) = slope_i(v)·d + r_i with |r_i| ≤ r̄_i = dev_i − |p_i(v)|. So
e_l = D_l W_l e_{l−1} + r_l, with the box bound ē_l = D_l |W_l| ē_{l−1} + r̄_l and the norm bound
η_l = min(‖W_l‖₂ η_{l−1} + |r̄_l|, |ē_l|). For a unit text t, y_{L−1} = W_Lᵀ t and y_{l−1} =
W_lᵀ D_l y_l (t pulled back through the centre's activation pattern) give exactly

    t·f(u) = t·f(v) + y_0·δ + Σ_l y_l·r_l,    |Σ_l y_l·r_l| ≤ E_t = Σ_l |y_l|·r̄_l,

and |f(u)| lies within E_f = min(‖W_L‖₂ η_{L−1}, ||W_L| ē_{L−1}|) of |f(v) + W_L J_{L−1} δ|,
whose square is |f(v)|² + 2 (Jᵀ W_Lᵀ f(v))·δ plus a term in [0, ‖W_L‖₂² ‖J‖₂² |δ|²].
Relevancy (LERF: the min over negatives n of the pairwise softmax
with the query q) is σ(τ·m), m = φ·q − max_n φ·n = g(f)/|f| with g(a) = a·q − max_n a·n, since a
max commutes with a positive scale. The per-text intervals give g ∈ [q_lo − max_n n_hi,
q_hi − max_n n_lo]; dividing by |f| ∈ [f_lo, f_hi] (f_lo > 0) gives [m_lo, m_hi]. A latent is
settled for the threshold θ when logit(θ)/τ lies outside [m_lo, m_hi]; it cannot hold its level's
maximum when m_hi is below the largest m_lo; its reported relevancy is the middle of
[σ(τ m_lo), σ(τ m_hi)], off by at most half the width. A latent not settled by all three (the
width bounded by ``tolerance``) is decoded exactly, so selections, counts and maxima equal exact
decoding's and every other score is within ``tolerance``. The linearisation and every interval
are computed in float64, widened by :func:`slack` (a float64 forward error bound), and the rows
the intervals do not settle go to :func:`genls_cli.query.exactness.finish` (docs/design.md,
"Exactness under rounding").

Deciding a group by its centre alone (the careless shortcut) ignores y_0·δ and the remainder;
tests/test_query_speed.py builds a group that straddles the threshold and checks both.
"""

from __future__ import annotations

import numpy as np

from genls_cli.models.numpy_decoder import NumpyDecoder, unit
from genls_cli.query.exactness import decode, finish, sigmoid64
from genls_cli.query.relevancy import Queries

GRID = 1e-3  # cell size of the grouping grid on the unit latent sphere
MAX_RADIUS = 4e-3  # a group wider than this is decoded member by member
MIN_GROUP = 8  # smaller groups are cheaper decoded member by member
CHUNK = 1024  # groups linearised at once
ROWS = 65536  # latents evaluated (or decoded) at once
TOLERANCE = 0.01  # default bound on |reported relevancy − exact relevancy|


def group_latents(
    u: np.ndarray,
    grid: float = GRID,
    max_radius: float = MAX_RADIUS,
    min_size: int = MIN_GROUP,
    min_coverage: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(assign (n,) with −1 for latents left alone, centres (K, k), radii (K,)) for unit latents
    (n, k): latents in one cell of a grid of step ``grid`` form a group (a hash of the cell; a
    collision only merges cells, and the radius is measured), kept when it has ``min_size``
    members within ``max_radius`` of their mean. When the cells of ``min_size`` or more hold
    under ``min_coverage`` of the latents, no group is kept (and no radius measured: on a field
    whose latents do not group that is most of the work)."""
    n, k = u.shape
    mult = np.random.default_rng(0).integers(1, 2**61, size=k, dtype=np.int64) | 1
    key = np.empty(n, np.int64)
    with np.errstate(over="ignore"):
        for s in range(0, n, ROWS):  # in blocks: fresh (n, k) int64 temporaries fault in slowly
            key[s : s + ROWS] = np.round(u[s : s + ROWS] / grid).astype(np.int64) @ mult  # wraps mod 2^64: a hash
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    if counts[counts >= min_size].sum() < min_coverage * n:
        return np.full(n, -1, np.int64), np.zeros((0, k), np.float32), np.zeros(0, np.float32)
    x = u.astype(np.float64)
    sums = np.stack([np.bincount(inv, weights=x[:, j], minlength=len(counts)) for j in range(k)], 1)
    centres = (sums.reshape(len(counts), k) / counts[:, None]).astype(np.float32).astype(np.float64)
    dist = np.linalg.norm(x - centres[inv], axis=1)  # to the float32 centres the bound is made at
    radii = np.zeros(len(counts))
    np.maximum.at(radii, inv, dist)
    keep = (counts >= min_size) & (radii <= max_radius)
    remap = np.full(len(counts), -1, np.int64)
    remap[keep] = np.arange(int(keep.sum()))
    radii32 = np.nextafter(radii[keep].astype(np.float32), np.float32(1))  # rounded up, not to nearest
    return remap[inv], centres[keep].astype(np.float32), radii32


def linearise(
    layers, centres: np.ndarray, radii: np.ndarray, texts: np.ndarray, spec: list[float] | None = None
) -> dict[str, np.ndarray]:
    """Per group: t·f(v) ("base", (K, T)), the pulled-back texts y_0 ("grad", (K, k, T)), the
    remainder bounds E_t ("err", (K, T)) and E_f ("norm_err", (K,)), |f(v)|² ("sq", (K,)),
    Jᵀ W_Lᵀ f(v) ("lin", (K, k)) and a bound λ on |W_L J δ|²/|δ|² ("quad", (K,)), so that
    |f(v) + W_L J δ|² lies in [sq + 2 lin·δ, sq + 2 lin·δ + λ|δ|²]. ``layers``: the decoder's
    [(W, b)] (:class:`~genls_cli.models.numpy_decoder.NumpyDecoder`)."""
    K, k = centres.shape
    T = len(texts)
    layers = [(W.astype(np.float64), b.astype(np.float64)) for W, b in layers]
    texts = np.asarray(texts, np.float64)
    WL, bL = layers[-1]
    if spec is None:  # ‖W_l‖₂ (NumpyDecoder.spectral_norms keeps them)
        spec = [float(np.linalg.norm(W, 2)) * (1 + 1e-12) for W, _ in layers]
    fwd = _centre_error(layers)
    out = {
        "base": np.empty((K, T)),
        "grad": np.empty((K, k, T)),
        "err": np.empty((K, T)),
        "norm_err": np.empty(K),
        "sq": np.empty(K),
        "lin": np.empty((K, k)),
        "quad": np.empty(K),
    }
    for s in range(0, K, CHUNK):
        v, rho = centres[s : s + CHUNK].astype(np.float64), radii[s : s + CHUNK].astype(np.float64)
        c = len(v)
        h, J = v, np.broadcast_to(np.eye(k), (c, k, k))
        ebox = np.zeros((c, k))
        eta = np.zeros(c)
        rbars, pats = [], []
        for li, (W, b) in enumerate(layers[:-1]):
            p = h @ W.T + b
            P = np.matmul(W, J)  # (c, w, k)
            Wabs = np.abs(W)
            dev = rho[:, None] * np.linalg.norm(P, axis=2)
            moved = np.minimum(ebox @ Wabs.T, np.linalg.norm(W, axis=1)[None] * eta[:, None])
            moved += fwd[li]  # p itself is computed in float64: a neuron within its error of 0 may switch
            rbar = np.maximum(dev + moved - np.abs(p.astype(np.float64)), 0.0)
            on = p > 0
            ebox = np.where(on, moved, 0.0) + rbar
            eta = np.minimum(spec[li] * eta + np.linalg.norm(rbar, axis=1), np.linalg.norm(ebox, axis=1))
            rbars.append(rbar)
            pats.append(on)
            J = P * on[:, :, None]
            h = p * on
        A = h @ WL.T + bL
        y = np.broadcast_to((texts @ WL)[None], (c, T, WL.shape[1]))  # (c, T, w)
        err = np.zeros((c, T))
        for li in range(len(layers) - 2, -1, -1):
            err += (np.abs(y) * rbars[li][:, None, :]).sum(-1)
            y = (y * pats[li][:, None, :]) @ layers[li][0]
        sl = slice(s, s + c)
        out["base"][sl] = A @ texts.T
        out["grad"][sl] = y.transpose(0, 2, 1)
        out["err"][sl] = err
        out["norm_err"][sl] = np.minimum(spec[-1] * eta, np.linalg.norm(ebox @ np.abs(WL).T, axis=1))
        out["sq"][sl] = (A * A).sum(1)
        out["lin"][sl] = np.matmul((A @ WL)[:, None, :], J)[:, 0, :]
        # |W_L J δ|² ≤ ‖W_L‖² ‖J‖² |δ|²: a bound on the quadratic term instead of the 16×16 form
        out["quad"][sl] = spec[-1] ** 2 * np.maximum(np.linalg.eigvalsh(np.matmul(J.transpose(0, 2, 1), J))[:, -1], 0)
    return out


def _centre_error(layers) -> list[float]:
    """Per hidden layer, a bound on the float64 error of a pre-activation at a centre (unit
    input): :func:`~genls_cli.models.numpy_decoder.forward_constants`' norm-wise e_l before the
    ReLU (γ_{K+1} of the layer's |W| times the computed input's norm, plus the carried error)."""
    from genls_cli.models.numpy_decoder import U64, _spec_bound, gamma

    out, e, hb = [], 0.0, 1.0 + 4 * U64
    for W, b in layers[:-1]:
        g = gamma(W.shape[1] + 1)
        sa, nb = _spec_bound(W), float(np.linalg.norm(b))
        e = sa * e + g * (sa * hb + nb)
        hb = (sa * hb + nb) * (1 + g)
        out.append(e)
    return out


def slack(layers, texts: np.ndarray) -> float:
    """A bound on the float64 rounding of one latent's interval: the linearisation's values
    (t·f(v), |f(v)|², the pulled-back texts) are each within γ_n·Π‖|W_l|‖·(1 + |b|'s) of their
    real values, n the operations along the longest path, and the per-latent sums add γ_{k+2}
    of the same size (docs/design.md, "Exactness under rounding")."""
    from genls_cli.models.numpy_decoder import _spec_bound, gamma

    size, n = 1.0, 0
    for W, b in layers:
        size = size * _spec_bound(W.astype(np.float64)) + float(np.linalg.norm(b.astype(np.float64)))
        n += W.shape[1] + 2
    tmax = float(np.linalg.norm(np.asarray(texts, np.float64), axis=1).max(initial=1.0))
    return 8 * gamma(2 * n + layers[0][0].shape[1] + 8) * (size + 1) ** 2 * max(tmax, 1.0)


def margin_interval(
    lo: np.ndarray, hi: np.ndarray, n_lo: np.ndarray, n_hi: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """[m_lo, m_hi] of m = (a·q − max_n a·n)/|a| from a·t ∈ [lo, hi] ((n, Q+M), queries first)
    and |a| ∈ [n_lo, n_hi] ((n,), n_lo > 0)."""
    Q = mask.shape[0]
    worst_lo = np.where(mask[None], lo[:, None, :], -np.inf).max(-1)
    worst_hi = np.where(mask[None], hi[:, None, :], -np.inf).max(-1)
    g_lo, g_hi = lo[:, :Q] - worst_hi, hi[:, :Q] - worst_lo
    nl, nh = n_lo[:, None], n_hi[:, None]
    m_lo = np.clip(np.where(g_lo >= 0, g_lo / nh, g_lo / nl), -2.0, 2.0)
    m_hi = np.clip(np.where(g_hi >= 0, g_hi / nl, g_hi / nh), -2.0, 2.0)
    return m_lo, m_hi


MIN_COVERAGE = 0.5  # below this share of grouped latents the rank-r feature cache serves better


def plan(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(unit latents, assign, centres, radii) of the nonzero latents z (n, k)."""
    u = unit(z)
    return (u, *group_latents(u, min_coverage=MIN_COVERAGE))


def grouped_scores(
    decoder: NumpyDecoder,
    z: np.ndarray,
    queries: Queries,
    threshold: float | None,
    tolerance: float = TOLERANCE,
    grouping=None,
    careless: bool = False,
    exact_max: bool = False,
) -> tuple[np.ndarray, dict, tuple]:
    """(n, Q) relevancy of the nonzero latents z (n, k) with the guarantees of the module
    docstring: exact (decoded) wherever the threshold, the maximum or ``tolerance`` needs it,
    else the middle of the proven interval. Also returns each query's maximum relevancy as an
    interval (lo (Q,), hi (Q,)); with ``exact_max`` the latents that may hold it are decoded
    too, so lo = hi = the exact maximum. ``grouping``: :func:`plan`'s result, when already made.
    ``careless`` decides by the group centre alone, ignoring the bound (only for the test
    that shows why the bound is needed)."""
    q = queries
    Q, n = q.num, len(z)
    if n == 0:
        u, assign, centres, radii = z, np.full(n, -1), np.zeros((0, z.shape[1]), np.float32), np.zeros(0, np.float32)
    else:
        u, assign, centres, radii = grouping if grouping is not None else plan(z)
    lo_m = np.full((n, Q), -np.inf)
    hi_m = np.full((n, Q), np.inf)
    if len(centres):
        g = linearise(decoder.layers, centres, radii, q.texts_matrix(), decoder.spectral_norms)
        mask = q.negative_mask()
        sl = 0.0 if careless else slack(decoder.layers, q.texts_matrix())
        inside = np.flatnonzero(assign >= 0)
        for s in range(0, len(inside), ROWS):
            rows = inside[s : s + ROWS]
            c = assign[rows]
            d = np.zeros((len(rows), u.shape[1])) if careless else u[rows].astype(np.float64) - centres[c]
            dots = g["base"][c] + np.matmul(d[:, None, :], g["grad"][c])[:, 0, :]
            sq = g["sq"][c] + 2 * (g["lin"][c] * d).sum(1)
            sq_hi = sq + g["quad"][c] * (d * d).sum(1)
            e = 0.0 if careless else g["err"][c] * (1 + 1e-9) + sl
            en = 0.0 if careless else g["norm_err"][c] * (1 + 1e-9) + sl
            n_lo, n_hi = np.sqrt(np.maximum(sq - sl, 0.0)) - en, np.sqrt(np.maximum(sq_hi + sl, 0.0)) + en
            ok = n_lo > 1e-6
            a, b = margin_interval((dots - e)[ok], (dots + e)[ok], n_lo[ok], n_hi[ok], mask)
            lo_m[rows[ok]], hi_m[rows[ok]] = a - sl, b + sl
    need = ~np.isfinite(lo_m).all(1)  # alone, or |f| not bounded away from 0
    if not careless:
        need |= ((sigmoid64(q, hi_m) - sigmoid64(q, lo_m)) / 2 > tolerance).any(1)
    rel = ((sigmoid64(q, lo_m) + sigmoid64(q, hi_m)) / 2).astype(np.float32)
    exact = np.zeros(n, bool)
    todo = np.flatnonzero(need)
    if len(todo):
        m, err = decode(decoder, z[todo], q)
        lo_m[todo], hi_m[todo], rel[todo], exact[todo] = m - err, m + err, sigmoid64(q, m), True
    if careless:  # the centre's value taken as the latent's, as exact
        exact[:] = True
    rel, exact, span = finish(decoder, z, q, lo_m, hi_m, rel, exact, threshold, exact_max)
    if careless:
        exact[:] = False
        exact[todo] = True
    info = {
        "latents": int(n),
        "groups": int(len(centres)),
        "grouped": int((assign >= 0).sum()),
        "decoded_exactly": int(exact.sum()),
    }
    return rel, info, span
