"""``genls fit-lang``: attach a language latent per Gaussian and level to a fitted 3DGS scene."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from genls_cli.commands._common import (
    BackendOpt,
    DeviceOpt,
    JsonOpt,
    LevelsOpt,
    Method,
    QuietOpt,
    ResolutionOpt,
    SeedOpt,
    emit_json,
    log,
    progress,
)

_FIT = "Fitting"
_IO = "Views and output"


def fit_lang(
    scene_dir: Annotated[
        Path,
        typer.Argument(help="Scene folder with language_features/<stem>.npz (genls preprocess).", show_default=False),
    ],
    scene_ply: Annotated[
        Path,
        typer.Argument(help="The fitted scene (genls fit-rgb); geometry and colour stay frozen.", show_default=False),
    ],
    ae: Annotated[
        Path,
        typer.Option(
            "--ae", show_default=False, help="The pretrained autoencoder (genls ae-pretrain) whose latents are fitted."
        ),
    ],
    output: Annotated[
        Path,
        typer.Option("--output", "-o", show_default=False, help="Output PLY: the scene plus lang_<level>_<i> latents."),
    ],
    method: Annotated[
        Method,
        typer.Option(
            "--method",
            rich_help_panel=_FIT,
            case_sensitive=False,
            help="lift: training-free weighted averaging (one pass per view); gradient: LangSplat's Adam fit; "
            "lift+gradient: lift, then refine.",
        ),
    ] = "lift",
    iterations: Annotated[
        int | None,
        typer.Option(
            "--iterations",
            min=0,
            show_default=False,
            rich_help_panel=_FIT,
            help="Gradient iterations (default: 30000 for gradient, 200 for lift+gradient; unused by lift).",
        ),
    ] = None,
    levels: LevelsOpt = None,
    min_coverage: Annotated[
        float,
        typer.Option(
            "--min-coverage",
            rich_help_panel=_FIT,
            help="Share of a Gaussian's rendering weight that must fall on mask-covered pixels for it to carry "
            "language at a level (0: keep every latent).",
        ),
    ] = 0.5,
    lr: Annotated[float, typer.Option("--lr", rich_help_panel=_FIT, help="Adam learning rate (gradient).")] = 0.0025,
    cos_weight: Annotated[
        float, typer.Option("--cos-weight", rich_help_panel=_FIT, help="γ in the loss L1 + γ (1 - cos) (gradient).")
    ] = 0.1,
    resolution: ResolutionOpt = None,
    eval: Annotated[
        bool,
        typer.Option(
            "--eval/--no-eval",
            rich_help_panel=_IO,
            help="Hold out every 8th view (3DGS's rule) and report the fit error there; --no-eval fits every view.",
        ),
    ] = True,
    prune_unseen: Annotated[
        bool,
        typer.Option(
            "--prune-unseen",
            rich_help_panel=_IO,
            help="Drop Gaussians that no training view renders (they keep zero latents otherwise).",
        ),
    ] = False,
    backend: BackendOpt = "auto",
    device: DeviceOpt = "auto",
    seed: SeedOpt = 0,
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Fit the 3D language field: a latent per Gaussian for each level s, m, l, all levels in one pass.

    Targets are the autoencoder's latents of each pixel's mask feature; pixels without a mask
    take no part. Writes the PLY atomically with the autoencoder's sha256 in its header.

    Example: genls fit-lang scenes/demo demo.ply --ae ae.safetensors -o demo_lang.ply --json
    """
    from genls_cli.errors import require_dir
    from genls_cli.lang_options import parse_levels

    require_dir(scene_dir, "scene directory")
    lv = parse_levels(levels or "s,m,l")
    from genls_cli.fitting.lang import LangConfig
    from genls_cli.settings import from_flags

    cfg = from_flags(LangConfig, locals(), method=method.value, levels=lv)
    cfg.check()
    from genls_cli.output_guard import check_outputs

    check_outputs(files=[output], reads=[scene_ply, ae])

    import torch

    from genls_cli.device import resolve_device
    from genls_cli.fitting.lang import fit_lang_files

    dev = resolve_device(device)
    torch.manual_seed(seed)
    with progress() as bar:
        doc = fit_lang_files(
            scene_dir,
            scene_ply,
            ae,
            output,
            cfg,
            eval=eval,
            resolution=resolution,
            device=dev,
            progress=_stage_bars(bar),
            log=log,
        )
    if json_out:
        emit_json(doc)


def _stage_bars(bar):
    """The progress callback of fit_lang_files: one bar per stage, added when the stage starts."""
    tasks: dict[str, int] = {}

    def on_progress(stage: str, done: int, total: int) -> None:
        if stage not in tasks:
            tasks[stage] = bar.add_task(stage, total=total, status="")
        bar.update(tasks[stage], completed=done)

    return on_progress
