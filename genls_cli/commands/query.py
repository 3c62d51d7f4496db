"""``genls query``: text queries of a language field, in 3D (Gaussians) or 2D (rendered views)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, List, Optional

import typer

from genls_cli.commands._common import (BackendOpt, ClipModelOpt, ClipPretrainedOpt, DEFAULT_CLIP_MODEL,
                                        DEFAULT_CLIP_PRETRAINED, DeviceOpt, JsonOpt, LevelsOpt, Maps, MapsOpt,
                                        ResolutionOpt, ViewsOpt, check_backend, emit_json, log)

_REL = "Relevancy"
_2D = "2D mode (rendered views)"
_MODEL = "Models"


def query(
    scene_lang: Annotated[Path, typer.Argument(help="A language field PLY (genls fit-lang).", show_default=False)],
    texts: Annotated[Optional[List[str]], typer.Argument(help="Query texts, e.g. \"red teapot\".",
                                                         show_default=False)] = None,
    ae: Annotated[Path, typer.Option("--ae", show_default=False, rich_help_panel=_MODEL,
                                     help="The autoencoder the field was fitted with.")] = ...,
    clip_model: ClipModelOpt = DEFAULT_CLIP_MODEL,
    clip_pretrained: ClipPretrainedOpt = DEFAULT_CLIP_PRETRAINED,
    threshold: Annotated[float, typer.Option("--threshold", rich_help_panel=_REL,
                                             help="Relevancy above which a Gaussian or pixel is selected.")] = 0.5,
    levels: LevelsOpt = None,
    negative: Annotated[Optional[List[str]], typer.Option(
        "--negative", show_default=False, rich_help_panel=_REL,
        help="An extra negative phrase besides object/things/stuff/texture (repeatable).")] = None,
    compete: Annotated[bool, typer.Option(
        "--compete", rich_help_panel=_REL,
        help="Each query is also a negative of the others: a Gaussian or pixel goes to the query "
             "describing it best.")] = False,
    exact: Annotated[bool, typer.Option(
        "--exact", rich_help_panel=_REL,
        help="3D: decode every latent with the decoder instead of the cached low-rank features "
             "(the selection is the same; scores exact too).")] = False,
    maps: MapsOpt = Maps.genls,
    output: Annotated[Optional[Path], typer.Option(
        "--output", "-o", show_default=False,
        help="Write the selected Gaussians as a PLY (one query) or OUTPUT_<query>.ply per query.")] = None,
    scene: Annotated[Optional[Path], typer.Option("--scene", show_default=False, rich_help_panel=_2D,
                                                  help="Scene folder whose cameras to render (2D mode).")] = None,
    views: ViewsOpt = None,
    out_dir: Annotated[Optional[Path], typer.Option(
        "--out-dir", show_default=False, rich_help_panel=_2D,
        help="Folder for heatmaps, masks and query.json (default: query_<PLY stem>).")] = None,
    resolution: ResolutionOpt = None,
    stdin: Annotated[bool, typer.Option("--stdin", help="Read more queries from stdin, one per line.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Continue when the autoencoder's sha256 differs "
                                                        "from the one the PLY records.")] = False,
    backend: BackendOpt = "auto",
    device: DeviceOpt = "auto",
    json_out: JsonOpt = False,
) -> None:
    """Query a language field with text: LERF relevancy per level against canonical phrases.

    3D mode (no --scene): the Gaussians above --threshold on each query's best level; a JSON
    summary (count, centroid, bounding box, best level, scores) always goes to stdout.
    2D mode (--scene): per view and query a heatmap PNG, a mask PNG and LERF's localization point
    (query.json in --out-dir; on stdout with --json). The CLIP text tower loads once per call.

    Example: genls query demo_lang.ply "red teapot" "brown cup" --ae ae.safetensors -o teapot.ply
    """
    import sys

    from genls_cli.errors import GenlsError

    if not 0.0 <= threshold <= 1.0:
        raise GenlsError(f"--threshold {threshold}: expected a number in [0, 1]")
    from genls_cli.lang_options import clean_queries, parse_levels

    lv = parse_levels(levels) if levels is not None else None
    if scene is None and (views is not None or out_dir is not None or resolution is not None):
        flag = "--views" if views is not None else "--out-dir" if out_dir is not None else "--resolution"
        raise GenlsError(f"{flag} needs --scene SCENE_DIR (2D mode)")
    check_backend(backend)
    all_texts = list(texts or [])
    queries_given = bool(all_texts)
    if all_texts:
        clean_queries(all_texts)  # an empty argument is an error before anything loads
    if stdin:
        all_texts += [line for line in sys.stdin.read().splitlines() if line.strip()]
    if not all_texts:
        raise GenlsError("no query text given: pass TEXT arguments" + ("" if queries_given else " or --stdin"))
    all_texts = clean_queries(all_texts)
    from genls_cli.outputs import check_outputs
    from genls_cli.query.selection import selection_paths

    folder = None
    if scene is not None:
        folder = out_dir if out_dir is not None else Path(f"query_{scene_lang.stem}")
    check_outputs(files=selection_paths(output, all_texts) if output is not None else [], dirs=[folder],
                  reads=[scene_lang, ae])

    from genls_cli.device import resolve_device
    from genls_cli.models.clip import load_clip
    from genls_cli.query import encode_queries, load_field
    from genls_cli.query.relevancy import MapRules
    from genls_cli.query.cache import cache_dir
    from genls_cli.query.textcache import CachedTextEncoder

    if compete and len(all_texts) < 2:
        log("warning: --compete with one query has nothing to compete with; give several queries or --negative")
    dev = resolve_device(device)
    sidecar = None
    if scene is None:  # 3D: the means and latents from the PLY's memory-mapped sidecar
        sidecar = cache_dir() / "ply"
    field = load_field(scene_lang, ae, device=dev, force=force, warn=lambda m: log(f"warning: {m}"), sidecar=sidecar)
    lv = field.check_levels(lv)
    rules = MapRules.of(maps)
    # texts seen before come from the store and CLIP is not loaded at all
    clip = CachedTextEncoder(lambda: load_clip(clip_model, clip_pretrained, device=dev, precision=rules.clip_precision),
                             clip_model, clip_pretrained, dev, cache_dir() / "text", precision=rules.clip_precision)
    queries = encode_queries(clip, all_texts, negatives=negative or (), compete=compete, device=dev,
                             text_dtype=rules.text_dtype)

    from genls_cli.query.selection import query_doc

    doc: dict = query_doc(scene_lang, queries, threshold, lv, rules.name)
    if scene is None or output is not None:
        doc["gaussians"] = _query_3d(field, queries, lv, threshold, exact, output)
    if scene is not None:
        doc["views"], doc["out_dir"] = _query_2d(field, queries, lv, threshold, scene, views, out_dir, resolution,
                                                 backend, scene_lang, rules)
    if scene is None or json_out:
        emit_json(doc)


def _query_3d(field, queries, levels, threshold: float, exact: bool, output: Path | None) -> list[dict]:
    import time

    from genls_cli.query.selection import gaussian_relevancy, select, write_selections

    t1 = time.perf_counter()
    info: dict = {}
    rel = gaussian_relevancy(field, queries, levels, exact=exact, threshold=threshold, info=info)
    sels = select(rel, queries.texts, threshold)
    t2 = time.perf_counter()
    out = write_selections(field, sels, output)
    for sel, s in zip(sels, out):
        log(f"{sel.text!r}: {s['count']} Gaussians at level {sel.level} (max {sel.max_score:.3f})")
    redone = sum(v["decoded_exactly"] for v in info.values())
    if exact:
        how = f"exact decoding of {redone} latents"
    else:
        cached = all(v["cached"] for v in info.values())
        kinds = sorted({"grouped latents" if v["method"] == "groups" else "rank-128 features" for v in info.values()})
        how = (f"{'cached' if cached else 'new'} feature cache ({' + '.join(kinds)}), {redone} of "
               f"{sum(v['latents'] for v in info.values())} latents decoded exactly")
    log(f"3D query of {field.num} Gaussians: {t2 - t1:.3f} s ({how})")
    return out


def _query_2d(field, queries, levels, threshold: float, scene_dir: Path, views: str | None, out_dir: Path | None,
              resolution, backend: str, ply: Path, rules):
    import json

    import numpy as np

    from genls_cli.errors import GenlsError
    from genls_cli.formats.atomic import atomic_path
    from genls_cli.query.maps import relevancy_maps, render_field
    from genls_cli.lang_options import parse_views
    from genls_cli.query.outputs import heatmap_rgb, localize, slug, write_png
    from genls_cli.scenes import load_scene

    sc = load_scene(scene_dir, resolution)
    cams = sc.select(parse_views(views))
    folder = out_dir if out_dir is not None else Path(f"query_{ply.stem}")
    if folder.exists() and not folder.is_dir():
        raise GenlsError(f"{folder}: exists and is not a directory")
    folder.mkdir(parents=True, exist_ok=True)
    taken: set[str] = set()
    slugs = [slug(t, taken) for t in queries.texts]
    results = []
    for cam in cams:
        rendered = render_field(field, cam, levels, backend)
        maps = relevancy_maps(field, cam, queries, levels, backend, rendered=rendered, min_support=rules.min_support,
                              normalize=rules.normalize_latents, half=rules.decode_half)
        maps = {lv: m.cpu().numpy() for lv, m in maps.items()}
        entry = {"view": cam.name, "width": cam.width, "height": cam.height, "queries": []}
        for qi, text in enumerate(queries.texts):
            per = {lv: m[..., qi] for lv, m in maps.items()}
            loc = localize(per)
            rel = per[loc["level"]]
            mask = rel > threshold
            heat_path = folder / cam.stem / f"{slugs[qi]}.heatmap.png"
            mask_path = folder / cam.stem / f"{slugs[qi]}.mask.png"
            heat_path.parent.mkdir(parents=True, exist_ok=True)
            write_png(heat_path, heatmap_rgb(rel))
            write_png(mask_path, (mask * 255).astype(np.uint8))
            entry["queries"].append({"query": text, "level": loc["level"], "point": loc["point"],
                                     "smoothed_max": loc["smoothed_max"], "max": round(float(rel.max()), 6),
                                     "mask_pixels": int(mask.sum()), "per_level_smoothed_max": loc["per_level"],
                                     "heatmap": str(heat_path), "mask": str(mask_path)})
        results.append(entry)
        log(f"{cam.name}: " + ", ".join(f"{q['query']!r} at {q['point']} ({q['level']})" for q in entry["queries"]))
    with atomic_path(folder / "query.json", suffix=".json") as tmp:
        tmp.write_text(json.dumps({"ply": str(ply), "queries": queries.texts, "views": results}, indent=2) + "\n")
    return results, str(folder)
