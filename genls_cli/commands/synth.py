"""``genls synth``: write a procedural synthetic scene (images, COLMAP model, labels, ground truth)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from genls_cli.commands._common import (
    DEFAULT_CLIP_MODEL,
    DEFAULT_CLIP_PRETRAINED,
    ClipModelOpt,
    ClipPretrainedOpt,
    JsonOpt,
    SeedOpt,
    console,
    emit_json,
    progress,
)
from genls_cli.synth.presets import PRESETS

_PRESET_HELP = "; ".join(f"[bold]{p.name}[/bold] {p.summary()}" for p in PRESETS.values())


def synth(
    out_dir: Annotated[
        Path, typer.Argument(help="Folder to create (must be absent or empty unless --overwrite).", show_default=False)
    ],
    preset: Annotated[str, typer.Option("--preset", "-p", help=f"Scene size: {_PRESET_HELP}.")] = "tiny",
    seed: SeedOpt = 0,
    format: Annotated[
        str | None,
        typer.Option(
            "--format",
            show_default=False,
            help="Write images and cameras as that tool does: colmap (binary model), colmap-text, nerfstudio "
            "(ns-process-data's transforms.json + sparse_pc.ply), instant-ngp (colmap2nerf's transforms.json, "
            "no points) or blender (NeRF-synthetic transforms_train/val/test.json, RGBA PNGs, no points). "
            "Default: images/ and genls's own COLMAP text model.",
        ),
    ] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace OUT_DIR if it holds an earlier scene (scene.json).")
    ] = False,
    plant_features: Annotated[
        bool,
        typer.Option(
            "--plant-features",
            help="Also write language_features/: each mask's feature is the CLIP text embedding "
            "of its ground-truth name (planted features, for pipelines without SAM).",
        ),
    ] = False,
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
    from genls_cli.synth.writer import synthesize

    with progress(transient=True) as bar:
        task = bar.add_task(f"synth {preset}", total=None, status="rendering")
        doc = synthesize(
            out_dir,
            preset,
            seed,
            format,
            overwrite,
            plant_features,
            clip_model,
            clip_pretrained,
            lambda stage, done, total: bar.update(task, completed=done, total=total, status=stage),
        )
    if json_out:
        emit_json(doc)
    else:
        s, m, l = (len(doc["levels"][lv]) for lv in "sml")  # noqa: E741
        console().print(
            f"wrote {out_dir}: {doc['views']} views of {doc['width']}x{doc['height']}, "
            f"entities s/m/l {s}/{m}/{l} in {doc['seconds']:.1f} s",
            markup=False,
        )
