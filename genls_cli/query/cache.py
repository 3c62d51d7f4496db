"""Fast 3D queries: every latent decoded once, kept as a low-rank code with an error bound.

Decoding every latent of a million-Gaussian field (3 levels, 1.8M latents) is a one-off per
field (where latents group, the grouped evaluation of :mod:`genls_cli.query.groups` needs none).
Relevancy needs only dot products of the decoded features with a few texts, and those are linear
in the feature. The features are decoded in the coordinates of the decoder's output span
(:attr:`genls_cli.models.numpy_decoder.NumpyDecoder.span`: every output f = W h + b of the last
layer is U g for k = H + 1 orthonormal columns U, 257 of 512 dimensions for the default decoder),
which is exact and spares half of the last layer and of the projection below: 0.24 MMAC a
latent instead of 0.37 (the default decoder is 0.24 MMAC in all, 0.43 TMAC for 1.8M latents).
The cache stores, for every latent, the unit feature φ_g (coordinates in U) projected onto an
r-dimensional PCA basis (r = 128, the basis from a sample of decoded features), as float32
coefficients c, plus the norm of the residual r = φ_g − (μ + Bᵀc), which lies outside the basis.
(float32, not float16: numpy converts float16 at about 3 ns a value, which was two thirds of a
warm query of 1.8M latents; the cache is twice as large on disk.)

A query computes φ̂·t = μ·t_g + c·(B t_g) with t_g = Uᵀt for the Q queries and M negatives:
N·r·(Q+M) MACs (φ·t = φ_g·t_g: the part of t outside the span never meets a feature). For a
unit text t, |φ·t − φ̂·t| = |r·t_⊥| ≤ ε(t) = |r|·|t_⊥| with t_⊥ the part of t_g outside the basis
(float32 rounding of c itself is covered by a slack of 1e-4), so a relevancy margin (φ·q − max
over negatives) is off by at most 2·max_t ε(t); with a threshold, every latent whose margin lies
within that bound of the threshold's is decoded again exactly, so **the selection equals exact
decoding's**; only the reported scores of the other latents are approximate, by at most the
bound (the benchmark measures the real error).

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
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from genls_cli.models.numpy_decoder import row_norms, unit
from genls_cli.query.field import LangField
from genls_cli.query.relevancy import Queries

RANK = 128
SAMPLE = 65_536
BATCH = 4096  # rows at once: temporaries of a few MB (fresh 100 MB ones fault their pages in, slowly)
CACHE_VERSION = 7
_SLACK = 1e-4  # float32 arithmetic in the bound itself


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
        """(rows with a latent (n,), approximate margins (n, Q), their error bound (n,)).

        For a text t, r·t = r·t_⊥ (the residual lies outside the basis: what rank r leaves out),
        so |r·t| ≤ |r| |t_⊥|; the margin is off by at most twice the
        largest of these over the texts."""
        T = queries.texts_matrix() @ self.span  # (Q+M, k): φ·t = φ_g·(Uᵀt), φ = U φ_g
        proj, off = T @ self.basis.T, T @ self.mean  # (Q+M, r), (Q+M,)
        # |t_⊥|² = |Uᵀt|² − |B Uᵀt|² (the part of t outside the span never meets a feature)
        t_out = np.sqrt(np.maximum((T * T).sum(1) - (proj * proj).sum(1), 0.0))
        idx, o = self.index[level], self.offset[level]
        n = len(idx)
        m = np.empty((n, queries.num), np.float32)
        bound = np.empty(n, np.float32)
        pt = np.ascontiguousarray(proj.T)
        for s in range(0, n, BATCH):
            e = min(s + BATCH, n)
            dots = self.coeffs[o + s : o + e] @ pt + off
            m[s:e] = queries.margins_from_dots(dots[:, : queries.num], dots[:, queries.num :])
            bound[s:e] = 2.0 * float(t_out.max()) * np.asarray(self.resid[o + s : o + e]) + _SLACK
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
    tau = queries.temperature
    idx, m, bound = cache.margins(queries, level)
    exact = np.zeros(len(idx), bool)
    q = queries

    T = q.texts_matrix()

    def redo(rows: np.ndarray) -> None:
        for s in range(0, len(rows), BATCH):
            part = rows[s : s + BATCH]
            d = field.decoder.dots(field.latents(level)[idx[part]], T)
            m[part] = q.margins_from_dots(d[:, : q.num], d[:, q.num :])
        exact[rows] = True

    if threshold is not None and 0.0 < threshold < 1.0 and len(idx):
        cut = math.log(threshold / (1.0 - threshold)) / tau  # the margin where relevancy = threshold
        redo(np.flatnonzero((np.abs(m - cut) <= bound[:, None]).any(1)))
    b = np.where(exact, 0.0, bound)[:, None]
    if exact_max and len(idx):
        best = (m - b).max(0)
        redo(np.flatnonzero(((m + b) >= best[None]).any(1) & ~exact))
        b = np.where(exact, 0.0, bound)[:, None]
    out = np.zeros((field.num, queries.num), np.float32)
    out[idx] = q.relevancy(m)
    span = (
        (q.relevancy(m - b).max(0), q.relevancy(m + b).max(0))
        if len(idx)
        else (np.zeros(queries.num, np.float32), np.zeros(queries.num, np.float32))
    )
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
    path = cache_dir() / cache_key(field, levels, rank)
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

    path = cache_dir() / f"{cache_key(field, (level,), 0)}.groups.npz"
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
    path = cache_dir() / cache_key(field, levels, rank)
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
    span = dec.span[0]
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
    bt = np.ascontiguousarray(basis.T)
    rec = np.empty((BATCH, k), np.float32)  # written in place: fresh temporaries cost a third more
    s = 0
    for lv, nz in blocks:
        z = field.latents(lv)
        for b in range(0, len(nz), BATCH):
            part = nz[b : b + BATCH]
            n = len(part)
            x = dec.span_features(z[part])
            x -= mean
            c = np.matmul(x, bt, out=coeffs[s : s + n])
            x -= np.matmul(c, basis, out=rec[:n])  # r = x − Bᵀ(Bx)
            resid[s : s + n] = row_norms(x)
            s += n
    stats = {
        "latents": int(total),
        "rank": rank,
        "max_residual": float(resid.max()) if total else 0.0,
        "mean_residual": float(resid.mean()) if total else 0.0,
        "basis_seconds": round(t1 - t0, 3),
        "decode_seconds": round(time.perf_counter() - t1, 3),
    }
    return FeatureCache(levels, index, offset, span, mean.astype(np.float32), basis, coeffs, resid, stats)


def _decode(dec, z: np.ndarray, k: int) -> np.ndarray:
    out = np.empty((len(z), k), np.float32)
    for s in range(0, len(z), BATCH):
        out[s : s + BATCH] = dec.span_features(z[s : s + BATCH])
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
