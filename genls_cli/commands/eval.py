"""``genls eval``: the paper's benchmarks (LERF-OVS localization + IoU, 3D-OVS mIoU) on one scene."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from genls_cli.commands._common import (BackendOpt, ClipModelOpt, ClipPretrainedOpt, DEFAULT_CLIP_MODEL,
                                        DEFAULT_CLIP_PRETRAINED, DeviceOpt, JsonOpt, LevelsOpt, Maps, MapsOpt,
                                        Protocol, ResolutionOpt, check_backend, console, emit_json, log,
                                        progress)

_IN = "Inputs"
_CLIP = "CLIP"
_LERF = "LERF-OVS protocol (LangSplat's constants)"
_OVS = "3D-OVS protocol (Occam's LGS dynamic threshold)"
_OUT = "Output"


def evaluate(
    scene_ply: Annotated[Path, typer.Argument(help="Scene PLY with language latents (written by genls fit-lang).",
                                              show_default=False)],
    scene: Annotated[Path, typer.Option("--scene", help="Scene folder with the cameras of the labelled views "
                                        "(COLMAP sparse/0 + images/, or transforms.json).", show_default=False,
                                        rich_help_panel=_IN)],
    ae: Annotated[Path, typer.Option("--ae", help="The autoencoder the latents were fitted with (.safetensors).",
                                     show_default=False, rich_help_panel=_IN)],
    benchmark: Annotated[Protocol, typer.Option(
        "--protocol", case_sensitive=False, rich_help_panel=_IN,
        help="lerf (LERF-OVS: label/<scene>/frame_*.json) or 3dovs (segmentations/<view>/<class>.png).")
    ] = Protocol.lerf,
    labels: Annotated[Optional[Path], typer.Option(
        "--labels", show_default=False, rich_help_panel=_IN,
        help="Label folder (default: SCENE/label for lerf, SCENE/segmentations for 3dovs).")] = None,
    levels: LevelsOpt = None,
    resolution: ResolutionOpt = None,
    name: Annotated[Optional[str], typer.Option("--name", show_default=False, rich_help_panel=_IN,
                                                help="Scene name in tables and JSON (default: the --scene folder name).")] = None,
    skip_missing: Annotated[bool, typer.Option("--skip-missing", rich_help_panel=_IN,
                                               help="Skip (and report) label frames whose image is not in the "
                                                    "scene instead of stopping.")] = False,
    force: Annotated[bool, typer.Option("--force", rich_help_panel=_IN,
                                        help="Evaluate even when the PLY records a different autoencoder.")] = False,
    compete: Annotated[bool, typer.Option(
        "--compete", rich_help_panel=_IN,
        help="Score each label against the frame's other labels too, not only the canonical phrases "
             "(genls query --compete; not LangSplat's protocol: for encoders that do not separate the names).")] = False,
    maps: MapsOpt = Maps.genls,
    clip_model: ClipModelOpt = DEFAULT_CLIP_MODEL,
    clip_pretrained: ClipPretrainedOpt = DEFAULT_CLIP_PRETRAINED,
    mean_filter: Annotated[int, typer.Option(
        "--mean-filter", min=1, rich_help_panel=_LERF,
        help="Side of the mean filter on relevancy, pixels (30, set for ~1000 px wide images).")] = 30,
    smooth_filter: Annotated[int, typer.Option(
        "--smooth-filter", min=0, rich_help_panel=_LERF,
        help="Side of the majority filter on masks, odd, 0 = off (7; both protocols).")] = 7,
    mask_threshold: Annotated[float, typer.Option("--mask-threshold", rich_help_panel=_LERF,
                                                  help="Mask = clip(2x-1, 0, 1) > this.")] = 0.4,
    threshold: Annotated[Optional[float], typer.Option(
        "--threshold", show_default=False, rich_help_panel=_OVS,
        help="A FIXED threshold on the min-max normalised relevancy instead of the dynamic one "
             "(level: highest relevancy maximum).")] = None,
    stability: Annotated[float, typer.Option("--stability", rich_help_panel=_OVS,
                                             help="Largest smoothed |slope| of score and area that counts as "
                                                  "stable.")] = 0.4,
    min_area: Annotated[float, typer.Option("--min-area", rich_help_panel=_OVS,
                                            help="Smallest mask area (fraction of the image) allowed.")] = 0.005,
    max_area: Annotated[float, typer.Option("--max-area", rich_help_panel=_OVS,
                                            help="Largest mask area (fraction of the image) allowed.")] = 0.9,
    csv_path: Annotated[Optional[Path], typer.Option("--csv", show_default=False, rich_help_panel=_OUT,
                                                     help="Write one CSV row per scored pair.")] = None,
    save_vis: Annotated[Optional[Path], typer.Option(
        "--save-vis", show_default=False, rich_help_panel=_OUT,
        help="Write per-frame heatmap, mask and localization PNGs to this folder.")] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", min=1, rich_help_panel=_OUT,
                                            help="Latents decoded per step.")] = 1 << 18,
    backend: BackendOpt = "auto",
    device: DeviceOpt = "auto",
    json_out: JsonOpt = False,
) -> None:
    """Score a language field on LERF-OVS (localization, IoU) or 3D-OVS (mIoU).

    Renders the latent maps of every labelled view (all levels in one pass),
    decodes them with the autoencoder, computes LERF's relevancy of each label
    text and scores it as LangSplat's evaluation (LERF-OVS) or Occam's LGS's
    (3D-OVS) does. Frames are matched to cameras by image name. Pairs that
    cannot be scored are listed as skipped, never counted as 0.

    Example: genls eval ramen.ply --scene lerf_ovs/ramen --labels lerf_ovs/label/ramen --ae ae.safetensors --json
    """
    import time

    from genls_cli.errors import GenlsError, require_dir, require_file
    from genls_cli.outputs import check_outputs
    from genls_cli.choices import LEVELS
    from genls_cli.formats.ply import read_ply

    start = time.perf_counter()
    protocol = benchmark.value
    check_backend(backend)
    if smooth_filter and smooth_filter % 2 == 0:
        raise GenlsError(f"--smooth-filter {smooth_filter}: expected an odd size (or 0 to turn it off)")
    if threshold is not None and not 0.0 <= threshold < 1.0:
        raise GenlsError(f"--threshold {threshold}: expected a value in [0, 1)")
    if not 0.0 <= min_area < max_area <= 1.0:
        raise GenlsError(f"--min-area {min_area} / --max-area {max_area}: expected 0 <= min < max <= 1")
    require_file(scene_ply, "PLY file")
    require_file(ae, "autoencoder")
    scene_dir = require_dir(scene, "scene directory")
    label_dir = labels or scene_dir / ("label" if protocol == "lerf" else "segmentations")
    require_dir(label_dir, "label directory")
    if save_vis is not None and save_vis.exists() and not save_vis.is_dir():
        raise GenlsError(f"--save-vis {save_vis}: exists and is not a directory")
    check_outputs(files=[csv_path], dirs=[save_vis], reads=[scene_ply, ae], protect=[label_dir])

    cloud = read_ply(scene_ply)
    if not cloud.lang:
        raise GenlsError(f"{scene_ply}: the PLY has no language latents (lang_<level>_<i>); run genls fit-lang first")
    if levels:
        chosen = tuple(dict.fromkeys(v.strip() for v in levels.split(",") if v.strip()))
        bad = [v for v in chosen if v not in LEVELS]
        if bad or not chosen:
            raise GenlsError(f"--levels {levels}: expected a comma list of s, m, l")
        absent = [v for v in chosen if v not in cloud.lang]
        if absent:
            raise GenlsError(f"--levels {levels}: {scene_ply} has no latents for level {', '.join(absent)} "
                             f"(it has {', '.join(cloud.levels)})")
        chosen = tuple(v for v in LEVELS if v in chosen)
    else:
        chosen = cloud.levels

    # labels before any model: bad label folders fail in a second
    from genls_cli.formats.labels import read_3dovs, read_lerf_labels

    if protocol == "lerf":
        if not any(Path(label_dir).glob("*.json")) and any(p.is_dir() for p in Path(label_dir).iterdir()):
            raise GenlsError(f"{label_dir}: holds folders but no frame_*.json; pass one scene's folder, "
                             f"e.g. {label_dir}/<scene>")
        frames = read_lerf_labels(label_dir)
        ovs = None
    else:
        ovs = read_3dovs(label_dir)
        frames = None

    import torch

    from genls_cli.device import resolve_device
    from genls_cli.evaluation.scorer import FieldScorer
    from genls_cli.evaluation.frames import match_frames
    from genls_cli.evaluation.report import skipped_lines, summary_table, write_csv
    from genls_cli.evaluation.run import Protocol as Settings, evaluate_lerf, evaluate_ovs
    from genls_cli.models.clip import load_clip
    from genls_cli.query.field import load_field
    from genls_cli.query.relevancy import MapRules
    from genls_cli.scenes import load_scene

    dev = resolve_device(device)
    field = load_field(scene_ply, ae, device=dev, force=force, warn=lambda m: log(f"warning: {m}"))
    model = field.ae
    ae_sha, ply_sha = field.ae_sha256, cloud.meta.get("ae_sha256")

    sc = load_scene(scene_dir, resolution)
    names = [f.name for f in frames] if frames is not None else list(ovs.views)
    match_frames(names, sc.cameras, skip_missing, "label" if frames is not None else "3D-OVS view")

    rules = MapRules.of(maps)
    clip = load_clip(clip_model, clip_pretrained, dev, precision=rules.clip_precision)
    if clip.dim != model.in_dim:
        raise GenlsError(f"--clip-model {clip_model} embeds to {clip.dim} dims but {ae} decodes to {model.in_dim}")
    g = field.gaussians
    scorer = FieldScorer(field, clip, chosen, backend=backend, compete=compete, batch_size=batch_size, rules=rules)
    proto = Settings(mean_filter=mean_filter, smooth_filter=smooth_filter, mask_threshold=mask_threshold,
                     ovs_threshold=threshold, stability=stability, min_area=min_area, max_area=max_area)
    log(f"eval {protocol}: {len(names)} labelled views, {g.num} Gaussians, levels {','.join(chosen)}, "
        f"{rules.name} maps, device {dev}")

    with progress(transient=True) as bar:
        task = bar.add_task(f"eval {protocol}", total=len(names), status="")

        def report(done: int, total: int, frame: str) -> None:
            bar.update(task, completed=done, total=total, status=frame)

        with torch.no_grad():
            if frames is not None:
                doc = evaluate_lerf(scorer, frames, sc.cameras, proto, skip_missing, save_vis, report)
            else:
                doc = evaluate_ovs(scorer, ovs, sc.cameras, proto, skip_missing, save_vis, report)

    doc = {"scene": name or scene_dir.resolve().name, **doc, "ply": str(scene_ply), "scene_dir": str(scene_dir),
           "labels": str(label_dir), "ae": str(ae), "ae_sha256": ae_sha, "ply_ae_sha256": ply_sha,
           "clip": {"model": clip_model, "pretrained": clip_pretrained, "precision": clip.describe()["precision"]},
           "maps": rules.describe(), "compete": compete, "device": dev,
           "backend": backend,
           "seconds": round(time.perf_counter() - start, 2)}
    console().print(summary_table(doc))
    for line in skipped_lines(doc):
        log(line)
    if csv_path is not None:
        write_csv(doc, csv_path)
    if save_vis is not None:
        log(f"visualisations in {save_vis}")
    if json_out:
        emit_json(doc)
