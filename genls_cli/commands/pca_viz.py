"""``genls pca-viz``: the language field as colours — a PCA of the per-Gaussian features."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from genls_cli.commands._common import (
    BackendOpt,
    DeviceOpt,
    JsonOpt,
    Level,
    ResolutionOpt,
    SeedOpt,
    Space,
    ViewsOpt,
    emit_json,
    log,
    parse_background,
    progress,
)
from genls_cli.lang_options import parse_views


def pca_viz(
    scene_ply: Annotated[
        Path, typer.Argument(help="Scene PLY with language latents (written by genls fit-lang).", show_default=False)
    ],
    output: Annotated[Path, typer.Option("--output", "-o", help="Output folder (created).", show_default=False)],
    ae: Annotated[
        Path | None,
        typer.Option("--ae", show_default=False, help="The autoencoder of the latents (needed for --space decoded)."),
    ] = None,
    space: Annotated[
        Space,
        typer.Option(
            "--space",
            case_sensitive=False,
            help="decoded (the 512-d CLIP features the latents stand for) or latent (the stored k-d latents).",
        ),
    ] = "decoded",
    level: Annotated[
        Level | None,
        typer.Option(
            "--level", show_default=False, case_sensitive=False, help="s, m or l (default: every level in the PLY)."
        ),
    ] = None,
    scene: Annotated[
        Path | None, typer.Option("--scene", show_default=False, help="Scene folder: also render a PNG per view.")
    ] = None,
    views: ViewsOpt = None,
    resolution: ResolutionOpt = None,
    sample: Annotated[
        int, typer.Option("--sample", min=2, help="Gaussians (drawn at random) the PCA is fitted on.")
    ] = 200_000,
    percentiles: Annotated[
        str, typer.Option("--percentiles", help="Percentiles mapped to 0 and 1 per component.")
    ] = "1,99",
    background: Annotated[str, typer.Option("--background", help="Background colour R,G,B in [0, 1].")] = "0,0,0",
    batch_size: Annotated[int, typer.Option("--batch-size", min=1, help="Gaussians decoded per step.")] = 65_536,
    force: Annotated[bool, typer.Option("--force", help="Use --ae even when the PLY records a different one.")] = False,
    backend: BackendOpt = "auto",
    device: DeviceOpt = "auto",
    seed: SeedOpt = 0,
    json_out: JsonOpt = False,
) -> None:
    """Colour the language field by the first 3 principal components of its features.

    One PCA for the whole scene, fitted on a random subset of --sample
    Gaussians, so a colour means the same feature in every view; each
    component is stretched between its --percentiles to [0, 1] as red, green,
    blue. Writes OUT/pca_<level>.ply (SH DC = the colour: open it in any 3DGS
    viewer) and, with --scene, OUT/<level>/<view>.png renders. Decoding runs
    over every Gaussian in batches, the heavy step on CPU (--space latent
    skips it).

    Example: genls pca-viz scene_lang.ply --ae ae.safetensors --scene scenes/demo --views all -o pca/
    """
    from genls_cli.errors import GenlsError
    from genls_cli.viz.pca import PcaVizSettings, run_pca_viz

    try:
        lo, hi = (float(v) for v in percentiles.split(","))
    except ValueError:
        raise GenlsError(f"--percentiles {percentiles}: expected two numbers, e.g. 1,99") from None
    settings = PcaVizSettings(
        ply=scene_ply,
        output=output,
        ae=ae,
        space=space,
        level=level,
        scene=scene,
        views=parse_views(views),
        resolution=resolution,
        sample=sample,
        percentiles=(lo, hi),
        background=parse_background(background),
        batch_size=batch_size,
        force=force,
        backend=backend,
        device=device,
        seed=seed,
    )
    with progress(transient=True) as bar:
        task = bar.add_task("pca-viz", total=None, status="")
        result = run_pca_viz(
            settings, log, lambda what, done, total: bar.update(task, description=what, completed=done, total=total)
        )
    if json_out:
        emit_json(result)
