"""Fast per-Gaussian decoding: a residual codebook of the field's latents, decoded once and cached.

Decoding every latent of a million-Gaussian field exactly (3 levels, the default decoder: about
0.24 MMAC per latent, 0.7 TMAC in all) takes minutes on a CPU. Relevancy only needs the decoded
feature of each latent, and a fitted field has far fewer distinct semantics than Gaussians, so
genls quantises the latents instead:

1. two-stage residual vector quantisation (RVQ): k-means with ``K1`` centres on the latents of
   all levels, then ``K2`` centres on the residuals; a latent's code is the pair (a, b) and its
   approximation c1[a] + c2[b];
2. *refinement*: every latent whose approximation is farther than ``tolerance`` (L2, unit
   latents) from it is kept exact (its own table row), up to ``max_exact`` rows (the farthest
   first); so the error is bounded by ``tolerance`` except for rows beyond that cap, which the
   build reports;
3. the table (the distinct pairs in use, then the exact rows) is decoded once with the real
   decoder; a query scores the table (a few thousand rows) and gathers per Gaussian.

The codebook is cached per (PLY file identity, autoencoder sha256) as an ``.npz`` under
``$GENLS_CACHE/codebooks`` (default ``~/.cache/genls/codebooks``; ``$GENLS_CODEBOOKS`` overrides
the folder); a changed PLY
(size or modification time) or autoencoder gets a new one.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from genls_cli.query.field import LangField
from genls_cli.query.relevancy import Queries

K1 = 256
K2 = 256
TOLERANCE = 0.05
MAX_EXACT = 200_000
SAMPLE = 65_536
KMEANS_ITERS = 12
CACHE_VERSION = 1


@dataclass
class Codebook:
    levels: tuple[str, ...]
    codes: dict[str, torch.Tensor]  # level -> (N,) int64 row of ``features``, -1 = no latent
    features: torch.Tensor  # (U + E, D) float32 decoded table
    stats: dict = field(default_factory=dict)

    def scores(self, queries: Queries, level: str) -> torch.Tensor:
        """(N, Q) relevancy of every Gaussian at ``level``; 0 where it has no latent."""
        q = queries.to(self.features.device)
        table = q.scores(self.features)  # (T, Q)
        table = torch.cat([table, table.new_zeros(1, table.shape[1])])  # row -1 -> 0
        return table[self.codes[level]]


def cache_dir() -> Path:
    """``$GENLS_CODEBOOKS``, else ``$GENLS_CACHE/codebooks`` (default ``~/.cache/genls/codebooks``)."""
    if os.environ.get("GENLS_CODEBOOKS"):
        return Path(os.environ["GENLS_CODEBOOKS"])
    return Path(os.environ.get("GENLS_CACHE") or Path.home() / ".cache" / "genls") / "codebooks"


def cache_key(field: LangField, levels: tuple[str, ...], tolerance: float, max_exact: int) -> str:
    st = field.path.stat()
    ident = f"v{CACHE_VERSION}|{field.path.resolve()}|{st.st_size}|{st.st_mtime_ns}|{field.ae_sha256}|" \
            f"{','.join(levels)}|{K1}|{K2}|{tolerance}|{max_exact}"
    return hashlib.sha256(ident.encode()).hexdigest()[:32]


def get_codebook(field: LangField, levels: tuple[str, ...] | None = None, tolerance: float = TOLERANCE,
                 max_exact: int = MAX_EXACT, use_cache: bool = True, seed: int = 0) -> Codebook:
    """The field's codebook: from the cache when present, else built (and cached)."""
    levels = field.check_levels(levels)
    path = cache_dir() / f"{cache_key(field, levels, tolerance, max_exact)}.npz"
    if use_cache and path.is_file():
        try:
            return _load(path, levels, field.device)
        except (OSError, ValueError, KeyError):
            pass  # a damaged cache entry is rebuilt
    cb = build_codebook(field, levels, tolerance, max_exact, seed)
    if use_cache:
        try:
            _save(path, cb)
        except OSError:
            pass  # a read-only cache only costs the rebuild next time
    return cb


@torch.no_grad()
def build_codebook(field: LangField, levels: tuple[str, ...], tolerance: float = TOLERANCE,
                   max_exact: int = MAX_EXACT, seed: int = 0) -> Codebook:
    from genls_cli.query.maps import decode_map

    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(seed)
    blocks, owners = [], {}
    start = 0
    for lv in levels:
        z = field.latents(lv).float().cpu()
        nz = torch.nonzero(z.abs().amax(1) > 0).flatten()
        blocks.append(z[nz] / z[nz].norm(dim=1, keepdim=True))
        owners[lv] = (nz, start)
        start += len(nz)
    X = torch.cat(blocks) if blocks else torch.zeros(0, field.latent_dim)
    n = X.shape[0]
    if n == 0:
        feats = torch.zeros(0, 512)
        codes = {lv: torch.full((field.num,), -1, dtype=torch.int64) for lv in levels}
        return Codebook(levels, codes, feats, {"latents": 0})

    c1 = kmeans(X, K1, gen)
    a = assign(X, c1)
    R = X - c1[a]
    c2 = kmeans(R, K2, gen)
    b = assign(R, c2)
    approx = c1[a] + c2[b]
    err = (approx - X).norm(dim=1)
    pair = a * c2.shape[0] + b
    uniq, inv = torch.unique(pair, return_inverse=True)
    table = c1[uniq // c2.shape[0]] + c2[uniq % c2.shape[0]]
    row = inv.clone()
    # refinement: the worst approximations become exact rows, farthest first
    far = torch.nonzero(err > tolerance).flatten()
    if len(far) > max_exact:
        far = far[err[far].argsort(descending=True)[:max_exact]]
    row[far] = len(uniq) + torch.arange(len(far))
    table = torch.cat([table, X[far]])
    final_err = err.clone()
    final_err[far] = 0.0
    t1 = time.perf_counter()
    # stored as float16 in the cache: round here too, so a fresh and a cached codebook agree
    feats = decode_map(field.ae, table.to(field.device)).half().float()
    codes = {}
    for lv in levels:
        nz, s = owners[lv]
        c = torch.full((field.num,), -1, dtype=torch.int64)
        c[nz] = row[s:s + len(nz)]
        codes[lv] = c.to(field.device)
    stats = {"latents": int(n), "pairs": int(len(uniq)), "exact_rows": int(len(far)),
             "over_tolerance": int((final_err > tolerance).sum()), "tolerance": tolerance,
             "max_latent_error": float(final_err.max()), "mean_latent_error": float(final_err.mean()),
             "kmeans_seconds": round(t1 - t0, 3), "decode_seconds": round(time.perf_counter() - t1, 3)}
    return Codebook(levels, codes, feats, stats)


def kmeans(X: torch.Tensor, k: int, gen: torch.Generator, iters: int = KMEANS_ITERS,
           sample: int = SAMPLE) -> torch.Tensor:
    """Lloyd's k-means on a random sample of at most ``sample`` rows; centres start at distinct
    sampled rows, an emptied centre is moved to the worst-fitted row."""
    n = X.shape[0]
    S = X[torch.randperm(n, generator=gen)[:sample]] if n > sample else X
    uniq = torch.unique(S, dim=0)
    if len(uniq) <= k:
        return uniq.clone()
    C = uniq[torch.randperm(len(uniq), generator=gen)[:k]].clone()
    for _ in range(iters):
        idx = assign(S, C)
        sums = torch.zeros_like(C).index_add_(0, idx, S)
        counts = torch.bincount(idx, minlength=k).to(S.dtype)
        empty = counts == 0
        C = torch.where(empty[:, None], C, sums / counts.clamp_min(1)[:, None])
        if bool(empty.any()):
            d = (S - C[assign(S, C)]).pow(2).sum(1)
            worst = d.argsort(descending=True)[: int(empty.sum())]
            C[empty] = S[worst]
    return C


def assign(X: torch.Tensor, C: torch.Tensor, chunk: int = 262_144) -> torch.Tensor:
    """Index of the nearest centre of each row (squared L2), in chunks."""
    half_norm = 0.5 * C.pow(2).sum(1)
    out = torch.empty(X.shape[0], dtype=torch.int64)
    for s in range(0, X.shape[0], chunk):
        out[s:s + chunk] = (X[s:s + chunk] @ C.T - half_norm).argmax(1)
    return out


def _save(path: Path, cb: Codebook) -> None:
    from genls_cli.formats.atomic import atomic_path

    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"codes_{lv}": cb.codes[lv].cpu().numpy().astype(np.int32) for lv in cb.levels}
    arrays["features"] = cb.features.cpu().numpy().astype(np.float16)
    arrays["levels"] = np.array(",".join(cb.levels))
    arrays["stats"] = np.array(json.dumps(cb.stats))
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def _load(path: Path, levels: tuple[str, ...], device) -> Codebook:
    with np.load(path, allow_pickle=False) as z:
        if str(z["levels"]) != ",".join(levels):
            raise ValueError("levels differ")
        codes = {lv: torch.from_numpy(z[f"codes_{lv}"].astype(np.int64)).to(device) for lv in levels}
        feats = torch.from_numpy(z["features"].astype(np.float32)).to(device)
        stats = json.loads(str(z["stats"]))
    stats["cached"] = True
    return Codebook(levels, codes, feats, stats)
