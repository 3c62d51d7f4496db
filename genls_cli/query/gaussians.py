"""3D: relevancy of every Gaussian (no cameras), the selection and its summary."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from genls_cli.query.field import LangField
from genls_cli.query.maps import DECODE_BATCH, decode_map
from genls_cli.query.relevancy import Queries


@torch.no_grad()
def gaussian_relevancy(field: LangField, queries: Queries, levels: tuple[str, ...] | None = None,
                       exact: bool = False, cache=None, threshold: float | None = None,
                       batch_size: int = DECODE_BATCH, info: dict | None = None) -> dict[str, torch.Tensor]:
    """{level: (N, Q)} relevancy of each Gaussian's latent; 0 for Gaussians without a latent there.

    ``exact`` decodes every latent with the decoder (batched; nothing 512-d is kept). Otherwise
    the field's feature cache is used (``cache`` to pass one already built; see
    :mod:`genls_cli.query.cache`): scores within a proven bound of exact, and with a
    ``threshold`` the undecided latents are decoded exactly, so ``> threshold`` is exact.
    ``info`` (a dict) receives per-level counts of latents decoded at query time."""
    levels = field.check_levels(levels)
    if not exact:
        from genls_cli.query.cache import get_cache, scores

        c = cache if cache is not None else get_cache(field, levels)
        out = {}
        for lv in levels:
            out[lv], stats = scores(c, field, queries, lv, threshold)
            if info is not None:
                info[lv] = stats
        return out
    q = queries.to(field.device)
    out = {}
    for lv in levels:
        z = field.latents(lv)
        idx = torch.nonzero(field.has_language(lv)).flatten()
        rel = torch.zeros(field.num, queries.num, dtype=torch.float32, device=z.device)
        for s in range(0, len(idx), batch_size):
            part = idx[s:s + batch_size]
            rel[part] = q.scores(decode_map(field.ae, z[part], batch_size=batch_size))
        out[lv] = rel
        if info is not None:
            info[lv] = {"latents": int(len(idx)), "decoded_exactly": int(len(idx))}
    return out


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


def select(rel: dict[str, torch.Tensor], texts: list[str], threshold: float) -> list[Selection]:
    """Per query: the level with the highest maximum relevancy (ties: the one selecting more
    Gaussians), and the Gaussians above ``threshold`` there."""
    out = []
    levels = list(rel)
    for qi, text in enumerate(texts):
        per = {}
        for lv in levels:
            r = rel[lv][:, qi]
            per[lv] = {"count": int((r > threshold).sum()), "max": round(float(r.max()) if len(r) else 0.0, 6)}
        best = max(levels, key=lambda lv: (per[lv]["max"], per[lv]["count"]))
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


def selection_paths(output, texts: list[str]) -> list:
    """The PLY of each query's selection: ``output`` for one query, ``OUTPUT_<query slug>.ply``
    per query for several."""
    from pathlib import Path

    from genls_cli.query.outputs import slug

    output = Path(output)
    if len(texts) == 1:
        return [output]
    taken: set[str] = set()
    suffix = output.suffix or ".ply"
    return [output.with_name(f"{output.stem}_{slug(t, taken)}{suffix}") for t in texts]


def write_selections(field: LangField, sels: list[Selection], output=None) -> list[dict]:
    """The summaries of ``sels`` (``genls query``'s "gaussians" entries) and, with ``output``, the
    selected Gaussians as PLYs: ``output`` itself for one query, ``OUTPUT_<query slug>.ply`` per
    query for several (with the query and its level in the PLY's metadata). An empty selection
    writes nothing and its "output" is null."""
    from genls_cli.formats.ply import write_ply

    out = []
    paths = selection_paths(output, [sel.text for sel in sels]) if output is not None else []
    for qi, sel in enumerate(sels):
        s = sel.summary(field.cloud.means)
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
