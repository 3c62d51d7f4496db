"""``genls fit-rgb``: photometric 3D Gaussian Splatting of a posed image set."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from genls_cli.commands._common import (
    BackendOpt,
    DeviceOpt,
    JsonOpt,
    QuietOpt,
    ResolutionOpt,
    SeedOpt,
    Start,
    comma_list,
    emit_json,
    log,
    parse_background,
    progress,
    setting_option,
)
from genls_cli.fitting.rgb_config import DensifyConfig, RGBConfig

_TRAIN = "Training (3DGS defaults)"
_DENSE = "Densification"
_IO = "Evaluation and output"


def fit_rgb(
    scene_dir: Annotated[
        Path, typer.Argument(help="Scene folder (COLMAP sparse/0 + images/, or transforms.json).", show_default=False)
    ],
    output: Annotated[
        Path | None,
        typer.Option("--output", "-o", show_default=False, help="Output PLY (default: SCENE_DIR/scene.ply)."),
    ] = None,
    iterations: Annotated[
        int, setting_option(RGBConfig, "iterations", "--iterations", min=1, rich_help_panel=_TRAIN)
    ] = RGBConfig.iterations,
    sh_degree: Annotated[
        int, setting_option(RGBConfig, "sh_degree", "--sh-degree", min=0, max=3, rich_help_panel=_TRAIN)
    ] = RGBConfig.sh_degree,
    resolution: ResolutionOpt = None,
    lambda_dssim: Annotated[
        float, setting_option(RGBConfig, "lambda_dssim", "--lambda-dssim", rich_help_panel=_TRAIN)
    ] = RGBConfig.lambda_dssim,
    random_background: Annotated[
        bool, setting_option(RGBConfig, "random_background", "--random-background", rich_help_panel=_TRAIN)
    ] = RGBConfig.random_background,
    background: Annotated[
        str, setting_option(RGBConfig, "background", "--background", rich_help_panel=_TRAIN)
    ] = comma_list(RGBConfig.background),
    densify_from: Annotated[
        int | None,
        setting_option(RGBConfig, "densify_from", "--densify-from", rich_help_panel=_DENSE, show_default=False),
    ] = RGBConfig.densify_from,
    densify_until: Annotated[
        int | None,
        setting_option(RGBConfig, "densify_until", "--densify-until", rich_help_panel=_DENSE, show_default=False),
    ] = RGBConfig.densify_until,
    densify_interval: Annotated[
        int | None,
        setting_option(
            RGBConfig, "densify_interval", "--densify-interval", min=1, rich_help_panel=_DENSE, show_default=False
        ),
    ] = RGBConfig.densify_interval,
    densify_grad_threshold: Annotated[
        float, setting_option(DensifyConfig, "grad_threshold", "--densify-grad-threshold", rich_help_panel=_DENSE)
    ] = DensifyConfig.grad_threshold,
    opacity_reset_interval: Annotated[
        int | None,
        setting_option(
            RGBConfig,
            "opacity_reset_interval",
            "--opacity-reset-interval",
            min=1,
            rich_help_panel=_DENSE,
            show_default=False,
        ),
    ] = RGBConfig.opacity_reset_interval,
    eval: Annotated[
        bool,
        typer.Option(
            "--eval", rich_help_panel=_IO, help="Hold out every 8th image as a test view and report PSNR/SSIM."
        ),
    ] = False,
    test_every: Annotated[
        int,
        typer.Option(
            "--test-every",
            min=0,
            rich_help_panel=_IO,
            help="Evaluate the test views every N iterations (0: at the end only).",
        ),
    ] = 0,
    save_every: Annotated[
        int,
        typer.Option(
            "--save-every",
            min=0,
            rich_help_panel=_IO,
            help="Write a checkpoint every N iterations (0: only on Ctrl-C).",
        ),
    ] = 0,
    checkpoint: Annotated[
        Path | None,
        typer.Option(
            "--checkpoint",
            show_default=False,
            rich_help_panel=_IO,
            help="Checkpoint file (default: OUTPUT with .ckpt.safetensors appended).",
        ),
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", rich_help_panel=_IO, help="Continue from the checkpoint.")
    ] = False,
    save_renders: Annotated[
        Path | None,
        typer.Option(
            "--save-renders",
            show_default=False,
            rich_help_panel=_IO,
            help="Write PNG renders of the test views (all views without --eval) to this folder.",
        ),
    ] = None,
    start: Annotated[
        Start, setting_option(RGBConfig, "start", "--start", rich_help_panel=_TRAIN, case_sensitive=False)
    ] = RGBConfig.start,
    backend: BackendOpt = "auto",
    device: DeviceOpt = "auto",
    seed: SeedOpt = 0,
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Fit a 3D Gaussian Splatting scene to posed images (the geometry the language field attaches to).

    Writes a 3DGS-compatible PLY. Ctrl-C saves a checkpoint and a valid PLY; --resume continues.

    Example: genls fit-rgb scenes/demo -o demo.ply --iterations 7000 --eval --json
    """
    from genls_cli.errors import GenlsError, require_dir
    from genls_cli.output_guard import check_outputs

    root = require_dir(scene_dir, "scene directory")
    out = output or root / "scene.ply"
    ckpt = checkpoint or out.with_name(out.name + ".ckpt.safetensors")
    check_outputs(files=[out, ckpt], dirs=[save_renders])
    if resume and not ckpt.is_file():
        raise GenlsError(f"{ckpt}: no checkpoint to resume from")
    bg = parse_background(background)

    from genls_cli.device import resolve_device
    from genls_cli.fitting.rgb_run import RGBRun, run_fit_rgb
    from genls_cli.settings import from_flags

    densify = DensifyConfig(grad_threshold=densify_grad_threshold)
    cfg = from_flags(RGBConfig, locals(), densify=densify, background=bg, start=start.value)
    run = from_flags(RGBRun, locals(), root=root, output=out, checkpoint=ckpt, device=resolve_device(device))
    with _IterationBar() as bar:
        result = run_fit_rgb(run, bar, log)
    if json_out:
        emit_json(result)


class _IterationBar:
    """The progress callback of run_fit_rgb: one bar per task (the start's stages when it
    triangulates, the iterations), appearing at its first update, all going with the context."""

    def __init__(self) -> None:
        self.bar = None
        self.tasks: dict[str, object] = {}

    def __enter__(self) -> _IterationBar:
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.stop()

    def __call__(self, what: str, done: int, total: int, status: str) -> None:
        if self.bar is None:
            self.bar = progress()
            self.bar.start()
        if what not in self.tasks:
            self.tasks[what] = self.bar.add_task(what, total=total, completed=done, status=status)
        self.bar.update(self.tasks[what], completed=done, status=status)
