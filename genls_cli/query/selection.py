"""3D: relevancy of every Gaussian (no cameras), the selection and its summary."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from genls_cli.query.field import LangField
from genls_cli.models.autoencoder import decode
from genls_cli.query.maps import DECODE_BATCH
from genls_cli.query.groups import TOLERANCE
from genls_cli.query.relevancy import Queries


@torch.no_grad()
def gaussian_relevancy(field: LangField, queries: Queries, levels: tuple[str, ...] | None = None,
                       exact: bool = False, cache=None, threshold: float | None = None,
                       batch_size: int = DECODE_BATCH, info: dict | None = None,
                       tolerance: float = TOLERANCE) -> dict[str, torch.Tensor]:
    """{level: (N, Q)} relevancy of each Gaussian's latent; 0 for Gaussians without a latent there.

    ``exact`` decodes every latent with the decoder (batched; nothing 512-d is kept). Otherwise,
    per level: ``cache`` when given (a :class:`genls_cli.query.cache.FeatureCache`), else a stored
    feature cache of the field, else, when at least half of the level's latents fall in tight
    groups, the grouped evaluation of :mod:`genls_cli.query.groups` (proven intervals, every
    undecided latent decoded; the grouping is stored), else a feature cache built now (and
    stored). Both keep ``> threshold`` (counts and selections) and each level's maximum exact;
    grouped scores are within ``tolerance`` of exact, cached ones within the cache's proven bound.
    ``info`` (a dict) receives per level the counts of latents decoded at query time, the
    method ("groups" or "cache") and whether its stored data was reused ("cached")."""
    levels = field.check_levels(levels)
    if not exact:
        from genls_cli.query.cache import find_cache, get_cache, get_plan, scores
        from genls_cli.query.groups import MIN_COVERAGE

        out, rest, plans, spans = {}, [], {}, {}
        stored = cache if cache is not None else find_cache(field, levels)
        for lv in levels:
            if stored is not None:
                rest.append(lv)
                continue
            idx, zl, grouping, cached = get_plan(field, lv)
            if len(idx) and int((grouping[1] >= 0).sum()) < MIN_COVERAGE * len(idx):
                rest.append(lv)
                continue
            plans[lv] = idx, zl, grouping
            out[lv], stats, spans[lv] = _grouped(field, queries, threshold, tolerance, plans[lv], False)
            if info is not None:
                info[lv] = {**stats, "method": "groups", "cached": cached}
        c = None
        if rest:
            c = stored if stored is not None else get_cache(field, tuple(rest))
            for lv in rest:
                out[lv], stats = scores(c, field, queries, lv, threshold)
                spans[lv] = stats.pop("max_span")
                if info is not None:
                    info[lv] = {**stats, "method": "cache", "cached": bool(c.stats.get("cached"))}
        # the best level (select's choice) must be exact decoding's: where the maxima's
        # intervals do not prove it, every level's possible maxima are decoded
        for lv in _unsettled(spans, out, queries.num):
            if lv in plans:
                out[lv], stats, spans[lv] = _grouped(field, queries, threshold, tolerance, plans[lv], True)
            else:
                out[lv], stats = scores(c, field, queries, lv, threshold, exact_max=True)
                spans[lv] = stats.pop("max_span")
            if info is not None:
                info[lv].update(decoded_exactly=stats["decoded_exactly"])
        return {lv: out[lv] for lv in levels}
    q = queries.to(field.device)
    out = {}
    for lv in levels:
        z = field.latents(lv)
        idx = torch.nonzero(field.has_language(lv)).flatten()
        rel = torch.zeros(field.num, queries.num, dtype=torch.float32, device=z.device)
        for s in range(0, len(idx), batch_size):
            part = idx[s:s + batch_size]
            rel[part] = q.scores(decode(field.ae, z[part], batch_size=batch_size, normalize=True))
        out[lv] = rel
        if info is not None:
            info[lv] = {"latents": int(len(idx)), "decoded_exactly": int(len(idx))}
    return out


def _grouped(field, queries, threshold, tolerance, plan, exact_max):
    from genls_cli.query.groups import grouped_scores

    idx, zl, grouping = plan
    rel = torch.zeros(field.num, queries.num, dtype=torch.float32)
    r, stats, span = grouped_scores(field.ae, zl, queries, threshold, tolerance, grouping, exact_max=exact_max)
    rel[idx.cpu()] = r
    return rel.to(field.device), stats, span


def _unsettled(spans: dict, out: dict, nq: int) -> list[str]:
    """Levels for which some query's membership in :func:`select`'s tied set (maximum within
    ``TIE`` of the top level's) is not proven by the maxima's intervals ``spans`` ({level:
    (lo (Q,), hi (Q,))}). A level is surely in when its lower end is within TIE of every upper
    end, surely out when its upper end is more than TIE below some lower end; when any level is
    neither, every level's maximum is made exact (then all are points)."""
    todo: set[str] = set()
    if not spans:
        return []
    for qi in range(nq):
        iv = {lv: (float(spans[lv][0][qi]), float(spans[lv][1][qi])) for lv in out}
        top_lo, top_hi = max(a for a, _ in iv.values()), max(b for _, b in iv.values())
        if any(not (lo >= top_hi - TIE or hi < top_lo - TIE) for lo, hi in iv.values()):
            todo.update(lv for lv in spans if iv[lv][0] < iv[lv][1])  # make every interval a point
    return sorted(todo)


@dataclass
class Selection:
    text: str
    level: str  # the best level: where the query's highest relevancy is reached
    index: np.ndarray  # (n,) indices of the selected Gaussians
    max_score: float
    mean_score: float  # over the selected Gaussians (0 when none)
    per_level: dict  # level -> {"count", "max"}

    def summary(self, means: np.ndarray) -> dict:
        pts = means[self.index].astype(np.float64)
        box = {"min": pts.min(0).round(6).tolist(), "max": pts.max(0).round(6).tolist()} if len(pts) else None
        return {"query": self.text, "count": int(len(self.index)), "best_level": self.level,
                "max_score": round(self.max_score, 6), "mean_score": round(self.mean_score, 6),
                "centroid": pts.mean(0).round(6).tolist() if len(pts) else None, "bbox": box,
                "levels": self.per_level}


TIE = 1e-4  # levels whose maximum relevancy is within this of the top level's count as tied


def select(rel: dict[str, torch.Tensor], texts: list[str], threshold: float) -> list[Selection]:
    """Per query: the level with the highest maximum relevancy, and the Gaussians above
    ``threshold`` there. Levels whose maximum is within ``TIE`` of the highest are tied (float32
    rounding alone moves a maximum by ~1e-7; relevancy saturates near 1 at several levels): the
    tied level selecting the most Gaussians wins, the first in level order on equal counts."""
    out = []
    levels = list(rel)
    for qi, text in enumerate(texts):
        per = {}
        for lv in levels:
            r = rel[lv][:, qi]
            per[lv] = {"count": int((r > threshold).sum()), "max": round(float(r.max()) if len(r) else 0.0, 6)}
        top = max(float(rel[lv][:, qi].max()) if len(rel[lv]) else 0.0 for lv in levels)
        tied = [lv for lv in levels if (float(rel[lv][:, qi].max()) if len(rel[lv]) else 0.0) >= top - TIE]
        best = max(tied, key=lambda lv: per[lv]["count"])  # the first of equal counts
        r = rel[best][:, qi]
        idx = torch.nonzero(r > threshold).flatten()
        sel = r[idx]
        out.append(Selection(text, best, idx.cpu().numpy(), float(r.max()) if len(r) else 0.0,
                             float(sel.mean()) if len(sel) else 0.0, per))
    return out


def query_doc(ply, queries: Queries, threshold: float, levels: tuple[str, ...], maps: str = "genls") -> dict:
    """The head of ``genls query``'s JSON document (the results follow under "gaussians" / "views")."""
    return {"ply": str(ply), "queries": list(queries.texts), "threshold": threshold, "levels": list(levels),
            "negatives": queries.negative_texts, "compete": queries.compete, "maps": maps}


def write_selections(field: LangField, sels: list[Selection], output=None) -> list[dict]:
    """The summaries of ``sels`` (``genls query``'s "gaussians" entries) and, with ``output``, the
    selected Gaussians as PLYs: ``output`` itself for one query, ``OUTPUT_<query slug>.ply`` per
    query for several (with the query and its level in the PLY's metadata). An empty selection
    writes nothing and its "output" is null."""
    from genls_cli.formats.ply import write_ply
    from genls_cli.query.outputs import selection_paths

    out = []
    paths = selection_paths(output, [sel.text for sel in sels]) if output is not None else []
    for qi, sel in enumerate(sels):
        s = sel.summary(field.means)
        if output is not None:
            if len(sel.index):
                sub = field.cloud.subset(sel.index)
                sub.meta = {**sub.meta, "query": sel.text.replace("\n", " "), "query_level": sel.level}
                write_ply(paths[qi], sub)
                s["output"] = str(paths[qi])
            else:
                s["output"] = None
        out.append(s)
    return out
