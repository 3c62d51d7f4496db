"""``genls eval``: the paper's benchmarks (LERF-OVS localization + IoU, 3D-OVS mIoU) on one scene."""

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
    Protocol,
    ResolutionOpt,
    console,
    emit_json,
    log,
    progress,
)

_IN = "Inputs"
_CLIP = "CLIP"
_LERF = "LERF-OVS protocol (LangSplat's constants)"
_OVS = "3D-OVS protocol (Occam's LGS dynamic threshold)"
_OUT = "Output"


def evaluate(
    scene_ply: Annotated[
        Path, typer.Argument(help="Scene PLY with language latents (written by genls fit-lang).", show_default=False)
    ],
    scene: Annotated[
        Path,
        typer.Option(
            "--scene",
            help="Scene folder with the cameras of the labelled views (COLMAP sparse/0 + images/, or transforms.json).",
            show_default=False,
            rich_help_panel=_IN,
        ),
    ],
    ae: Annotated[
        Path,
        typer.Option(
            "--ae",
            help="The autoencoder the latents were fitted with (.safetensors).",
            show_default=False,
            rich_help_panel=_IN,
        ),
    ],
    benchmark: Annotated[
        Protocol,
        typer.Option(
            "--protocol",
            case_sensitive=False,
            rich_help_panel=_IN,
            help="lerf (LERF-OVS: label/<scene>/frame_*.json) or 3dovs (segmentations/<view>/<class>.png).",
        ),
    ] = Protocol.lerf,
    labels: Annotated[
        Path | None,
        typer.Option(
            "--labels",
            show_default=False,
            rich_help_panel=_IN,
            help="Label folder (default: SCENE/label for lerf, SCENE/segmentations for 3dovs).",
        ),
    ] = None,
    levels: LevelsOpt = None,
    resolution: ResolutionOpt = None,
    name: Annotated[
        str | None,
        typer.Option(
            "--name",
            show_default=False,
            rich_help_panel=_IN,
            help="Scene name in tables and JSON (default: the --scene folder name).",
        ),
    ] = None,
    skip_missing: Annotated[
        bool,
        typer.Option(
            "--skip-missing",
            rich_help_panel=_IN,
            help="Skip (and report) label frames whose image is not in the scene instead of stopping.",
        ),
    ] = False,
    force: Annotated[
        bool,
        typer.Option(
            "--force", rich_help_panel=_IN, help="Evaluate even when the PLY records a different autoencoder."
        ),
    ] = False,
    compete: Annotated[
        bool,
        typer.Option(
            "--compete",
            rich_help_panel=_IN,
            help="Score each label against the frame's other labels too, not only the canonical phrases "
            "(genls query --compete; not LangSplat's protocol: for encoders that do not separate the names).",
        ),
    ] = False,
    maps: MapsOpt = Maps.genls,
    clip_model: ClipModelOpt = DEFAULT_CLIP_MODEL,
    clip_pretrained: ClipPretrainedOpt = DEFAULT_CLIP_PRETRAINED,
    mean_filter: Annotated[
        int,
        typer.Option(
            "--mean-filter",
            min=1,
            rich_help_panel=_LERF,
            help="Side of the mean filter on relevancy, pixels (30, set for ~1000 px wide images).",
        ),
    ] = 30,
    smooth_filter: Annotated[
        int,
        typer.Option(
            "--smooth-filter",
            min=0,
            rich_help_panel=_LERF,
            help="Side of the majority filter on masks, odd, 0 = off (7; both protocols).",
        ),
    ] = 7,
    mask_threshold: Annotated[
        float, typer.Option("--mask-threshold", rich_help_panel=_LERF, help="Mask = clip(2x-1, 0, 1) > this.")
    ] = 0.4,
    threshold: Annotated[
        float | None,
        typer.Option(
            "--threshold",
            show_default=False,
            rich_help_panel=_OVS,
            help="A FIXED threshold on the min-max normalised relevancy instead of the dynamic one "
            "(level: highest relevancy maximum).",
        ),
    ] = None,
    stability: Annotated[
        float,
        typer.Option(
            "--stability",
            rich_help_panel=_OVS,
            help="Largest smoothed |slope| of score and area that counts as stable.",
        ),
    ] = 0.4,
    min_area: Annotated[
        float,
        typer.Option("--min-area", rich_help_panel=_OVS, help="Smallest mask area (fraction of the image) allowed."),
    ] = 0.005,
    max_area: Annotated[
        float,
        typer.Option("--max-area", rich_help_panel=_OVS, help="Largest mask area (fraction of the image) allowed."),
    ] = 0.9,
    csv_path: Annotated[
        Path | None,
        typer.Option("--csv", show_default=False, rich_help_panel=_OUT, help="Write one CSV row per scored pair."),
    ] = None,
    save_vis: Annotated[
        Path | None,
        typer.Option(
            "--save-vis",
            show_default=False,
            rich_help_panel=_OUT,
            help="Write per-frame heatmap, mask and localization PNGs to this folder.",
        ),
    ] = None,
    batch_size: Annotated[
        int, typer.Option("--batch-size", min=1, rich_help_panel=_OUT, help="Latents decoded per step.")
    ] = 1 << 18,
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
    from genls_cli.evaluation.report import skipped_lines, summary_table, write_csv
    from genls_cli.evaluation.run import EvalSettings, run_eval
    from genls_cli.evaluation.run import Protocol as Constants
    from genls_cli.settings import from_flags

    constants = Constants(
        mean_filter=mean_filter,
        smooth_filter=smooth_filter,
        mask_threshold=mask_threshold,
        ovs_threshold=threshold,
        stability=stability,
        min_area=min_area,
        max_area=max_area,
    )
    settings = from_flags(
        EvalSettings, locals(), ply=scene_ply, protocol=benchmark.value, constants=constants, csv=csv_path
    )
    with progress(transient=True) as bar:
        task = bar.add_task(f"eval {benchmark.value}", total=None, status="loading")
        doc = run_eval(
            settings, log, lambda done, total, frame: bar.update(task, completed=done, total=total, status=frame)
        )
    console().print(summary_table(doc))
    for line in skipped_lines(doc):
        log(line)
    if csv_path is not None:
        write_csv(doc, csv_path)
    if save_vis is not None:
        log(f"visualisations in {save_vis}")
    if json_out:
        emit_json(doc)
