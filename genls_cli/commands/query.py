"""``genls query``: text queries of a language field, in 3D (Gaussians) or 2D (rendered views)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from genls_cli.commands._common import (
    DEFAULT_CLIP_MODEL,
    DEFAULT_CLIP_PRETRAINED,
    BackendOpt,
    ClipModelOpt,
    ClipPretrainedOpt,
    DeviceOpt,
    JsonOpt,
    LevelsOpt,
    Maps,
    MapsOpt,
    ResolutionOpt,
    ViewsOpt,
    emit_json,
    log,
)

_REL = "Relevancy"
_2D = "2D mode (rendered views)"
_MODEL = "Models"


def query(
    scene_lang: Annotated[Path, typer.Argument(help="A language field PLY (genls fit-lang).", show_default=False)],
    texts: Annotated[
        list[str] | None, typer.Argument(help='Query texts, e.g. "red teapot".', show_default=False)
    ] = None,
    ae: Annotated[
        Path,
        typer.Option(
            "--ae", show_default=False, rich_help_panel=_MODEL, help="The autoencoder the field was fitted with."
        ),
    ] = ...,
    clip_model: ClipModelOpt = DEFAULT_CLIP_MODEL,
    clip_pretrained: ClipPretrainedOpt = DEFAULT_CLIP_PRETRAINED,
    threshold: Annotated[
        float,
        typer.Option(
            "--threshold", rich_help_panel=_REL, help="Relevancy above which a Gaussian or pixel is selected."
        ),
    ] = 0.5,
    levels: LevelsOpt = None,
    negative: Annotated[
        list[str] | None,
        typer.Option(
            "--negative",
            show_default=False,
            rich_help_panel=_REL,
            help="An extra negative phrase besides object/things/stuff/texture (repeatable).",
        ),
    ] = None,
    compete: Annotated[
        bool,
        typer.Option(
            "--compete",
            rich_help_panel=_REL,
            help="Each query is also a negative of the others: a Gaussian or pixel goes to the query "
            "describing it best.",
        ),
    ] = False,
    exact: Annotated[
        bool,
        typer.Option(
            "--exact",
            rich_help_panel=_REL,
            help="3D: decode every latent with the decoder instead of the cached low-rank features "
            "(the selection is the same; scores exact too).",
        ),
    ] = False,
    maps: MapsOpt = Maps.genls,
    output: Annotated[
        Path | None,
        typer.Option(
            "--output",
            "-o",
            show_default=False,
            help="Write the selected Gaussians as a PLY (one query) or OUTPUT_<query>.ply per query.",
        ),
    ] = None,
    scene: Annotated[
        Path | None,
        typer.Option(
            "--scene", show_default=False, rich_help_panel=_2D, help="Scene folder whose cameras to render (2D mode)."
        ),
    ] = None,
    views: ViewsOpt = None,
    out_dir: Annotated[
        Path | None,
        typer.Option(
            "--out-dir",
            show_default=False,
            rich_help_panel=_2D,
            help="Folder for heatmaps, masks and query.json (default: query_<PLY stem>).",
        ),
    ] = None,
    resolution: ResolutionOpt = None,
    stdin: Annotated[bool, typer.Option("--stdin", help="Read more queries from stdin, one per line.")] = False,
    force: Annotated[
        bool,
        typer.Option("--force", help="Continue when the autoencoder's sha256 differs from the one the PLY records."),
    ] = False,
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
    from genls_cli.query.request import QueryRequest, run_query

    all_texts, lv = _check_flags(texts, stdin, threshold, levels, scene, views, out_dir, resolution, backend)
    req = QueryRequest(
        scene_lang,
        ae,
        all_texts,
        threshold,
        lv,
        tuple(negative or ()),
        compete,
        exact,
        maps,
        output,
        scene,
        views,
        out_dir,
        resolution,
        backend,
        device,
        force,
        clip_model,
        clip_pretrained,
    )
    doc = run_query(req, log=log)
    if scene is None or json_out:
        emit_json(doc)


def _check_flags(texts, stdin: bool, threshold: float, levels, scene, views, out_dir, resolution, backend: str):
    """(the query texts: arguments, then non-blank --stdin lines, as given: run_query cleans them;
    the levels or None); a GenlsError for a bad flag."""
    import sys

    from genls_cli.errors import GenlsError
    from genls_cli.lang_options import check_queries, parse_levels

    if not 0.0 <= threshold <= 1.0:
        raise GenlsError(f"--threshold {threshold}: expected a number in [0, 1]")
    lv = parse_levels(levels) if levels is not None else None
    if scene is None and (views is not None or out_dir is not None or resolution is not None):
        flag = "--views" if views is not None else "--out-dir" if out_dir is not None else "--resolution"
        raise GenlsError(f"{flag} needs --scene SCENE_DIR (2D mode)")
    all_texts = list(texts or [])
    queries_given = bool(all_texts)
    if all_texts:
        check_queries(all_texts)  # an empty argument is an error before stdin is read
    if stdin:
        # bytes, so a line that is not UTF-8 reaches run_query's one cleaning: one error, not a traceback
        lines = sys.stdin.buffer.read().decode("utf-8", "surrogateescape").splitlines()
        all_texts += [line for line in lines if line.strip()]
    if not all_texts:
        raise GenlsError("no query text given: pass TEXT arguments" + ("" if queries_given else " or --stdin"))
    return all_texts, lv
