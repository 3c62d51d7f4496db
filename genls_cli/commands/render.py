"""``genls render``: look at a fitted PLY from a scene's cameras or along a camera path."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from genls_cli.choices import CameraPath
from genls_cli.commands._common import (
    DEFAULT_CLIP_MODEL,
    DEFAULT_CLIP_PRETRAINED,
    BackendOpt,
    ClipModelOpt,
    ClipPretrainedOpt,
    DeviceOpt,
    JsonOpt,
    Level,
    QuietOpt,
    ResolutionOpt,
    SeedOpt,
    Space,
    emit_json,
    log,
    parse_background,
    progress,
)

_LANG = "Language fields"


def render(
    scene_ply: Annotated[Path, typer.Argument(help="Gaussian PLY (fit-rgb's, a language field, 3DGS's).")],
    scene: Annotated[Path, typer.Option("--scene", show_default=False, help="Scene folder: its cameras and photos.")],
    output: Annotated[Path, typer.Option("--output", "-o", show_default=False, help="Output folder (created).")],
    views: Annotated[
        str | None,
        typer.Option(
            "--views",
            show_default=False,
            help="test (fit-rgb --eval's held-out views; the default), train, all, or a comma list of image "
            "names or stems. With --path: the cameras the path is fitted to (default all).",
        ),
    ] = None,
    resolution: ResolutionOpt = None,
    compare: Annotated[
        bool, typer.Option("--compare", help="Also write compare/VIEW.png: photo | render | error (x4, turbo).")
    ] = False,
    path: Annotated[
        CameraPath | None,
        typer.Option(
            "--path",
            case_sensitive=False,
            show_default=False,
            help="Render a smooth camera path fitted to the cameras instead: PATH/frame_NNNNN.png and PATH.mp4.",
        ),
    ] = None,
    frames: Annotated[int, typer.Option("--frames", min=1, help="Frames of the path.")] = 120,
    fps: Annotated[float, typer.Option("--fps", min=0.001, help="Frames per second of the path's mp4.")] = 30.0,
    pca: Annotated[
        bool, typer.Option("--pca", rich_help_panel=_LANG, help="Colour by the field's PCA colours (as pca-viz).")
    ] = False,
    query: Annotated[
        str | None,
        typer.Option("--query", show_default=False, rich_help_panel=_LANG, help="Colour by the relevancy of TEXT."),
    ] = None,
    ae: Annotated[
        Path | None,
        typer.Option("--ae", show_default=False, rich_help_panel=_LANG, help="The autoencoder of the latents."),
    ] = None,
    level: Annotated[
        Level | None,
        typer.Option(
            "--level",
            case_sensitive=False,
            show_default=False,
            rich_help_panel=_LANG,
            help="Level (default: --pca the field's first, --query the best on the first view).",
        ),
    ] = None,
    space: Annotated[
        Space, typer.Option("--space", case_sensitive=False, rich_help_panel=_LANG, help="--pca features.")
    ] = "decoded",
    force: Annotated[
        bool, typer.Option("--force", rich_help_panel=_LANG, help="Use --ae even when the PLY records another.")
    ] = False,
    clip_model: ClipModelOpt = DEFAULT_CLIP_MODEL,
    clip_pretrained: ClipPretrainedOpt = DEFAULT_CLIP_PRETRAINED,
    background: Annotated[str, typer.Option("--background", help="Background colour R,G,B in [0, 1].")] = "0,0,0",
    backend: BackendOpt = "auto",
    device: DeviceOpt = "auto",
    seed: SeedOpt = 0,
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Render a PLY from the scene's cameras (PNGs and PSNR, SSIM, LPIPS against the photos) or along a path.

    Views: OUT/VIEW.png, OUT/metrics.json and OUT/metrics.csv (per view and mean, the metrics
    fit-rgb --eval reports; LPIPS when the lpips package and its weights are installed).
    --path orbit|spiral|interpolate: OUT/PATH/frame_NNNNN.png and OUT/PATH.mp4. A language
    field can be coloured by --pca or by --query TEXT --ae AE instead of its RGB.

    Example: genls render demo.ply --scene scenes/demo --views test --compare -o renders/ --json
    """
    from genls_cli.lang_options import clean_queries
    from genls_cli.viz.views import RenderSettings, run_render

    settings = RenderSettings(
        ply=scene_ply,
        scene=scene,
        output=output,
        views=views,
        resolution=resolution,
        compare=compare,
        path=path.value if path is not None else None,
        frames=frames,
        fps=fps,
        pca=pca,
        query=clean_queries([query])[0] if query is not None else None,
        ae=ae,
        level=level.value if level is not None else None,
        space=space,
        background=parse_background(background),
        force=force,
        clip_model=clip_model,
        clip_pretrained=clip_pretrained,
        backend=backend,
        device=device,
        seed=seed,
    )
    with progress() as bar:
        task = bar.add_task("render", total=None, status="")
        doc = run_render(
            settings, log, lambda done, n, status: bar.update(task, completed=done, total=n, status=status)
        )
    if json_out:
        emit_json(doc)
