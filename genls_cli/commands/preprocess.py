"""``genls preprocess``: SAM masks at four levels and one CLIP feature per mask, per image."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from genls_cli.commands._common import (ClipModelOpt, ClipPrecisionOpt, ClipPretrainedOpt, DEFAULT_CLIP_MODEL,
                                        DEFAULT_CLIP_PRETRAINED, DeviceOpt, JsonOpt, ResolutionOpt, emit_json,
                                        log, progress)

_SAM = "SAM"
_GEN = "SAM mask generator (LangSplat's settings)"
_FILTER = "Mask filter (LangSplat's mask_nms)"
_CLIP = "CLIP"
_IO = "Images and output"


def preprocess(
    scene_dir: Annotated[Path, typer.Argument(help="Scene folder (COLMAP sparse/0 + images/, or transforms.json).",
                                              show_default=False)],
    sam_checkpoint: Annotated[Optional[Path], typer.Option(
        "--sam-checkpoint", help="SAM weights, e.g. sam_vit_h_4b8939.pth from the segment-anything repository.",
        rich_help_panel=_SAM, show_default=False)] = None,
    sam_model: Annotated[str, typer.Option(
        "--sam-model", help="vit_h, vit_l or vit_b, matching --sam-checkpoint.", rich_help_panel=_SAM)] = "vit_h",
    clip_model: ClipModelOpt = DEFAULT_CLIP_MODEL,
    clip_pretrained: ClipPretrainedOpt = DEFAULT_CLIP_PRETRAINED,
    clip_precision: ClipPrecisionOpt = "auto",
    clip_batch_size: Annotated[int, typer.Option("--clip-batch-size", help="Crops per CLIP forward pass.",
                                                 rich_help_panel=_CLIP, min=1)] = 64,
    points_per_side: Annotated[int, typer.Option("--points-per-side", rich_help_panel=_GEN, min=1,
                                                 help="Point grid per side.")] = 32,
    points_per_batch: Annotated[int, typer.Option("--points-per-batch", rich_help_panel=_GEN, min=1,
                                                  help="Points per decoder pass.")] = 64,
    pred_iou_thresh: Annotated[float, typer.Option("--pred-iou-thresh", rich_help_panel=_GEN,
                                                   help="Keep masks with predicted IoU above this.")] = 0.7,
    stability_score_thresh: Annotated[float, typer.Option("--stability-score-thresh", rich_help_panel=_GEN,
                                                          help="Keep masks with stability at least this.")] = 0.85,
    stability_score_offset: Annotated[float, typer.Option("--stability-score-offset", rich_help_panel=_GEN,
                                                          help="Logit offset of the stability score.")] = 1.0,
    box_nms_thresh: Annotated[float, typer.Option("--box-nms-thresh", rich_help_panel=_GEN,
                                                  help="Box IoU of duplicates within a crop.")] = 0.7,
    crop_n_layers: Annotated[int, typer.Option("--crop-n-layers", rich_help_panel=_GEN, min=0,
                                               help="Layers of image crops (layer i has 4^i crops).")] = 1,
    crop_nms_thresh: Annotated[float, typer.Option("--crop-nms-thresh", rich_help_panel=_GEN,
                                                   help="Box IoU of duplicates between crops.")] = 0.7,
    crop_overlap_ratio: Annotated[float, typer.Option("--crop-overlap-ratio", rich_help_panel=_GEN,
                                                      help="Crop overlap, fraction of the short side.")] = 512 / 1500,
    crop_n_points_downscale_factor: Annotated[int, typer.Option(
        "--crop-n-points-downscale-factor", rich_help_panel=_GEN, min=1,
        help="Points per side shrink by this per crop layer.")] = 1,
    min_mask_region_area: Annotated[int, typer.Option(
        "--min-mask-region-area", rich_help_panel=_GEN, min=0,
        help="Remove holes and islands smaller than this (pixels); 0 = off.")] = 100,
    nms_iou_thr: Annotated[float, typer.Option("--nms-iou-thr", rich_help_panel=_FILTER,
                                               help="Drop a mask whose IoU with a better one is above this.")] = 0.8,
    nms_score_thr: Annotated[float, typer.Option("--nms-score-thr", rich_help_panel=_FILTER,
                                                 help="Drop masks whose stability x IoU is at most this.")] = 0.7,
    nms_inner_thr: Annotated[float, typer.Option("--nms-inner-thr", rich_help_panel=_FILTER,
                                                 help="LangSplat's inner_thr for masks inside larger ones.")] = 0.5,
    resolution: ResolutionOpt = None,
    images: Annotated[Optional[str], typer.Option(
        "--images", rich_help_panel=_IO, show_default=False,
        help="Only images whose name or stem matches this glob, e.g. 'frame_00*'.")] = None,
    shard: Annotated[Optional[str], typer.Option(
        "--shard", rich_help_panel=_IO, show_default=False,
        help="I/N: handle every N-th image starting at the I-th (0 <= I < N), for array jobs.")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", rich_help_panel=_IO,
                                            help="Redo images whose feature file already exists.")] = False,
    from_langsplat: Annotated[Optional[Path], typer.Option(
        "--from-langsplat", rich_help_panel=_IO, show_default=False,
        help="Import LangSplat's <stem>_f.npy/<stem>_s.npy from this folder instead of computing.")] = None,
    to_langsplat: Annotated[Optional[Path], typer.Option(
        "--to-langsplat", rich_help_panel=_IO, show_default=False,
        help="Export the scene's feature files to this folder in LangSplat's layout instead of computing.")] = None,
    device: DeviceOpt = "auto",
    json_out: JsonOpt = False,
) -> None:
    """Compute SAM masks (levels default, s, m, l) and a 512-d CLIP feature per mask for each image.

    Writes SCENE_DIR/language_features/<stem>.npz, skipping images already done (resumable).

    Example: genls preprocess scenes/ramen --sam-checkpoint sam_vit_h_4b8939.pth --shard 0/4 --json

    For tests only: --sam-model tiny --clip-model genls-tiny --clip-pretrained none run the same pipeline with tiny random-weight models, no downloads.
    """
    from genls_cli.errors import GenlsError, require_dir
    from genls_cli.formats.features import FEATURE_DIR

    root = require_dir(scene_dir, "scene directory")
    if from_langsplat is not None and to_langsplat is not None:
        raise GenlsError("--from-langsplat and --to-langsplat: give one of them")
    if to_langsplat is not None:
        return _export(root, to_langsplat, images, json_out)

    from genls_cli.preprocess.batch import parse_shard, run_images, select_cameras, split_done, Summary
    from genls_cli.scenes import load_scene

    shard_ij = parse_shard(shard)
    if from_langsplat is not None:
        return _import(root, from_langsplat, resolution, images, overwrite, json_out)

    from genls_cli.models.sam import check_checkpoint

    check_checkpoint(sam_model, sam_checkpoint)
    scene = load_scene(root, resolution)
    cameras = select_cameras(scene.cameras, images, shard_ij)
    from genls_cli.formats.features import feature_path
    from genls_cli.outputs import check_outputs

    check_outputs(files=[feature_path(root, c.stem) for c in cameras], reads=[c.image_path for c in scene.cameras],
                  own=[root / FEATURE_DIR])
    todo, skipped = split_done(root, cameras, overwrite)
    summary = Summary(selected=len(cameras), skipped=[c.name for c in skipped])
    if skipped:
        log(f"{len(skipped)} of {len(cameras)} images already have valid features; skipping them"
            " (--overwrite redoes them)")
    info = {"scene": str(root), "output": str(root / FEATURE_DIR), "shard": shard}

    if todo:
        from genls_cli.device import resolve_device
        from genls_cli.models.clip import load_clip
        from genls_cli.models.sam import load_sam
        from genls_cli.preprocess.pipeline import FilterSettings, Preprocessor
        from genls_cli.preprocess.sam_levels import GeneratorSettings

        dev = resolve_device(device)
        clip = load_clip(clip_model, clip_pretrained, device=dev,
                         precision=None if clip_precision == "auto" else clip_precision)
        sam = load_sam(sam_model, sam_checkpoint, device=dev)
        gen = GeneratorSettings(points_per_side, points_per_batch, pred_iou_thresh, stability_score_thresh,
                                stability_score_offset, box_nms_thresh, crop_n_layers, crop_nms_thresh,
                                crop_overlap_ratio, crop_n_points_downscale_factor, min_mask_region_area)
        filt = FilterSettings(nms_iou_thr, nms_score_thr, nms_inner_thr)
        pre = Preprocessor(sam, clip, gen, filt, device=dev, clip_batch_size=clip_batch_size)
        info.update(device=dev, sam={"model": sam_model, "checkpoint": str(sam_checkpoint) if sam_checkpoint else None},
                    clip=clip.describe(), generator=gen.as_dict(), filter=filt.as_dict())
        try:
            with progress() as bar:
                task = bar.add_task("preprocess", total=len(todo), status="")
                for event in run_images(root, todo, pre):
                    summary.add(event)
                    if event.error:
                        log(f"failed: {event.error}")
                    elapsed = max(1e-9, sum(sum(d["seconds"].values()) for d in summary.done))
                    bar.update(task, advance=1, status=f"{summary.masks_done / elapsed:.1f} masks/s")
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the finished images' files are complete
            from genls_cli import signals
            from genls_cli.errors import Interrupted

            raise Interrupted(f"{signals.stopped_by()} after {len(summary.done)} of {len(todo)} images: their "
                              f"features are in {root / FEATURE_DIR}; run the same command again to do the rest"
                              ) from None

    doc = summary.to_json(**info)
    if json_out:
        emit_json(doc)
    else:
        n = doc["images"]
        log(f"{n['done']} images done, {n['skipped']} skipped, {n['failed']} failed; masks per level "
            + ", ".join(f"{k} {v}" for k, v in doc["masks"].items()))
    if summary.failed:
        first = summary.failed[0]["error"]
        raise GenlsError(f"{len(summary.failed)} of {len(todo)} images failed (first: {first})")


def _export(root: Path, out: Path, images: str | None, json_out: bool) -> None:
    import fnmatch

    from genls_cli.formats.features import list_feature_files
    from genls_cli.preprocess.langsplat_io import export_scene

    stems = None
    if images:
        stems = [f.stem for f in list_feature_files(root) if fnmatch.fnmatchcase(f.stem, images)]
    done = export_scene(root, out, stems)
    if json_out:
        emit_json({"exported": done, "output": str(out)})
    else:
        log(f"exported {len(done)} feature files to {out}")


def _import(root: Path, src: Path, resolution: int | None, images: str | None, overwrite: bool,
            json_out: bool) -> None:
    from genls_cli.formats.features import langsplat_stems
    from genls_cli.preprocess.langsplat_io import import_scene
    from genls_cli.scenes import load_scene
    from genls_cli.scenes.scene import find_colmap_model

    transforms_files = ("transforms.json", "transforms_train.json")

    sizes = None
    if find_colmap_model(root) is not None or any((root / f).is_file() for f in transforms_files):
        scene = load_scene(root, resolution)
        sizes = {c.stem: (c.width, c.height) for c in scene.cameras}
    else:
        log(f"{root} has no cameras: importing without checking map sizes")
    stems = None
    if images:
        import fnmatch

        stems = [s for s in langsplat_stems(src) if fnmatch.fnmatchcase(s, images)]
    from genls_cli.formats.features import FEATURE_DIR, feature_path
    from genls_cli.outputs import check_outputs

    check_outputs(files=[feature_path(root, s) for s in (stems if stems is not None else langsplat_stems(src))],
                  reads=[src / f"{s}_{k}.npy" for s in langsplat_stems(src) for k in "fs"], own=[root / FEATURE_DIR])
    imported, skipped = import_scene(root, src, sizes, overwrite, stems)
    if json_out:
        emit_json({"imported": imported, "skipped": skipped, "output": str(root / "language_features")})
    else:
        log(f"imported {len(imported)} images, {len(skipped)} already present")
