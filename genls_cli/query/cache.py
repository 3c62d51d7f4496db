"""Fast 3D queries: every latent decoded once, kept as a low-rank code with an error bound.

Decoding every latent of a million-Gaussian field (3 levels, 1.8M latents) is a one-off per
field (where latents group, the grouped evaluation of :mod:`genls_cli.query.groups` needs none).
Relevancy needs only dot products of the decoded features with a few texts, and those are linear
in the feature. The features are decoded in the coordinates of the decoder's output span
(:attr:`genls_cli.models.numpy_decoder.NumpyDecoder.span`: every output f = W h + b of the last
layer is U g for k = H + 1 orthonormal columns U, 257 of 512 dimensions for the default decoder),
which is exact and spares half of the last layer and of the projection below: 0.24 MMAC a
latent instead of 0.37 (the default decoder is 0.24 MMAC in all, 0.43 TMAC for 1.8M latents).
The cache stores, for every latent, the unit feature φ_g (coordinates in U, decoded in float64
by :meth:`~genls_cli.models.numpy_decoder.NumpyDecoder.exact_span_features`) projected onto an
r-dimensional PCA basis (r = 128, the basis from a sample of decoded features), as float32
coefficients c, plus the norm of the residual r = φ_g − (μ + Bᵀc), which lies outside the basis.
(float32, not float16: numpy converts float16 at about 3 ns a value, which was two thirds of a
warm query of 1.8M latents; the cache is twice as large on disk.)

A query computes φ̂·t = μ·t_g + c·(B t_g) with t_g = Uᵀt for the Q queries and M negatives:
N·r·(Q+M) MACs (φ·t = φ_g·t_g: the part of t outside the span never meets a feature). For a
unit text t, |φ·t − φ̂·t| = |r·t_⊥| ≤ ε(t) = |r|·|t_⊥| with t_⊥ the part of t_g outside the basis
(plus the decode's own bound and the float32 rounding of c and of the projections, all derived
in :meth:`FeatureCache.margins`), so a relevancy margin (φ·q − max over negatives) is off by at
most twice that; the latents whose interval the threshold's cut or a maximum needs go to
:func:`genls_cli.query.exactness.finish`, so **the selection equals exact decoding's**; only the
reported scores of the other latents are approximate, by at most the bound (the benchmark measures the real error).

The cache lives in ``$GENLS_CACHE/query`` (default ``~/.cache/genls/query``;
``$GENLS_QUERY_CACHE`` overrides the folder), one folder of ``.npy`` arrays (memory-mapped when
read: a query touches only the rows it scores) per (PLY, autoencoder sha256, levels, rank), the
PLY named by path, inode, size, mtime and ctime (see :mod:`genls_cli.formats.sidecar`,
whose memory-mapped PLY sidecars ``genls query`` keeps in the ``ply`` subfolder): a changed PLY
or autoencoder gets a new one.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from genls_cli.cache_root import query_cache
from genls_cli.models.numpy_decoder import unit
from genls_cli.query.field import LangField
from genls_cli.query.relevancy import Queries

RANK = 128
SAMPLE = 65_536
BATCH = 4096  # rows at once: temporaries of a few MB (fresh 100 MB ones fault their pages in, slowly)
CACHE_VERSION = 8


@dataclass
class FeatureCache:
    levels: tuple[str, ...]
    index: dict[str, np.ndarray]  # level -> (n,) int64: the Gaussians with a latent there, ascending
    offset: dict[str, int]  # level -> first row of its latents in coeffs / resid (rows are contiguous)
    span: np.ndarray  # (D, k): the decoder's output span (NumpyDecoder.span[0]); the rest is in its coordinates
    mean: np.ndarray  # (k,)
    basis: np.ndarray  # (r, k), orthonormal rows
    coeffs: np.ndarray  # (R, r) float32
    resid: np.ndarray  # (R,) float32: |r| of the residual r = φ_g − φ̂_g, outside the basis
    stats: dict = field(default_factory=dict)

    def margins(self, queries: Queries, level: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows with a latent (n,), approximate margins (n, Q), a bound on their distance from the
        real margins (n,)).

        The stored feature x (float64, within ``decode_error`` of the real one for every unit
        text) is μ + Bᵀc + r exactly, r = x − Bᵀc for the stored float32 c. For a text t (t_g =
        Uᵀt): r·t_g = r·t_⊥ + (B r)·(B t_g) with t_⊥ = t_g − Bᵀ B t_g, and |B r| ≤ |Bx − c| +
        ‖I − BBᵀ‖ |c| (c is Bx rounded to float32); the query's float32 c·p + o (p = B t_g and o
        = μ·t_g rounded to float32) adds γ_{r+1}(|c||p| + |o|) + u(|c||p| + |o|). A margin is off
        by twice the largest of these over the texts, plus float32's subtraction."""
        from genls_cli.models.numpy_decoder import U64, gamma

        u32 = 2.0**-24
        B = self.basis.astype(np.float64)
        T = queries.texts_matrix().astype(np.float64) @ self.span.astype(np.float64)  # (Q+M, k)
        P = T @ B.T
        proj, off = P.astype(np.float32), (T @ self.mean.astype(np.float64)).astype(np.float32)
        t_out = float(np.linalg.norm(T - P @ B, axis=1).max(initial=0.0)) * (1 + 1e-12)
        r = B.shape[0]
        c_max = (1 + float(np.linalg.norm(self.mean))) * float(np.linalg.norm(B, 2)) * (1 + 4 * u32)
        p_max = float(np.linalg.norm(P, axis=1).max(initial=0.0)) * (1 + u32)
        o_max = float(np.abs(off).max(initial=0.0))
        orth = float(np.linalg.norm(np.eye(r) - B @ B.T, 2))
        br = (u32 + gamma(B.shape[1] + 2, U64)) * c_max + orth * c_max
        fixed = (
            br * p_max
            + (gamma(r + 1, u32) + u32) * (c_max * p_max + o_max)
            + float(self.stats.get("decode_error", np.inf)) * float(np.linalg.norm(T, axis=1).max(initial=0.0))
        )
        idx, o = self.index[level], self.offset[level]
        n = len(idx)
        m = np.empty((n, queries.num), np.float32)
        bound = np.empty(n)
        pt = np.ascontiguousarray(proj.T)
        for s in range(0, n, BATCH):
            e = min(s + BATCH, n)
            dots = self.coeffs[o + s : o + e] @ pt + off
            m[s:e] = queries.margins_from_dots(dots[:, : queries.num], dots[:, queries.num :])
            bound[s:e] = 2.0 * (t_out * np.asarray(self.resid[o + s : o + e], np.float64) + fixed) + 8 * u32
        return idx, m, bound


def scores(
    cache: FeatureCache,
    field: LangField,
    queries: Queries,
    level: str,
    threshold: float | None = None,
    exact_max: bool = False,
) -> tuple[np.ndarray, dict]:
    """(N, Q) relevancy at ``level`` (0 where no latent) and how it was computed. With a
    ``threshold``, the latents whose side of it the bound cannot decide are decoded exactly;
    with ``exact_max`` also those that may hold a query's maximum. The stats' "max_span" is
    each query's maximum relevancy as an interval ((Q,), (Q,)), a point where exact."""
    from genls_cli.query.exactness import finish, sigmoid64

    idx, m, bound = cache.margins(queries, level)
    z = field.latents(level)[idx]
    lo, hi = m - bound[:, None], m + bound[:, None]
    rel, exact, span = finish(
        field.decoder,
        z,
        queries,
        lo,
        hi,
        sigmoid64(queries, m).astype(np.float32),
        np.zeros(len(idx), bool),
        threshold,
        exact_max,
    )
    out = np.zeros((field.num, queries.num), np.float32)
    out[idx] = rel
    return out, {"latents": int(len(idx)), "decoded_exactly": int(exact.sum()), "max_span": span}


# ---------------------------------------------------------------------------- build, save, load


def cache_key(field: LangField, levels: tuple[str, ...], rank: int) -> str:
    """Names the PLY by :func:`genls_cli.formats.sidecar.stat_key` (path, inode, size, mtime and
    ctime: content rewritten in place with its old size and mtime still changes ctime)."""
    from genls_cli.formats.sidecar import stat_key

    ident = f"v{CACHE_VERSION}|{stat_key(field.path)}|{field.ae_sha256}|{','.join(levels)}|{rank}"
    return hashlib.sha256(ident.encode()).hexdigest()[:32]


def find_cache(field: LangField, levels: tuple[str, ...], rank: int = RANK) -> FeatureCache | None:
    """The field's rank-r feature cache when one is stored and loads, else None."""
    path = query_cache() / cache_key(field, levels, rank)
    if path.is_dir():
        try:
            return _load(path, levels)
        except (OSError, ValueError, KeyError, TypeError):
            return None
    return None


def get_plan(field: LangField, level: str, use_cache: bool = True):
    """The grouping of ``level``'s latents (:func:`genls_cli.query.groups.plan`): (rows of the
    Gaussians with a latent, their latents, (unit latents, assign, centres, radii), cached?),
    stored as ``<key>.groups.npz`` next to the feature caches."""
    from genls_cli.query.groups import GRID, MAX_RADIUS, MIN_GROUP, plan

    path = query_cache() / f"{cache_key(field, (level,), 0)}.groups.npz"
    ident = np.array([GRID, MAX_RADIUS, MIN_GROUP, field.num], np.float64)
    stored = _stored_plan(path, ident, field, level) if use_cache and path.is_file() else None
    if stored is not None:
        return (*stored, True)
    idx = np.flatnonzero(field.has_language(level))
    zl = np.asarray(field.latents(level)[idx], np.float32)
    grouping = plan(zl)
    if use_cache:
        from genls_cli.formats.atomic import atomic_path

        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(path, suffix=".npz") as tmp:
                np.savez(
                    tmp,
                    ident=ident,
                    index=idx.astype(np.int32),
                    assign=grouping[1].astype(np.int32),
                    centres=grouping[2],
                    radii=grouping[3],
                )
        except OSError:
            pass
    return idx, zl, grouping, False


def _stored_plan(path: Path, ident: np.ndarray, field: LangField, level: str):
    """(rows, latents, grouping) from a stored grouping that fits the field, else None. Its radii
    are measured again: a damaged file can cost speed, never correctness."""
    z = field.latents(level)
    try:
        with np.load(path, allow_pickle=False) as f:
            if not np.array_equal(f["ident"], ident):
                return None
            idx, assign = f["index"].astype(np.int64), f["assign"].astype(np.int64)
            centres, radii = f["centres"], f["radii"]
        rows_ok = not len(idx) or (idx[0] >= 0 and idx[-1] < field.num and (np.diff(idx) > 0).all())
        if (
            len(assign) != len(idx)
            or not rows_ok
            or centres.ndim != 2
            or centres.shape[1] != z.shape[1]
            or len(radii) != len(centres)
            or (len(assign) and int(assign.max()) >= len(centres))
        ):
            return None
    except (OSError, ValueError, KeyError, IndexError, TypeError):  # a damaged file
        return None
    zl = np.asarray(z[idx], np.float32)
    if len(zl) and not (np.abs(zl).max(1) > 0).all():
        return None
    u = unit(zl)
    keep = assign >= 0
    d = np.linalg.norm(u[keep] - centres[assign[keep]], axis=1)
    measured = np.zeros(len(centres), np.float32)
    np.maximum.at(measured, assign[keep], d.astype(np.float32))
    return idx, zl, (u, assign, centres, np.maximum(radii, measured))


def get_cache(
    field: LangField, levels: tuple[str, ...] | None = None, rank: int = RANK, use_cache: bool = True, seed: int = 0
) -> FeatureCache:
    """The field's feature cache: loaded when present, else built (straight into its folder when
    the cache folder can take it) and saved."""
    from genls_cli.formats.atomic import ArrayFolder

    levels = field.check_levels(levels)
    path = query_cache() / cache_key(field, levels, rank)
    if use_cache and path.is_dir():
        try:
            return _load(path, levels)
        except (OSError, ValueError, KeyError, TypeError):
            pass  # a damaged entry is rebuilt
    if not use_cache:
        return build_cache(field, levels, rank, seed)
    folder = ArrayFolder(path)
    try:
        folder.open()
    except OSError:  # an unwritable cache only costs the rebuild next time
        return build_cache(field, levels, rank, seed)
    try:
        cache = build_cache(field, levels, rank, seed, folder=folder)
        try:
            _save(folder, cache)
        except OSError:
            pass
    finally:
        folder.close()  # the temporary folder, when not committed
    return cache


def build_cache(
    field: LangField, levels: tuple[str, ...], rank: int = RANK, seed: int = 0, folder=None
) -> FeatureCache:
    """Decode every latent of ``levels`` once. With ``folder`` (a :class:`genls_cli.formats.atomic.
    ArrayFolder` with room), the coefficients and residuals are written into its memory-mapped
    files as they are made."""
    t0 = time.perf_counter()
    dec = field.decoder
    index, offset, blocks, start = {}, {}, [], 0
    for lv in levels:
        nz = np.flatnonzero(field.has_language(lv))
        index[lv], offset[lv] = nz, start
        blocks.append((lv, nz))
        start += len(nz)
    total = start
    span = dec._span64[0]
    k = span.shape[1]  # features are decoded in the k coordinates of the decoder's output span
    # the PCA basis from a sample of decoded features
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.permutation(total)[:SAMPLE]) if total > SAMPLE else np.arange(total)
    sample = _decode(dec, _gather(field, blocks, pick), k)
    mean = sample.mean(0) if len(sample) else np.zeros(k, np.float32)
    rank = min(rank, k)
    if len(sample) > 1:
        x = (sample - mean).astype(np.float64)
        _, vecs = np.linalg.eigh(x.T @ x / len(sample))
        basis = np.ascontiguousarray(vecs[:, -rank:][:, ::-1].T, np.float32)  # (r, k), largest first
    else:
        basis = np.eye(k, dtype=np.float32)[:rank]
    t1 = time.perf_counter()
    if folder is not None and folder.has_room(total * (rank + 1) * 4):
        coeffs, resid = folder.empty("coeffs", (total, rank), np.float32), folder.empty("resid", (total,), np.float32)
    else:
        coeffs, resid = np.empty((total, rank), np.float32), np.empty(total, np.float32)
    s, decode_error = 0, 0.0
    b64 = basis.astype(np.float64)
    for lv, nz in blocks:
        z = field.latents(lv)
        for b in range(0, len(nz), BATCH):
            part = nz[b : b + BATCH]
            n = len(part)
            x, err = dec.exact_span_features(z[part])  # float64, within err of the real feature
            decode_error = max(decode_error, float(err.max(initial=0.0)))
            x -= mean
            c = coeffs[s : s + n]
            c[...] = x @ b64.T
            x -= c.astype(np.float64) @ b64  # r = x − Bᵀc, c as stored
            # |r| rounded up past float64's rounding of r and float32's of |r|
            rn = np.sqrt(np.einsum("ij,ij->i", x, x)) * (1 + 1e-12) + 1e-15
            resid[s : s + n] = np.nextafter(rn.astype(np.float32), np.float32(np.inf))
            s += n
    stats = {
        "latents": int(total),
        "rank": rank,
        "max_residual": float(resid.max()) if total else 0.0,
        "decode_error": decode_error,
        "mean_residual": float(resid.mean()) if total else 0.0,
        "basis_seconds": round(t1 - t0, 3),
        "decode_seconds": round(time.perf_counter() - t1, 3),
    }
    return FeatureCache(levels, index, offset, span, mean.astype(np.float32), basis, coeffs, resid, stats)


def _decode(dec, z: np.ndarray, k: int) -> np.ndarray:
    out = np.empty((len(z), k), np.float32)
    for s in range(0, len(z), BATCH):
        out[s : s + BATCH] = dec.exact_span_features(z[s : s + BATCH])[0]
    return out


def _gather(field: LangField, blocks, pick: np.ndarray) -> np.ndarray:
    out, start = [], 0
    for lv, nz in blocks:
        mine = pick[(pick >= start) & (pick < start + len(nz))] - start
        out.append(np.asarray(field.latents(lv)[nz[mine]], np.float32))
        start += len(nz)
    return np.concatenate(out) if out else np.zeros((0, field.latent_dim), np.float32)


def _save(folder, c: FeatureCache) -> None:
    """The cache into ``folder`` (an :class:`~genls_cli.formats.atomic.ArrayFolder`), committed;
    nothing when its coefficients did not fit there."""
    if not {"coeffs", "resid"} <= folder.made:
        return
    for lv in c.levels:
        folder.save(f"index_{lv}", c.index[lv].astype(np.int32))
    for name in ("span", "mean", "basis"):
        folder.save(name, getattr(c, name))
    folder.commit(
        {
            "version": CACHE_VERSION,
            "levels": list(c.levels),
            "offsets": [c.offset[lv] for lv in c.levels],
            "stats": c.stats,
        }
    )


def _load(path: Path, levels: tuple[str, ...]) -> FeatureCache:
    doc = json.loads((path / "manifest.json").read_text())
    if doc.get("version") != CACHE_VERSION or doc.get("levels") != list(levels):
        raise ValueError("another version or other levels")
    arr = {
        name: np.load(path / f"{name}.npy", mmap_mode="r", allow_pickle=False)
        for name in ("span", "mean", "basis", "coeffs", "resid")
    }
    index = {lv: np.load(path / f"index_{lv}.npy", allow_pickle=False).astype(np.int64) for lv in levels}
    offset = {lv: int(o) for lv, o in zip(levels, doc["offsets"])}
    R, r = arr["coeffs"].shape
    k = arr["mean"].shape[0]
    if (
        arr["basis"].shape != (r, k)
        or arr["span"].ndim != 2
        or arr["span"].shape[1] != k
        or arr["resid"].shape != (R,)
        or arr["coeffs"].dtype != np.float32
        or sum(len(v) for v in index.values()) != R
        or any(offset[lv] + len(index[lv]) > R for lv in levels)
    ):
        raise ValueError("shapes")
    cache = FeatureCache(
        levels,
        index,
        offset,
        np.asarray(arr["span"]),
        np.asarray(arr["mean"]),
        np.asarray(arr["basis"]),
        arr["coeffs"],
        arr["resid"],
        dict(doc.get("stats", {})),
    )
    cache.stats["cached"] = True
    return cache
