"""``genls pca-viz``: the language field as colours — a PCA of the per-Gaussian features."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from genls_cli.lang_options import parse_views
from genls_cli.commands._common import (BackendOpt, DeviceOpt, JsonOpt, Level, ResolutionOpt, SeedOpt, Space,
                                        ViewsOpt, check_backend, emit_json, log, parse_background, progress)


def pca_viz(
    scene_ply: Annotated[Path, typer.Argument(help="Scene PLY with language latents (written by genls fit-lang).",
                                              show_default=False)],
    output: Annotated[Path, typer.Option("--output", "-o", help="Output folder (created).", show_default=False)],
    ae: Annotated[Optional[Path], typer.Option("--ae", show_default=False,
                                               help="The autoencoder of the latents (needed for --space decoded).")] = None,
    space: Annotated[Space, typer.Option("--space", case_sensitive=False, help="decoded (the 512-d CLIP features the latents stand for) "
                                       "or latent (the stored k-d latents).")] = "decoded",
    level: Annotated[Optional[Level], typer.Option("--level", show_default=False, case_sensitive=False,
                                                 help="s, m or l (default: every level in the PLY).")] = None,
    scene: Annotated[Optional[Path], typer.Option("--scene", show_default=False,
                                                  help="Scene folder: also render a PNG per view.")] = None,
    views: ViewsOpt = None,
    resolution: ResolutionOpt = None,
    sample: Annotated[int, typer.Option("--sample", min=2,
                                        help="Gaussians (drawn at random) the PCA is fitted on.")] = 200_000,
    percentiles: Annotated[str, typer.Option("--percentiles", help="Percentiles mapped to 0 and 1 per "
                                             "component.")] = "1,99",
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
    import time

    from genls_cli.errors import GenlsError, require_dir, require_file
    from genls_cli.choices import LEVELS
    from genls_cli.formats.ply import read_ply

    start = time.perf_counter()
    require_file(scene_ply, "PLY file")
    if space == "decoded" and ae is None:
        raise GenlsError("--space decoded needs --ae (or use --space latent)")
    if ae is not None:
        require_file(ae, "autoencoder")
    check_backend(backend)
    try:
        lo, hi = (float(v) for v in percentiles.split(","))
    except ValueError:
        raise GenlsError(f"--percentiles {percentiles}: expected two numbers, e.g. 1,99") from None
    bg = parse_background(background)
    if scene is not None:
        require_dir(scene, "scene directory")
    elif parse_views(views) is not None:
        raise GenlsError(f"--views {views}: renders need --scene (the cameras)")
    if output.exists() and not output.is_dir():
        raise GenlsError(f"{output}: exists and is not a directory")

    cloud = read_ply(scene_ply)
    if not cloud.lang:
        raise GenlsError(f"{scene_ply}: the PLY has no language latents (lang_<level>_<i>); run genls fit-lang first")
    if level is not None:
        if level not in LEVELS:
            raise GenlsError(f"--level {level}: expected s, m or l")
        if level not in cloud.lang:
            raise GenlsError(f"--level {level}: {scene_ply} has latents for {', '.join(cloud.levels)} only")
        levels = (level.value,)
    else:
        levels = cloud.levels
    from genls_cli.outputs import check_outputs

    check_outputs(files=[output / f"pca_{lv}.ply" for lv in levels],
                  dirs=[output, *([output / lv for lv in levels] if scene is not None else [])],
                  reads=[scene_ply, ae])

    import cv2
    import numpy as np
    import torch

    from genls_cli.device import resolve_device
    from genls_cli.splats import Gaussians
    from genls_cli.formats.atomic import StagedFiles
    from genls_cli.formats.ply import write_ply
    from genls_cli.viz.pca import colored_cloud, pca_colors, render_colors

    dev = resolve_device(device)
    model = None
    if ae is not None:
        from genls_cli.models.autoencoder import load_autoencoder

        model, meta = load_autoencoder(ae, dev)
        ply_sha = cloud.meta.get("ae_sha256")
        if ply_sha and ply_sha != meta["weights_sha256"]:
            msg = f"{scene_ply} was fitted with autoencoder {ply_sha[:12]}…, but --ae {ae} is {meta['weights_sha256'][:12]}…"
            if not force:
                raise GenlsError(msg + " (pass --force to use it anyway)")
            log(f"warning: {msg}; using it anyway (--force)")
        if model.latent_dim != cloud.lang_dim:
            raise GenlsError(f"{scene_ply}: latents have {cloud.lang_dim} dims but {ae} has latent dim {model.latent_dim}")
    cams = []
    if scene is not None:
        from genls_cli.scenes import load_scene

        sc = load_scene(scene, resolution)
        cams = sc.select(parse_views(views))

    g = Gaussians.from_cloud(cloud, dev)
    result = {"ply": str(scene_ply), "space": space, "device": dev, "gaussians": cloud.num, "levels": {}}
    with StagedFiles() as staged:  # every level's files appear at the end, or none
        for lv in levels:
            with progress(transient=True) as bar:
                task = bar.add_task(f"pca {lv} ({space})", total=cloud.num, status="")
                with torch.no_grad():
                    colors, pca, used = pca_colors(g.lang[lv], space, model, sample, seed, batch_size, lo, hi,
                                                   lambda done, total: bar.update(task, completed=done, status=""))
            col = colors.cpu().numpy()
            ply_out = output / f"pca_{lv}.ply"
            write_ply(staged.path(ply_out), colored_cloud(cloud, col))
            pngs = []
            for cam in cams:
                with torch.no_grad():
                    img = render_colors(g, colors, cam, bg, backend)
                ok, buf = cv2.imencode(".png", cv2.cvtColor(np.round(img * 255).astype(np.uint8),
                                                            cv2.COLOR_RGB2BGR))
                if not ok:
                    raise GenlsError(f"could not encode the render of {cam.name}")
                png = output / lv / f"{cam.stem}.png"
                staged.path(png).write_bytes(buf.tobytes())
                pngs.append(str(png))
            result["levels"][lv] = {"ply": str(ply_out), "pngs": pngs, "fitted_on": used,
                                    "explained_variance": [round(v, 6) for v in pca.explained],
                                    "percentiles": {"low": lo, "high": hi, "low_values": pca.lo.tolist(),
                                                    "high_values": pca.hi.tolist()}}
            ev = ", ".join(f"{100 * v:.1f}%" for v in pca.explained)
            log(f"level {lv}: PCA on {used} of {cloud.num} Gaussians explains {ev}; wrote {ply_out}"
                + (f" and {len(pngs)} PNGs in {output / lv}" if pngs else ""))
        staged.commit()
    result["seconds"] = round(time.perf_counter() - start, 2)
    if json_out:
        emit_json(result)
