"""Fast 3D queries: every latent decoded once, kept as a low-rank code with an error bound.

Decoding every latent of a million-Gaussian field (3 levels, the default decoder: 0.24 MMAC per
latent, 0.7 TMAC in all) takes 10-20 s on a CPU: too slow per query, fine once per field. Then
relevancy needs only dot products of the decoded features with a few texts, and those are linear
in the feature. So the cache stores, for every latent, the feature decoded exactly and projected
onto an r-dimensional PCA basis (r = 128, the basis from a sample of decoded features), as float16
coefficients c, plus the norms of the exact residual r = φ − (μ + Bᵀc) outside and inside the
basis (inside: the float16 rounding).

A query computes φ̂·t = μ·t + c·(B t) for the Q queries and M negatives: N·r·(Q+M) MACs. For a
unit text t, |φ·t − φ̂·t| ≤ ε(t) = |r_⊥|·|t_⊥| + |r_∥|·|B t|, so a relevancy margin (φ·q − max
over negatives) is off by at most 2·max_t ε(t); with a threshold, every latent whose margin lies
within that bound of the threshold's is decoded again exactly, so **the selection equals exact
decoding's**; only the reported scores of the other latents are approximate, by at most the
bound (the benchmark measures the real error).

The cache lives in ``$GENLS_CACHE/query`` (default ``~/.cache/genls/query``;
``$GENLS_QUERY_CACHE`` overrides the folder), one ``.npz`` per (PLY, autoencoder sha256, levels,
rank), the PLY named by path, inode, size, mtime and ctime (see :mod:`genls_cli.formats.sidecar`,
whose memory-mapped PLY sidecars ``genls query`` keeps in the ``ply`` subfolder): a changed PLY
or autoencoder gets a new one.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from genls_cli.query.field import LangField
from genls_cli.query.relevancy import Queries

RANK = 128
SAMPLE = 65_536
BATCH = 65_536
CACHE_VERSION = 4
_SLACK = 1e-4  # float32 arithmetic in the bound itself


@dataclass
class FeatureCache:
    levels: tuple[str, ...]
    index: dict[str, torch.Tensor]  # level -> (n,) int64: the Gaussians with a latent there, ascending
    offset: dict[str, int]  # level -> first row of its latents in coeffs / resid (rows are contiguous)
    mean: torch.Tensor  # (D,)
    basis: torch.Tensor  # (r, D), orthonormal rows
    coeffs: torch.Tensor  # (R, r) float16
    resid: torch.Tensor  # (R, 2) float32: |r_⊥| and |r_∥| of the residual r = φ − φ̂
    stats: dict = field(default_factory=dict)

    def margins(self, queries: Queries, level: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(rows with a latent (n,), approximate margins (n, Q), their error bound (n,)).

        For a text t, r·t = r_⊥·t_⊥ + r_∥·(Bᵀ B t), so |r·t| ≤ |r_⊥| |t_⊥| + |r_∥| |B t|, with r_⊥
        the part of the residual outside the basis (what rank r leaves out) and r_∥ the part
        inside (float16 rounding of the coefficients); the margin is off by at most twice the
        largest of these over the texts."""
        T = queries.texts_matrix().to(self.basis.device)
        proj, off = T @ self.basis.T, T @ self.mean  # (Q+M, r), (Q+M,)
        t_in = proj.norm(dim=1)
        t_out = (1.0 - t_in.pow(2)).clamp_min(0.0).sqrt()
        idx, o = self.index[level], self.offset[level]
        n = len(idx)
        dots = torch.empty(n, T.shape[0], dtype=torch.float32, device=self.basis.device)
        for s in range(0, n, BATCH):
            dots[s:s + BATCH] = torch.addmm(off, self.coeffs[o + s:o + min(s + BATCH, n)].float(), proj.T)
        m = queries.margins_from_dots(dots[:, :queries.num], dots[:, queries.num:])
        res = self.resid[o:o + n]
        per_text = res[:, :1] * t_out + res[:, 1:] * t_in  # (n, Q+M): bound on |φ·t − φ̂·t|
        return idx, m, 2.0 * per_text.max(dim=1).values + _SLACK


def scores(cache: FeatureCache, field: LangField, queries: Queries, level: str,
           threshold: float | None = None, exact_max: bool = False) -> tuple[torch.Tensor, dict]:
    """(N, Q) relevancy at ``level`` (0 where no latent) and how it was computed. With a
    ``threshold``, the latents whose side of it the bound cannot decide are decoded exactly;
    with ``exact_max`` also those that may hold a query's maximum. The stats' "max_span" is
    each query's maximum relevancy as an interval ((Q,), (Q,)), a point where exact."""
    from genls_cli.models.autoencoder import decode

    tau = queries.temperature
    idx, m, bound = cache.margins(queries, level)
    exact = torch.zeros(len(idx), dtype=torch.bool, device=m.device)
    q = queries.to(field.device)

    def redo(rows: torch.Tensor) -> None:
        for s in range(0, len(rows), BATCH):
            part = rows[s:s + BATCH]
            feats = decode(field.ae, field.latents(level)[idx[part]], normalize=True)
            m[part] = q.margins_from_dots(feats @ q.positives.T, feats @ q.negatives.T).to(m)
        exact[rows] = True

    if threshold is not None and 0.0 < threshold < 1.0 and len(idx):
        cut = math.log(threshold / (1.0 - threshold)) / tau  # the margin where relevancy = threshold
        redo(torch.nonzero(((m - cut).abs() <= bound[:, None]).any(1)).flatten())
    b = torch.where(exact, 0.0, bound)[:, None]
    if exact_max and len(idx):
        best = (m - b).max(0).values
        redo(torch.nonzero(((m + b) >= best[None]).any(1) & ~exact).flatten())
        b = torch.where(exact, 0.0, bound)[:, None]
    out = torch.zeros(field.num, queries.num, dtype=torch.float32, device=m.device)
    out[idx] = torch.sigmoid(tau * m)
    span = ((torch.sigmoid(tau * (m - b)).max(0).values, torch.sigmoid(tau * (m + b)).max(0).values) if len(idx)
            else (torch.zeros(queries.num), torch.zeros(queries.num)))
    return out, {"latents": int(len(idx)), "decoded_exactly": int(exact.sum()), "max_span": span}


# ---------------------------------------------------------------------------- build, save, load

def cache_dir() -> Path:
    """``$GENLS_QUERY_CACHE``, else ``$GENLS_CACHE/query`` (default ``~/.cache/genls/query``)."""
    from genls_cli.cache_root import cache_dir as genls_cache_dir

    return genls_cache_dir("query", "GENLS_QUERY_CACHE")


def cache_key(field: LangField, levels: tuple[str, ...], rank: int) -> str:
    """Names the PLY by :func:`genls_cli.formats.sidecar.stat_key` (path, inode, size, mtime and
    ctime: content rewritten in place with its old size and mtime still changes ctime)."""
    from genls_cli.formats.sidecar import stat_key

    ident = f"v{CACHE_VERSION}|{stat_key(field.path)}|{field.ae_sha256}|{','.join(levels)}|{rank}"
    return hashlib.sha256(ident.encode()).hexdigest()[:32]


def find_cache(field: LangField, levels: tuple[str, ...], rank: int = RANK) -> FeatureCache | None:
    """The field's rank-r feature cache when one is stored and loads, else None."""
    path = cache_dir() / f"{cache_key(field, levels, rank)}.npz"
    if path.is_file():
        try:
            return _load(path, levels, field.device)
        except (OSError, ValueError, KeyError):
            return None
    return None


def get_plan(field: LangField, level: str, use_cache: bool = True):
    """The grouping of ``level``'s latents (:func:`genls_cli.query.groups.plan`): (rows of the
    Gaussians with a latent, unit latents, assign, centres, radii, cached?), stored as
    ``<key>.groups.npz`` next to the feature caches."""
    from genls_cli.query.groups import GRID, MAX_RADIUS, MIN_GROUP, plan

    z = field.latents(level)
    idx = torch.nonzero(z.abs().amax(dim=1) > 0).flatten()
    zl = z[idx].cpu()
    path = cache_dir() / f"{cache_key(field, (level,), 0)}.groups.npz"
    ident = np.array([GRID, MAX_RADIUS, MIN_GROUP, len(idx)], np.float64)
    if use_cache and path.is_file():
        try:
            with np.load(path, allow_pickle=False) as f:
                if np.array_equal(f["ident"], ident):
                    assign = torch.from_numpy(f["assign"].astype(np.int64))
                    centres, radii = torch.from_numpy(f["centres"]), torch.from_numpy(f["radii"])
                    if (len(assign) == len(idx) and len(assign) and centres.ndim == 2 and centres.shape[1] == zl.shape[1]
                            and len(radii) == len(centres) and int(assign.max()) < len(centres)):
                        u = zl / zl.norm(dim=1, keepdim=True).clamp_min(1e-9)
                        # the radii are re-measured: a damaged file can cost speed, never correctness
                        keep = assign >= 0
                        d = torch.zeros(len(u))
                        d[keep] = (u[keep] - centres[assign[keep]]).norm(dim=1)
                        radii = torch.maximum(radii, torch.zeros(len(centres)).scatter_reduce_(0, assign[keep], d[keep], "amax"))
                        return idx, zl, (u, assign, centres, radii), True
        except (OSError, ValueError, KeyError):
            pass
    grouping = plan(zl)
    if use_cache:
        from genls_cli.formats.atomic import atomic_path

        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(path, suffix=".npz") as tmp:
                np.savez(tmp, ident=ident, assign=grouping[1].numpy().astype(np.int32),
                         centres=grouping[2].numpy(), radii=grouping[3].numpy())
        except OSError:
            pass
    return idx, zl, grouping, False


def get_cache(field: LangField, levels: tuple[str, ...] | None = None, rank: int = RANK, use_cache: bool = True,
              seed: int = 0) -> FeatureCache:
    """The field's feature cache: loaded when present, else built (and saved)."""
    levels = field.check_levels(levels)
    path = cache_dir() / f"{cache_key(field, levels, rank)}.npz"
    if use_cache and path.is_file():
        try:
            return _load(path, levels, field.device)
        except (OSError, ValueError, KeyError):
            pass  # a damaged entry is rebuilt
    cache = build_cache(field, levels, rank, seed)
    if use_cache:
        try:
            _save(path, cache)
        except OSError:
            pass  # an unwritable cache only costs the rebuild next time
    return cache


@torch.no_grad()
def build_cache(field: LangField, levels: tuple[str, ...], rank: int = RANK, seed: int = 0) -> FeatureCache:
    from genls_cli.models.autoencoder import decode

    t0 = time.perf_counter()
    index, offset, blocks, start = {}, {}, [], 0
    for lv in levels:
        nz = torch.nonzero(field.has_language(lv)).flatten()
        index[lv], offset[lv] = nz, start
        blocks.append((lv, nz))
        start += len(nz)
    total = start
    D = field.ae.in_dim
    # the PCA basis from a sample of decoded features
    gen = torch.Generator().manual_seed(seed)
    pick = torch.randperm(total, generator=gen)[:SAMPLE] if total > SAMPLE else torch.arange(total)
    pick = pick.to(field.device)
    sample_z = _gather(field, blocks, pick)
    sample = decode(field.ae, sample_z, normalize=True).float() if len(sample_z) else torch.zeros(0, D, device=field.device)
    mean = sample.mean(0) if len(sample) else torch.zeros(D, device=field.device)
    rank = min(rank, D)
    if len(sample) > 1:
        cov = (sample - mean).T @ (sample - mean) / len(sample)
        _, vecs = torch.linalg.eigh(cov.double())
        basis = vecs[:, -rank:].flip(1).T.float().contiguous()  # (r, D), largest first
    else:
        basis = torch.eye(D, device=field.device)[:rank]
    t1 = time.perf_counter()
    dev = field.device
    mean, basis = mean.to(dev), basis.to(dev)
    coeffs = torch.empty(total, rank, dtype=torch.float16, device=dev)
    resid = torch.empty(total, 2, dtype=torch.float32, device=dev)
    s = 0
    for lv, nz in blocks:
        z = field.latents(lv)
        for b in range(0, len(nz), BATCH):
            part = nz[b:b + BATCH]
            x = decode(field.ae, z[part], normalize=True).float() - mean
            exact_c = x @ basis.T
            c = exact_c.half()
            # r = φ − μ − Bᵀc splits into r_⊥ = x − Bᵀ(Bx) (outside the basis) and r_∥ = Bx − c
            # (the float16 rounding): two products with the basis instead of four
            resid[s:s + len(part), 0] = torch.addmm(x, exact_c, basis, alpha=-1.0).norm(dim=1)
            resid[s:s + len(part), 1] = (exact_c - c.float()).norm(dim=1)
            coeffs[s:s + len(part)] = c
            s += len(part)
    full = resid.norm(dim=1)
    stats = {"latents": int(total), "rank": rank, "max_residual": float(full.max()) if total else 0.0,
             "mean_residual": float(full.mean()) if total else 0.0,
             "basis_seconds": round(t1 - t0, 3), "decode_seconds": round(time.perf_counter() - t1, 3)}
    return FeatureCache(levels, index, offset, mean, basis, coeffs, resid, stats)


def _gather(field: LangField, blocks, pick: torch.Tensor) -> torch.Tensor:
    out, start = [], 0
    for lv, nz in blocks:
        mine = pick[(pick >= start) & (pick < start + len(nz))] - start
        out.append(field.latents(lv)[nz[mine]])
        start += len(nz)
    return torch.cat(out) if out else torch.zeros(0, field.latent_dim, device=field.device)


def _save(path: Path, c: FeatureCache) -> None:
    from genls_cli.formats.atomic import atomic_path

    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"index_{lv}": c.index[lv].cpu().numpy().astype(np.int32) for lv in c.levels}
    arrays["offsets"] = np.array([c.offset[lv] for lv in c.levels], np.int64)
    arrays.update(mean=c.mean.cpu().numpy(), basis=c.basis.cpu().numpy(), coeffs=c.coeffs.cpu().numpy(),
                  resid=c.resid.cpu().numpy(), levels=np.array(",".join(c.levels)), stats=np.array(json.dumps(c.stats)))
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def _load(path: Path, levels: tuple[str, ...], device) -> FeatureCache:
    with np.load(path, allow_pickle=False) as z:
        if str(z["levels"]) != ",".join(levels):
            raise ValueError("levels differ")
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(device)  # noqa: E731
        index = {lv: t(z[f"index_{lv}"].astype(np.int64)) for lv in levels}
        offset = {lv: int(o) for lv, o in zip(levels, z["offsets"])}
        cache = FeatureCache(levels, index, offset, t(z["mean"]), t(z["basis"]), t(z["coeffs"]), t(z["resid"]),
                             json.loads(str(z["stats"])))
    cache.stats["cached"] = True
    return cache
