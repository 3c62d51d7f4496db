"""``genls preprocess``: SAM masks at four levels and one CLIP feature per mask, per image."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from genls_cli.commands._common import (
    ClipModelOpt,
    ClipPrecisionOpt,
    ClipPretrainedOpt,
    DeviceOpt,
    JsonOpt,
    QuietOpt,
    ResolutionOpt,
    emit_json,
    log,
    progress,
    setting_option,
)
from genls_cli.preprocess.run_config import FilterSettings, GeneratorSettings, PreprocessSettings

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
        str, setting_option(PreprocessSettings, "sam_model", "--sam-model", rich_help_panel=_SAM)
    ] = PreprocessSettings.sam_model,
    clip_model: ClipModelOpt = PreprocessSettings.clip_model,
    clip_pretrained: ClipPretrainedOpt = PreprocessSettings.clip_pretrained,
    clip_precision: ClipPrecisionOpt = "auto",
    clip_batch_size: Annotated[
        int, setting_option(PreprocessSettings, "clip_batch_size", "--clip-batch-size", rich_help_panel=_CLIP, min=1)
    ] = PreprocessSettings.clip_batch_size,
    points_per_side: Annotated[
        int, setting_option(GeneratorSettings, "points_per_side", "--points-per-side", rich_help_panel=_GEN, min=1)
    ] = GeneratorSettings.points_per_side,
    points_per_batch: Annotated[
        int, setting_option(GeneratorSettings, "points_per_batch", "--points-per-batch", rich_help_panel=_GEN, min=1)
    ] = GeneratorSettings.points_per_batch,
    pred_iou_thresh: Annotated[
        float, setting_option(GeneratorSettings, "pred_iou_thresh", "--pred-iou-thresh", rich_help_panel=_GEN)
    ] = GeneratorSettings.pred_iou_thresh,
    stability_score_thresh: Annotated[
        float,
        setting_option(GeneratorSettings, "stability_score_thresh", "--stability-score-thresh", rich_help_panel=_GEN),
    ] = GeneratorSettings.stability_score_thresh,
    stability_score_offset: Annotated[
        float,
        setting_option(GeneratorSettings, "stability_score_offset", "--stability-score-offset", rich_help_panel=_GEN),
    ] = GeneratorSettings.stability_score_offset,
    box_nms_thresh: Annotated[
        float, setting_option(GeneratorSettings, "box_nms_thresh", "--box-nms-thresh", rich_help_panel=_GEN)
    ] = GeneratorSettings.box_nms_thresh,
    crop_n_layers: Annotated[
        int, setting_option(GeneratorSettings, "crop_n_layers", "--crop-n-layers", rich_help_panel=_GEN, min=0)
    ] = GeneratorSettings.crop_n_layers,
    crop_nms_thresh: Annotated[
        float, setting_option(GeneratorSettings, "crop_nms_thresh", "--crop-nms-thresh", rich_help_panel=_GEN)
    ] = GeneratorSettings.crop_nms_thresh,
    crop_overlap_ratio: Annotated[
        float, setting_option(GeneratorSettings, "crop_overlap_ratio", "--crop-overlap-ratio", rich_help_panel=_GEN)
    ] = GeneratorSettings.crop_overlap_ratio,
    crop_n_points_downscale_factor: Annotated[
        int,
        setting_option(
            GeneratorSettings,
            "crop_n_points_downscale_factor",
            "--crop-n-points-downscale-factor",
            rich_help_panel=_GEN,
            min=1,
        ),
    ] = GeneratorSettings.crop_n_points_downscale_factor,
    min_mask_region_area: Annotated[
        int,
        setting_option(
            GeneratorSettings, "min_mask_region_area", "--min-mask-region-area", rich_help_panel=_GEN, min=0
        ),
    ] = GeneratorSettings.min_mask_region_area,
    nms_iou_thr: Annotated[
        float, setting_option(FilterSettings, "iou_thr", "--nms-iou-thr", rich_help_panel=_FILTER)
    ] = FilterSettings.iou_thr,
    nms_score_thr: Annotated[
        float, setting_option(FilterSettings, "score_thr", "--nms-score-thr", rich_help_panel=_FILTER)
    ] = FilterSettings.score_thr,
    nms_inner_thr: Annotated[
        float, setting_option(FilterSettings, "inner_thr", "--nms-inner-thr", rich_help_panel=_FILTER)
    ] = FilterSettings.inner_thr,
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
        bool, setting_option(PreprocessSettings, "overwrite", "--overwrite", rich_help_panel=_IO)
    ] = PreprocessSettings.overwrite,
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
    quiet: QuietOpt = False,
) -> None:
    """Compute SAM masks (levels default, s, m, l) and a 512-d CLIP feature per mask for each image.

    Writes SCENE_DIR/language_features/<stem>.npz, skipping images already done (resumable).

    Example: genls preprocess scenes/ramen --sam-checkpoint sam_vit_h_4b8939.pth --shard 0/4 --json

    For tests only: --sam-model tiny --clip-model genls-tiny --clip-pretrained none run the same
    pipeline with tiny random-weight models, no downloads.
    """
    from genls_cli.preprocess.batch import raise_if_failed, run_preprocess, summary_line
    from genls_cli.settings import from_flags

    gen = from_flags(GeneratorSettings, locals())  # every field is a flag of the same name
    mask_filter = FilterSettings(nms_iou_thr, nms_score_thr, nms_inner_thr)
    settings = from_flags(PreprocessSettings, locals(), scene=scene_dir, generator=gen, filter=mask_filter)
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
