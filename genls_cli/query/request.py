"""``genls query`` as one call: :func:`run_query` takes a :class:`QueryRequest` and returns the
command's JSON document, writing the outputs it asks for (selection PLYs in 3D; heatmaps, masks
and query.json in 2D). The command parses flags into a request and reports; Python callers use
the same entry.

The 3D path from the request to the decoder (docs/design.md, "Relevancy and queries"): this
module → :mod:`~genls_cli.query.relevancy` (the text store; new texts encoded in a child process
meanwhile) → :mod:`~genls_cli.query.field` (open the field: sidecar, autoencoder, sha256 check) →
:mod:`~genls_cli.query.selection` (score every Gaussian) → :mod:`~genls_cli.query.cache` (stored features, groupings) →
:mod:`~genls_cli.query.groups` (grouped levels) → :mod:`genls_cli.models.numpy_decoder` (decode);
tests/test_query_path.py measures it. The path is numpy: with the texts' embeddings stored, a 3D
query imports no torch.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from genls_cli.choices import Maps
from genls_cli.models.clip import DEFAULT_CLIP_MODEL, DEFAULT_CLIP_PRETRAINED


@dataclass
class QueryRequest:
    """What ``genls query`` is asked, flags checked (see the command's help for each)."""

    ply: Path
    ae: Path
    texts: list[str]  # the queries as given: run_query cleans them (and the negatives) once
    threshold: float = 0.5
    levels: tuple[str, ...] | None = None  # None: every level of the field
    negatives: Sequence[str] = ()
    compete: bool = False
    exact: bool = False
    maps: Maps | str = Maps.genls
    output: Path | None = None  # 3D selections as PLY(s)
    scene: Path | None = None  # 2D mode: the scene whose cameras to render
    views: str | None = None
    out_dir: Path | None = None  # 2D outputs (default: query_<PLY stem>)
    resolution: int | None = None
    backend: str = "auto"
    device: str = "auto"
    force: bool = False
    clip_model: str = DEFAULT_CLIP_MODEL
    clip_pretrained: str | None = DEFAULT_CLIP_PRETRAINED

    @property
    def folder(self) -> Path | None:
        if self.scene is None:
            return None
        return self.out_dir if self.out_dir is not None else Path(f"query_{self.ply.stem}")


def run_query(req: QueryRequest, log: Callable[[str], None] = lambda m: None) -> dict:
    """Answer ``req``: the document ``genls query`` prints ({"ply", "queries", "threshold",
    "levels", "negatives", "compete", "maps"} and "gaussians" (3D or -o) and/or "views" and
    "out_dir" (2D)). ``log`` gets progress and warnings, one line each."""
    from genls_cli.cache_root import sidecar_store, text_store
    from genls_cli.output_guard import check_outputs
    from genls_cli.query.outputs import selection_paths
    from genls_cli.query.relevancy import MapRules, Queries, query_texts, text_encoder

    texts, neg_texts = query_texts(req.texts, req.negatives)
    check_outputs(
        files=selection_paths(req.output, texts) if req.output is not None else [],
        dirs=[req.folder],
        reads=[req.ply, req.ae],
    )
    if req.compete and len(texts) < 2:
        log("warning: --compete with one query has nothing to compete with; give several queries or --negative")
    from genls_cli.query.field import open_language_field
    from genls_cli.query.selection import plan_levels

    rules = MapRules.of(req.maps)
    in_3d = req.scene is None or req.output is not None  # the Gaussians are selected (2D: views only)
    encoder = text_encoder(req.clip_model, req.clip_pretrained, req.device, rules, text_store())
    with encoder.prefetch(texts + neg_texts, rules.text_dtype):
        # while CLIP encodes new texts elsewhere: the field (3D: from its memory-mapped sidecar)
        # and everything of the 3D query that does not depend on the texts
        field = open_language_field(
            req.ply,
            req.ae,
            req.device,
            req.force,
            warn=lambda m: log(f"warning: {m}"),
            sidecar=sidecar_store() if req.scene is None else None,
            torch_module=req.scene is not None,  # 2D maps decode with the torch module
        )
        levels = field.check_levels(req.levels)
        plan = plan_levels(field, levels) if in_3d and not req.exact else None
    queries = Queries.encode_cleaned(encoder, texts, neg_texts, req.compete, rules.text_dtype)
    found = {}
    if in_3d:
        found["gaussians"] = _query_3d(field, queries, levels, plan, req, log)
    if req.scene is not None:
        found["views"] = _query_2d(field, queries, levels, req, rules, log)
        found["out_dir"] = str(req.folder)
    from genls_cli.query.selection import query_doc

    return {**query_doc(req.ply, queries, req.threshold, levels, rules.name), **found}


def _query_3d(field, queries, levels, plan, req: QueryRequest, log) -> list[dict]:
    from genls_cli.query.selection import gaussian_relevancy, select, write_selections

    t1 = time.perf_counter()
    info: dict = {}
    rel = gaussian_relevancy(field, queries, levels, exact=req.exact, threshold=req.threshold, info=info, plan=plan)
    sels = select(rel, queries.texts, req.threshold)
    t2 = time.perf_counter()
    out = write_selections(field, sels, req.output)
    for sel, s in zip(sels, out):
        log(f"{sel.text!r}: {s['count']} Gaussians at level {sel.level} (max {sel.max_score:.3f})")
    redone = sum(v["decoded_exactly"] for v in info.values())
    if req.exact:
        how = f"exact decoding of {redone} latents"
    else:
        cached = all(v["cached"] for v in info.values())
        kinds = sorted({"grouped latents" if v["method"] == "groups" else "rank-128 features" for v in info.values()})
        made = "cached feature cache" if cached else f"new feature cache, made in {plan.seconds:.2f} s"
        how = (
            f"{made} ({' + '.join(kinds)}), {redone} of "
            f"{sum(v['latents'] for v in info.values())} latents decoded exactly"
        )
    log(f"3D query of {field.num} Gaussians: {t2 - t1:.3f} s ({how})")
    return out


def _query_2d(field, queries, levels, req: QueryRequest, rules, log) -> list[dict]:
    from genls_cli.errors import GenlsError
    from genls_cli.formats.atomic import atomic_path
    from genls_cli.lang_options import parse_views
    from genls_cli.query.maps import relevancy_maps, render_field
    from genls_cli.query.outputs import slug
    from genls_cli.scenes import load_scene

    cams = load_scene(req.scene, req.resolution).select(parse_views(req.views))
    folder = req.folder
    if folder.exists() and not folder.is_dir():
        raise GenlsError(f"{folder}: exists and is not a directory")
    folder.mkdir(parents=True, exist_ok=True)
    taken: set[str] = set()
    slugs = [slug(t, taken) for t in queries.texts]
    results = []
    for cam in cams:
        rendered = render_field(field, cam, levels, req.backend)
        maps = relevancy_maps(
            field,
            cam,
            queries,
            levels,
            req.backend,
            rendered=rendered,
            min_support=rules.min_support,
            normalize=rules.normalize_latents,
            half=rules.decode_half,
        )
        maps = {lv: m.cpu().numpy() for lv, m in maps.items()}
        entry = {
            "view": cam.name,
            "width": cam.width,
            "height": cam.height,
            "queries": [
                _view_query(
                    folder / cam.output_name(""),
                    slugs[qi],
                    text,
                    {lv: m[..., qi] for lv, m in maps.items()},
                    req.threshold,
                )
                for qi, text in enumerate(queries.texts)
            ],
        }
        results.append(entry)
        log(f"{cam.name}: " + ", ".join(f"{q['query']!r} at {q['point']} ({q['level']})" for q in entry["queries"]))
    with atomic_path(folder / "query.json", suffix=".json") as tmp:
        tmp.write_text(json.dumps({"ply": str(req.ply), "queries": queries.texts, "views": results}, indent=2) + "\n")
    return results


def _view_query(folder: Path, name: str, text: str, per: dict, threshold: float) -> dict:
    """One query's heatmap and mask PNGs in ``folder`` and its entry of query.json."""
    import numpy as np

    from genls_cli.formats.images import write_png
    from genls_cli.query.outputs import heatmap_rgb, localization_point

    loc = localization_point(per)
    rel = per[loc["level"]]
    mask = rel > threshold
    heat_path, mask_path = folder / f"{name}.heatmap.png", folder / f"{name}.mask.png"
    heat_path.parent.mkdir(parents=True, exist_ok=True)
    write_png(heat_path, heatmap_rgb(rel))
    write_png(mask_path, (mask * 255).astype(np.uint8))
    return {
        "query": text,
        "level": loc["level"],
        "point": loc["point"],
        "smoothed_max": loc["smoothed_max"],
        "max": round(float(rel.max()), 6),
        "mask_pixels": int(mask.sum()),
        "per_level_smoothed_max": loc["per_level"],
        "heatmap": str(heat_path),
        "mask": str(mask_path),
    }
