"""``genls synth``: write a procedural synthetic scene (images, COLMAP model, labels, ground truth)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from genls_cli.commands._common import (ClipModelOpt, ClipPretrainedOpt, DEFAULT_CLIP_MODEL,
                                        DEFAULT_CLIP_PRETRAINED, JsonOpt, SeedOpt, console, emit_json,
                                        progress)
from genls_cli.synth.presets import PRESETS

_PRESET_HELP = "; ".join(f"[bold]{p.name}[/bold] {p.summary()}" for p in PRESETS.values())


def synth(
    out_dir: Annotated[Path, typer.Argument(help="Folder to create (must be absent or empty unless --overwrite).",
                                            show_default=False)],
    preset: Annotated[str, typer.Option("--preset", "-p", help=f"Scene size: {_PRESET_HELP}.")] = "tiny",
    seed: SeedOpt = 0,
    format: Annotated[Optional[str], typer.Option(
        "--format", show_default=False,
        help="Write images and cameras as that tool does: colmap (binary model), colmap-text, nerfstudio "
             "(ns-process-data's transforms.json + sparse_pc.ply), instant-ngp (colmap2nerf's transforms.json, "
             "no points) or blender (NeRF-synthetic transforms_train/val/test.json, RGBA PNGs, no points). "
             "Default: images/ and genls's own COLMAP text model.")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace OUT_DIR if it holds an earlier scene (scene.json).")] = False,
    plant_features: Annotated[bool, typer.Option(
        "--plant-features", help="Also write language_features/: each mask's feature is the CLIP text embedding "
        "of its ground-truth name (planted features, for pipelines without SAM).")] = False,
    clip_model: ClipModelOpt = DEFAULT_CLIP_MODEL,
    clip_pretrained: ClipPretrainedOpt = DEFAULT_CLIP_PRETRAINED,
    json_out: JsonOpt = False,
) -> None:
    """Generate a synthetic scene, rendered by an analytic ray caster.

    A few named, textured objects stand on a table. Some have named parts
    (level s), every one is an object (level m), some form groups (level l).
    The ray caster is independent of the Gaussian rasterizer, so the scene
    can test the rasterizer and the fitting. The seed picks the objects,
    colours, textures, layout and light; the preset fixes the sizes.

    Writes images/, a COLMAP text model in sparse/0 (PINHOLE, points3D from
    the visible surfaces), LERF-OVS labels (label/) and 3D-OVS segmentations
    (segmentations/) of the test views (every 8th, from the first), per-pixel
    ids and depth of every view (gt/), and scene.json.

    [bold]Example[/bold]: genls synth /tmp/scene --preset demo --seed 3 --json
    """
    import time

    from genls_cli.synth.writer import check_out_dir, generate, get_preset

    from genls_cli.outputs import check_outputs
    from genls_cli.synth.dialects import check_format

    spec = get_preset(preset)  # fail before any work on a bad preset, format or folder
    if format is not None:
        check_format(format)
    check_outputs(dirs=[out_dir])
    check_out_dir(out_dir, overwrite)
    start = time.perf_counter()
    with progress(transient=True) as bar:
        task = bar.add_task(f"synth {spec.name}", total=spec.views, status="rendering")

        def report(stage: str, done: int, total: int) -> None:
            bar.update(task, completed=done, total=total, status=stage)

        manifest = generate(out_dir, preset=spec.name, seed=seed, overwrite=overwrite, progress=report,
                            format=format)
        if plant_features:
            from genls_cli.models.clip import load_clip
            from genls_cli.synth.planted import plant_features as plant

            bar.update(task, status="planting features")
            plant(out_dir, load_clip(clip_model, clip_pretrained).encode_text)
    seconds = time.perf_counter() - start
    levels = manifest["levels"]
    if json_out:
        emit_json({
            "out_dir": str(Path(out_dir).absolute()),
            "preset": manifest["preset"],
            "seed": manifest["seed"],
            "width": manifest["width"],
            "height": manifest["height"],
            "views": manifest["num_views"],
            "test_views": manifest["test_views"],
            "objects": len(manifest["objects"]),
            "groups": [g["name"] for g in manifest["groups"]],
            "levels": levels,
            "points": manifest["num_points"],
            "planted_features": plant_features,
            "format": format or "genls",
            "seconds": round(seconds, 3),
        })
    else:
        console().print(
            f"wrote {out_dir}: {manifest['num_views']} views of {manifest['width']}x{manifest['height']}, "
            f"entities s/m/l {len(levels['s'])}/{len(levels['m'])}/{len(levels['l'])} "
            f"in {seconds:.1f} s", markup=False)
