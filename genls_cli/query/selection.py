"""3D: relevancy of every Gaussian (no cameras), the selection and its summary."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from genls_cli.query.field import LangField
from genls_cli.query.groups import TOLERANCE
from genls_cli.query.relevancy import Queries


@dataclass
class Plan:
    """How each level of a field is scored, with everything that does not depend on the texts
    already loaded or built: per level the grouping (``grouped``: rows, latents, grouping) or the
    rank-r feature cache (``cache``, one for every level it serves)."""

    levels: tuple[str, ...]
    grouped: dict  # level -> (rows with a latent, their latents, grouping) (query.cache.get_plan)
    cache: object | None  # a query.cache.FeatureCache over the other levels
    cached: dict  # level -> whether its stored grouping / cache was reused
    seconds: float = 0.0  # spent making (or loading) the above


def plan_levels(field: LangField, levels: tuple[str, ...] | None = None, cache=None) -> Plan:
    """The text-independent half of :func:`gaussian_relevancy`: per level, ``cache`` when given
    (a :class:`genls_cli.query.cache.FeatureCache`), else a stored feature cache of the field,
    else, when at least half of the level's latents fall in tight groups, the grouped evaluation
    of :mod:`genls_cli.query.groups` (the grouping is stored), else a feature cache built now
    (and stored). ``genls query`` runs it while CLIP encodes the texts."""
    from genls_cli.query.cache import find_cache, get_cache, get_plan
    from genls_cli.query.groups import MIN_COVERAGE

    t = time.perf_counter()
    levels = field.check_levels(levels)
    stored = cache if cache is not None else find_cache(field, levels)
    grouped, rest, cached = {}, [], {}
    for lv in levels:
        if stored is not None:
            rest.append(lv)
            continue
        idx, zl, grouping, cached[lv] = get_plan(field, lv)
        if len(idx) and int((grouping[1] >= 0).sum()) < MIN_COVERAGE * len(idx):
            rest.append(lv)
            continue
        grouped[lv] = idx, zl, grouping
    c = None
    if rest:
        c = stored if stored is not None else get_cache(field, tuple(rest))
        cached.update({lv: bool(c.stats.get("cached")) for lv in rest})
    return Plan(levels, grouped, c, cached, time.perf_counter() - t)


def gaussian_relevancy(
    field: LangField,
    queries: Queries,
    levels: tuple[str, ...] | None = None,
    exact: bool = False,
    cache=None,
    threshold: float | None = None,
    info: dict | None = None,
    tolerance: float = TOLERANCE,
    plan: Plan | None = None,
) -> dict[str, np.ndarray]:
    """{level: (N, Q) float32} relevancy of each Gaussian's latent; 0 for Gaussians without a
    latent there. Numpy throughout (the field's :class:`~genls_cli.models.numpy_decoder.
    NumpyDecoder`): a 3D query never imports torch.

    ``exact`` decodes every latent (batched; nothing 512-d is kept). Otherwise each level is
    scored as ``plan`` (default :func:`plan_levels` with ``cache``) says. Both methods keep
    ``> threshold`` (counts and selections) and each level's maximum exact; grouped scores are
    within ``tolerance`` of exact, cached ones within the cache's proven bound. ``info`` (a dict)
    receives per level the counts of latents decoded at query time, the method ("groups" or
    "cache") and whether its stored data was reused ("cached")."""
    if exact:
        return _exact(field, queries, field.check_levels(levels), info, threshold)
    from genls_cli.query.cache import scores

    plan = plan if plan is not None else plan_levels(field, levels, cache)

    def score(lv: str, exact_max: bool) -> dict:
        """(level's relevancy into out, its maximum's interval into spans); returns the stats."""
        if lv in plan.grouped:
            out[lv], stats, spans[lv] = _grouped(field, queries, threshold, tolerance, plan.grouped[lv], exact_max)
        else:
            out[lv], stats = scores(plan.cache, field, queries, lv, threshold, exact_max=exact_max)
            spans[lv] = stats.pop("max_span")
        return stats

    out, spans = {}, {}
    for lv in plan.levels:
        stats = score(lv, False)
        if info is not None:
            info[lv] = {**stats, "method": "groups" if lv in plan.grouped else "cache", "cached": plan.cached[lv]}
    # the best level (select's choice) must be exact decoding's: where the maxima's
    # intervals do not prove it, every level's possible maxima are decoded
    for lv in _unsettled(spans, out, queries.num):
        stats = score(lv, True)
        if info is not None:
            info[lv].update(decoded_exactly=stats["decoded_exactly"])
    return out


def _exact(
    field: LangField, queries: Queries, levels: tuple[str, ...], info: dict | None, threshold: float | None
) -> dict[str, np.ndarray]:
    """Every latent decoded (:func:`genls_cli.query.exactness.decode`, batched), every decision
    and maximum settled as :func:`genls_cli.query.exactness.finish` settles them."""
    from genls_cli.query.exactness import finish

    out = {}
    for lv in levels:
        idx = np.flatnonzero(field.has_language(lv))
        z = field.latents(lv)[idx]
        n, Q = len(idx), queries.num
        inf = np.full((n, Q), np.inf)
        r, _, _ = finish(
            field.decoder, z, queries, -inf, inf, np.zeros((n, Q), np.float32), np.zeros(n, bool), threshold, True
        )
        rel = np.zeros((field.num, Q), np.float32)
        rel[idx] = r
        out[lv] = rel
        if info is not None:
            info[lv] = {"latents": int(n), "decoded_exactly": int(n)}
    return out


def _grouped(field, queries, threshold, tolerance, plan, exact_max):
    from genls_cli.query.groups import grouped_scores

    idx, zl, grouping = plan
    rel = np.zeros((field.num, queries.num), np.float32)
    r, stats, span = grouped_scores(field.decoder, zl, queries, threshold, tolerance, grouping, exact_max=exact_max)
    rel[idx] = r
    return rel, stats, span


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
        return {
            "query": self.text,
            "count": int(len(self.index)),
            "best_level": self.level,
            "max_score": round(self.max_score, 6),
            "mean_score": round(self.mean_score, 6),
            "centroid": pts.mean(0).round(6).tolist() if len(pts) else None,
            "bbox": box,
            "levels": self.per_level,
        }


TIE = 1e-4  # levels whose maximum relevancy is within this of the top level's count as tied


def select(rel: dict[str, np.ndarray], texts: list[str], threshold: float) -> list[Selection]:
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
        idx = np.flatnonzero(r > threshold)
        sel = r[idx]
        out.append(
            Selection(text, best, idx, float(r.max()) if len(r) else 0.0, float(sel.mean()) if len(sel) else 0.0, per)
        )
    return out


def query_doc(ply, queries: Queries, threshold: float, levels: tuple[str, ...], maps: str = "genls") -> dict:
    """The head of ``genls query``'s JSON document (the results follow under "gaussians" / "views")."""
    return {
        "ply": str(ply),
        "queries": list(queries.texts),
        "threshold": threshold,
        "levels": list(levels),
        "negatives": queries.negative_texts,
        "compete": queries.compete,
        "maps": maps,
    }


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
