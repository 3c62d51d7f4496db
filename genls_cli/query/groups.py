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
whose square is |f(v)|² + 2 (Jᵀ W_Lᵀ f(v))·δ plus a term in [0, ‖W_L‖₂² ‖J‖₂² |δ|²]. Relevancy (LERF: the min over negatives n of the pairwise softmax
with the query q) is σ(τ·m), m = φ·q − max_n φ·n = g(f)/|f| with g(a) = a·q − max_n a·n, since a
max commutes with a positive scale. The per-text intervals give g ∈ [q_lo − max_n n_hi,
q_hi − max_n n_lo]; dividing by |f| ∈ [f_lo, f_hi] (f_lo > 0) gives [m_lo, m_hi]. A latent is
settled for the threshold θ when logit(θ)/τ lies outside [m_lo, m_hi]; it cannot hold its level's
maximum when m_hi is below the largest m_lo; its reported relevancy is the middle of
[σ(τ m_lo), σ(τ m_hi)], off by at most half the width. A latent not settled by all three (the
width bounded by ``tolerance``) is decoded exactly, so selections, counts and maxima equal exact
decoding's and every other score is within ``tolerance`` (float32 rounding of both sides is
covered by a slack of 1e-5 on every dot product).

Deciding a group by its centre alone (the careless shortcut) ignores y_0·δ and the remainder;
tests/test_query_speed.py builds a group that straddles the threshold and checks both.
"""

from __future__ import annotations

import math

import torch

from genls_cli.query.relevancy import Queries

GRID = 1e-3  # cell size of the grouping grid on the unit latent sphere
MAX_RADIUS = 4e-3  # a group wider than this is decoded member by member
MIN_GROUP = 8  # smaller groups are cheaper decoded member by member
CHUNK = 1024  # groups linearised at once
SLACK = 1e-5  # on every dot product and norm: float32 rounding
TOLERANCE = 0.01  # default bound on |reported relevancy − exact relevancy|


def decoder_layers(ae) -> list[tuple[torch.Tensor, torch.Tensor]] | None:
    """[(W, b)] of a Linear, ReLU, …, Linear decoder; None for any other layout."""
    mods = list(getattr(ae, "decoder", ()))
    lin, acts = mods[0::2], mods[1::2]
    if (not mods or len(lin) != len(acts) + 1 or not all(isinstance(m, torch.nn.Linear) for m in lin)
            or not all(isinstance(m, torch.nn.ReLU) for m in acts)):
        return None
    return [(m.weight.detach().float().cpu(), m.bias.detach().float().cpu()) for m in lin]


def group_latents(u: torch.Tensor, grid: float = GRID, max_radius: float = MAX_RADIUS,
                  min_size: int = MIN_GROUP) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(assign (n,) with −1 for latents left alone, centres (K, k), radii (K,)) for unit latents
    (n, k): latents in one cell of a grid of step ``grid`` form a group (a hash of the cell; a
    collision only merges cells, and the radius is measured), kept when it has ``min_size``
    members within ``max_radius`` of their mean."""
    n, k = u.shape
    cells = torch.round(u / grid).long()
    mult = torch.randint(1, 2**61, (k,), generator=torch.Generator().manual_seed(0)) | 1
    key = (cells * mult).sum(1)
    _, inv, counts = torch.unique(key, return_inverse=True, return_counts=True)
    x = u.double()
    sums = torch.zeros(len(counts), k, dtype=torch.float64).index_add_(0, inv, x)
    centres = sums / counts[:, None]
    dist = (x - centres[inv]).norm(dim=1)
    radii = torch.zeros(len(counts), dtype=torch.float64).scatter_reduce_(0, inv, dist, "amax")
    keep = (counts >= min_size) & (radii <= max_radius)
    remap = torch.full((len(counts),), -1, dtype=torch.long)
    remap[keep] = torch.arange(int(keep.sum()))
    return remap[inv], centres[keep].float(), radii[keep].float()


@torch.no_grad()
def linearise(layers, centres: torch.Tensor, radii: torch.Tensor, texts: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per group: t·f(v) ("base", (K, T)), the pulled-back texts y_0 ("grad", (K, k, T)), the
    remainder bounds E_t ("err", (K, T)) and E_f ("norm_err", (K,)), |f(v)|² ("sq", (K,)),
    Jᵀ W_Lᵀ f(v) ("lin", (K, k)) and a bound λ on |W_L J δ|²/|δ|² ("quad", (K,)), so that
    |f(v) + W_L J δ|² lies in [sq + 2 lin·δ, sq + 2 lin·δ + λ|δ|²]."""
    K, k = centres.shape
    WL, bL = layers[-1]
    spec = [float(torch.linalg.matrix_norm(W.double(), 2)) for W, _ in layers]
    out = {"base": torch.empty(K, len(texts)), "grad": torch.empty(K, k, len(texts)), "err": torch.empty(K, len(texts)),
           "norm_err": torch.empty(K), "sq": torch.empty(K), "lin": torch.empty(K, k), "quad": torch.empty(K)}
    for s in range(0, K, CHUNK):
        v, rho = centres[s:s + CHUNK], radii[s:s + CHUNK].double() * (1 + 1e-6) + 1e-9  # float32 radii
        c = len(v)
        h, J = v, torch.eye(k).expand(c, k, k)
        ebox = torch.zeros(c, k, dtype=torch.float64)
        eta = torch.zeros(c, dtype=torch.float64)
        rbars, pats = [], []
        for li, (W, b) in enumerate(layers[:-1]):
            p = h @ W.T + b
            P = torch.matmul(W, J)
            Wabs = W.double().abs()
            dev = rho[:, None] * P.double().norm(dim=2)
            moved = torch.minimum(ebox @ Wabs.T, W.double().norm(dim=1)[None] * eta[:, None])
            rbar = (dev + moved - p.double().abs()).clamp_min(0.0)
            on = p > 0
            ebox = torch.where(on, moved, 0.0) + rbar
            eta = torch.minimum(spec[li] * eta + rbar.norm(dim=1), ebox.norm(dim=1))
            rbars.append(rbar)
            pats.append(on)
            J = P * on[:, :, None].to(P.dtype)
            h = p * on.to(p.dtype)
        A = h @ WL.T + bL
        y = (texts @ WL).double()[None].expand(c, -1, -1)  # (c, T, w)
        err = torch.zeros(c, len(texts), dtype=torch.float64)
        for li in range(len(layers) - 2, -1, -1):
            err += (y.abs() * rbars[li][:, None, :]).sum(-1)
            y = (y * pats[li][:, None, :]) @ layers[li][0].double()
        sl = slice(s, s + c)
        out["base"][sl] = A @ texts.T
        out["grad"][sl] = y.transpose(1, 2).float()
        out["err"][sl] = err.float()
        out["norm_err"][sl] = torch.minimum(spec[-1] * eta, (ebox @ WL.double().abs().T).norm(dim=1)).float()
        out["sq"][sl] = (A * A).sum(1)
        out["lin"][sl] = torch.einsum("cwk,cw->ck", J, A @ WL)
        # |W_L J δ|² ≤ ‖W_L‖² ‖J‖² |δ|²: a bound on the quadratic term instead of the 16×16 form
        out["quad"][sl] = spec[-1] ** 2 * torch.linalg.eigvalsh(J.transpose(1, 2) @ J).amax(-1).clamp_min(0)
    return out


def negative_mask(queries: Queries) -> torch.Tensor:
    """(Q, Q+M) bool: which texts (the queries, then the negatives) are query i's negatives, the
    set :meth:`Queries.margins_from_dots` takes its max over."""
    Q, M = queries.num, queries.negatives.shape[0]
    mask = torch.zeros(Q, Q + M, dtype=torch.bool)
    mask[:, Q:] = True
    if queries.compete:
        first_of = {t: i for i, t in reversed(list(enumerate(queries.texts)))}
        heads = set(first_of.values())
        for i, t in enumerate(queries.texts):
            for j in heads:
                if j != first_of[t]:
                    mask[i, j] = True
    return mask


def margin_interval(lo: torch.Tensor, hi: torch.Tensor, n_lo: torch.Tensor, n_hi: torch.Tensor,
                    mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """[m_lo, m_hi] of m = (a·q − max_n a·n)/|a| from a·t ∈ [lo, hi] ((n, Q+M), queries first)
    and |a| ∈ [n_lo, n_hi] ((n,), n_lo > 0)."""
    Q = mask.shape[0]
    neg = torch.tensor(-torch.inf)
    worst_lo = torch.where(mask[None], lo[:, None, :], neg).amax(-1)
    worst_hi = torch.where(mask[None], hi[:, None, :], neg).amax(-1)
    g_lo, g_hi = lo[:, :Q] - worst_hi, hi[:, :Q] - worst_lo
    nl, nh = n_lo[:, None], n_hi[:, None]
    m_lo = torch.where(g_lo >= 0, g_lo / nh, g_lo / nl).clamp(-2.0, 2.0)
    m_hi = torch.where(g_hi >= 0, g_hi / nl, g_hi / nh).clamp(-2.0, 2.0)
    return m_lo, m_hi


MIN_COVERAGE = 0.5  # below this share of grouped latents the rank-r feature cache serves better


def plan(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(unit latents, assign, centres, radii) of the nonzero latents z (n, k)."""
    u = z / z.norm(dim=1, keepdim=True).clamp_min(1e-9)
    return (u, *group_latents(u))


@torch.no_grad()
def grouped_scores(ae, z: torch.Tensor, queries: Queries, threshold: float | None, tolerance: float = TOLERANCE,
                   grouping=None, careless: bool = False, exact_max: bool = False) -> tuple[torch.Tensor, dict, tuple]:
    """(n, Q) relevancy of the nonzero latents z (n, k) with the guarantees of the module
    docstring: exact (decoded) wherever the threshold, the maximum or ``tolerance`` needs it,
    else the middle of the proven interval. Also returns each query's maximum relevancy as an
    interval (lo (Q,), hi (Q,)); with ``exact_max`` the latents that may hold it are decoded
    too, so lo = hi = the exact maximum. ``grouping``: :func:`plan`'s result, when already made. ``careless`` decides by the group centre alone, ignoring the bound (only for the test
    that shows why the bound is needed)."""
    from genls_cli.models.autoencoder import decode

    q = queries.to("cpu")
    tau, Q, n = q.temperature, q.num, len(z)
    layers = decoder_layers(ae)
    if layers is None or n == 0:
        u, assign, centres, radii = z, torch.full((n,), -1, dtype=torch.long), z.new_zeros(0, z.shape[1]), z.new_zeros(0)
    else:
        u, assign, centres, radii = grouping if grouping is not None else plan(z)
    lo_m = torch.full((n, Q), -torch.inf)
    hi_m = torch.full((n, Q), torch.inf)
    if len(centres):
        g = linearise(layers, centres, radii, q.texts_matrix())
        mask = negative_mask(q)
        inside = torch.nonzero(assign >= 0).flatten()
        for s in range(0, len(inside), 65536):
            rows = inside[s:s + 65536]
            c = assign[rows]
            d = torch.zeros_like(u[rows]) if careless else u[rows] - centres[c]
            dots = g["base"][c] + torch.einsum("nk,nkt->nt", d, g["grad"][c])
            sq = g["sq"][c] + 2 * (g["lin"][c] * d).sum(1)
            sq_hi = sq + g["quad"][c] * (d * d).sum(1)
            e = 0.0 if careless else g["err"][c] + SLACK
            en = 0.0 if careless else g["norm_err"][c] + SLACK
            n_lo, n_hi = sq.clamp_min(0.0).sqrt() - en, sq_hi.clamp_min(0.0).sqrt() + en
            ok = n_lo > 1e-6
            a, b = margin_interval((dots - e)[ok], (dots + e)[ok], n_lo[ok], n_hi[ok], mask)
            lo_m[rows[ok]], hi_m[rows[ok]] = a, b
    exact = torch.zeros(n, dtype=torch.bool)
    need = ~torch.isfinite(lo_m).all(1)  # alone, or |f| not bounded away from 0
    if not careless:
        if threshold is not None and 0.0 < threshold < 1.0:
            cut = math.log(threshold / (1.0 - threshold)) / tau
            need |= ((lo_m <= cut) & (hi_m > cut)).any(1)
        need |= ((torch.sigmoid(tau * hi_m) - torch.sigmoid(tau * lo_m)) / 2 > tolerance).any(1)
    todo = torch.nonzero(need).flatten()
    dev = next(ae.parameters()).device
    qd = queries.to(dev)
    for _ in range(2):  # then (exact_max) the possible maxima, once the first round's exact values are in
        for s in range(0, len(todo), 65536):
            part = todo[s:s + 65536]
            feats = decode(ae, z[part].to(dev), normalize=True)
            lo_m[part] = hi_m[part] = qd.margins_from_dots(feats @ qd.positives.T,
                                                           feats @ qd.negatives.T).float().cpu()
        exact[todo] = True
        if careless or not exact_max:
            break
        best = lo_m.max(0).values  # (Q,): the largest proven lower bound per query
        todo = torch.nonzero((hi_m >= best[None]).any(1) & ~exact).flatten()
        if not len(todo):
            break
    r_lo, r_hi = torch.sigmoid(tau * lo_m), torch.sigmoid(tau * hi_m)
    rel = (r_lo + r_hi) / 2  # exact where lo = hi
    info = {"latents": int(n), "groups": int(len(centres)), "grouped": int((assign >= 0).sum()),
            "decoded_exactly": int(exact.sum())}
    if n == 0:
        return rel, info, (torch.zeros(Q), torch.zeros(Q))
    return rel, info, (r_lo.max(0).values, r_hi.max(0).values)
