"""``genls preprocess``: SAM masks at four levels and one CLIP feature per mask, per image."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from genls_cli.commands._common import (
    DEFAULT_CLIP_MODEL,
    DEFAULT_CLIP_PRETRAINED,
    ClipModelOpt,
    ClipPrecisionOpt,
    ClipPretrainedOpt,
    DeviceOpt,
    JsonOpt,
    ResolutionOpt,
    emit_json,
    log,
    progress,
)

_SAM = "SAM"
_GEN = "SAM mask generator (LangSplat's settings)"
_FILTER = "Mask filter (LangSplat's mask_nms)"
_CLIP = "CLIP"
_IO = "Images and output"


def preprocess(
    scene_dir: Annotated[
        Path, typer.Argument(help="Scene folder (COLMAP sparse/0 + images/, or transforms.json).", show_default=False)
    ],
    sam_checkpoint: Annotated[
        Path | None,
        typer.Option(
            "--sam-checkpoint",
            help="SAM weights, e.g. sam_vit_h_4b8939.pth from the segment-anything repository.",
            rich_help_panel=_SAM,
            show_default=False,
        ),
    ] = None,
    sam_model: Annotated[
        str, typer.Option("--sam-model", help="vit_h, vit_l or vit_b, matching --sam-checkpoint.", rich_help_panel=_SAM)
    ] = "vit_h",
    clip_model: ClipModelOpt = DEFAULT_CLIP_MODEL,
    clip_pretrained: ClipPretrainedOpt = DEFAULT_CLIP_PRETRAINED,
    clip_precision: ClipPrecisionOpt = "auto",
    clip_batch_size: Annotated[
        int, typer.Option("--clip-batch-size", help="Crops per CLIP forward pass.", rich_help_panel=_CLIP, min=1)
    ] = 64,
    points_per_side: Annotated[
        int, typer.Option("--points-per-side", rich_help_panel=_GEN, min=1, help="Point grid per side.")
    ] = 32,
    points_per_batch: Annotated[
        int, typer.Option("--points-per-batch", rich_help_panel=_GEN, min=1, help="Points per decoder pass.")
    ] = 64,
    pred_iou_thresh: Annotated[
        float, typer.Option("--pred-iou-thresh", rich_help_panel=_GEN, help="Keep masks with predicted IoU above this.")
    ] = 0.7,
    stability_score_thresh: Annotated[
        float,
        typer.Option("--stability-score-thresh", rich_help_panel=_GEN, help="Keep masks with stability at least this."),
    ] = 0.85,
    stability_score_offset: Annotated[
        float,
        typer.Option("--stability-score-offset", rich_help_panel=_GEN, help="Logit offset of the stability score."),
    ] = 1.0,
    box_nms_thresh: Annotated[
        float, typer.Option("--box-nms-thresh", rich_help_panel=_GEN, help="Box IoU of duplicates within a crop.")
    ] = 0.7,
    crop_n_layers: Annotated[
        int,
        typer.Option(
            "--crop-n-layers", rich_help_panel=_GEN, min=0, help="Layers of image crops (layer i has 4^i crops)."
        ),
    ] = 1,
    crop_nms_thresh: Annotated[
        float, typer.Option("--crop-nms-thresh", rich_help_panel=_GEN, help="Box IoU of duplicates between crops.")
    ] = 0.7,
    crop_overlap_ratio: Annotated[
        float,
        typer.Option("--crop-overlap-ratio", rich_help_panel=_GEN, help="Crop overlap, fraction of the short side."),
    ] = 512 / 1500,
    crop_n_points_downscale_factor: Annotated[
        int,
        typer.Option(
            "--crop-n-points-downscale-factor",
            rich_help_panel=_GEN,
            min=1,
            help="Points per side shrink by this per crop layer.",
        ),
    ] = 1,
    min_mask_region_area: Annotated[
        int,
        typer.Option(
            "--min-mask-region-area",
            rich_help_panel=_GEN,
            min=0,
            help="Remove holes and islands smaller than this (pixels); 0 = off.",
        ),
    ] = 100,
    nms_iou_thr: Annotated[
        float,
        typer.Option(
            "--nms-iou-thr", rich_help_panel=_FILTER, help="Drop a mask whose IoU with a better one is above this."
        ),
    ] = 0.8,
    nms_score_thr: Annotated[
        float,
        typer.Option(
            "--nms-score-thr", rich_help_panel=_FILTER, help="Drop masks whose stability x IoU is at most this."
        ),
    ] = 0.7,
    nms_inner_thr: Annotated[
        float,
        typer.Option(
            "--nms-inner-thr", rich_help_panel=_FILTER, help="LangSplat's inner_thr for masks inside larger ones."
        ),
    ] = 0.5,
    resolution: ResolutionOpt = None,
    images: Annotated[
        str | None,
        typer.Option(
            "--images",
            rich_help_panel=_IO,
            show_default=False,
            help="Only images whose name or stem matches this glob, e.g. 'frame_00*'.",
        ),
    ] = None,
    shard: Annotated[
        str | None,
        typer.Option(
            "--shard",
            rich_help_panel=_IO,
            show_default=False,
            help="I/N: handle every N-th image starting at the I-th (0 <= I < N), for array jobs.",
        ),
    ] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", rich_help_panel=_IO, help="Redo images whose feature file already exists.")
    ] = False,
    from_langsplat: Annotated[
        Path | None,
        typer.Option(
            "--from-langsplat",
            rich_help_panel=_IO,
            show_default=False,
            help="Import LangSplat's <stem>_f.npy/<stem>_s.npy from this folder instead of computing.",
        ),
    ] = None,
    to_langsplat: Annotated[
        Path | None,
        typer.Option(
            "--to-langsplat",
            rich_help_panel=_IO,
            show_default=False,
            help="Export the scene's feature files to this folder in LangSplat's layout instead of computing.",
        ),
    ] = None,
    device: DeviceOpt = "auto",
    json_out: JsonOpt = False,
) -> None:
    """Compute SAM masks (levels default, s, m, l) and a 512-d CLIP feature per mask for each image.

    Writes SCENE_DIR/language_features/<stem>.npz, skipping images already done (resumable).

    Example: genls preprocess scenes/ramen --sam-checkpoint sam_vit_h_4b8939.pth --shard 0/4 --json

    For tests only: --sam-model tiny --clip-model genls-tiny --clip-pretrained none run the same
    pipeline with tiny random-weight models, no downloads.
    """
    from genls_cli.preprocess.batch import PreprocessSettings, raise_if_failed, run_preprocess, summary_line
    from genls_cli.preprocess.pipeline import FilterSettings
    from genls_cli.preprocess.sam_levels import GeneratorSettings

    gen = GeneratorSettings(
        points_per_side,
        points_per_batch,
        pred_iou_thresh,
        stability_score_thresh,
        stability_score_offset,
        box_nms_thresh,
        crop_n_layers,
        crop_nms_thresh,
        crop_overlap_ratio,
        crop_n_points_downscale_factor,
        min_mask_region_area,
    )
    settings = PreprocessSettings(
        scene=scene_dir,
        sam_checkpoint=sam_checkpoint,
        sam_model=sam_model,
        clip_model=clip_model,
        clip_pretrained=clip_pretrained,
        clip_precision=clip_precision,
        clip_batch_size=clip_batch_size,
        generator=gen,
        filter=FilterSettings(nms_iou_thr, nms_score_thr, nms_inner_thr),
        resolution=resolution,
        images=images,
        shard=shard,
        overwrite=overwrite,
        from_langsplat=from_langsplat,
        to_langsplat=to_langsplat,
        device=device,
    )
    with progress() as bar:
        task = []  # the bar shows only once an image is computed

        def tick(done: int, total: int, rate: str) -> None:
            if not task:
                task.append(bar.add_task("preprocess", total=total, status=""))
            bar.update(task[0], completed=done, total=total, status=rate)

        doc = run_preprocess(settings, log, tick)
    if json_out:
        emit_json(doc)
    else:
        log(summary_line(doc))
    raise_if_failed(doc)
