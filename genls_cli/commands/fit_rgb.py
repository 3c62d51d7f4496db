"""``genls fit-rgb``: photometric 3D Gaussian Splatting of a posed image set."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from genls_cli.commands._common import (BackendOpt, DeviceOpt, JsonOpt, ResolutionOpt, SeedOpt, Start,
                                        check_backend, emit_json, log, parse_background, progress)

_TRAIN = "Training (3DGS defaults)"
_DENSE = "Densification"
_IO = "Evaluation and output"


def fit_rgb(
    scene_dir: Annotated[Path, typer.Argument(help="Scene folder (COLMAP sparse/0 + images/, or transforms.json).",
                                              show_default=False)],
    output: Annotated[Optional[Path], typer.Option("--output", "-o", show_default=False,
                                                   help="Output PLY (default: SCENE_DIR/scene.ply).")] = None,
    iterations: Annotated[int, typer.Option("--iterations", min=1, rich_help_panel=_TRAIN)] = 30_000,
    sh_degree: Annotated[int, typer.Option("--sh-degree", min=0, max=3, rich_help_panel=_TRAIN,
                                           help="Largest SH degree, reached one step per 1000 iterations.")] = 3,
    resolution: ResolutionOpt = None,
    lambda_dssim: Annotated[float, typer.Option("--lambda-dssim", rich_help_panel=_TRAIN,
                                                help="Weight of (1 - SSIM) in the loss.")] = 0.2,
    random_background: Annotated[bool, typer.Option("--random-background", rich_help_panel=_TRAIN,
                                                    help="Render on a random colour each iteration.")] = False,
    background: Annotated[str, typer.Option("--background", rich_help_panel=_TRAIN,
                                            help="Background colour R,G,B in [0, 1]; RGBA images are composited on it "
                                                 "(1,1,1 for Blender scenes, as 3DGS's --white_background).")] = "0,0,0",
    densify_from: Annotated[int, typer.Option("--densify-from", rich_help_panel=_DENSE)] = 500,
    densify_until: Annotated[Optional[int], typer.Option(
        "--densify-until", rich_help_panel=_DENSE, show_default=False,
        help="Last densification (and opacity reset) iteration (default: half the run, at most 15000).")] = None,
    densify_interval: Annotated[int, typer.Option("--densify-interval", min=1, rich_help_panel=_DENSE)] = 100,
    densify_grad_threshold: Annotated[float, typer.Option("--densify-grad-threshold", rich_help_panel=_DENSE,
                                                          help="Mean view-space gradient (NDC units) that triggers "
                                                               "clone/split.")] = 0.0002,
    opacity_reset_interval: Annotated[int, typer.Option("--opacity-reset-interval", min=1,
                                                        rich_help_panel=_DENSE)] = 3000,
    eval: Annotated[bool, typer.Option("--eval", rich_help_panel=_IO,
                                       help="Hold out every 8th image as a test view and report PSNR/SSIM.")] = False,
    test_every: Annotated[int, typer.Option("--test-every", min=0, rich_help_panel=_IO,
                                            help="Evaluate the test views every N iterations (0: at the end only).")] = 0,
    save_every: Annotated[int, typer.Option("--save-every", min=0, rich_help_panel=_IO,
                                            help="Write a checkpoint every N iterations (0: only on Ctrl-C).")] = 0,
    checkpoint: Annotated[Optional[Path], typer.Option(
        "--checkpoint", show_default=False, rich_help_panel=_IO,
        help="Checkpoint file (default: OUTPUT with .ckpt.safetensors appended).")] = None,
    resume: Annotated[bool, typer.Option("--resume", rich_help_panel=_IO,
                                         help="Continue from the checkpoint.")] = False,
    save_renders: Annotated[Optional[Path], typer.Option(
        "--save-renders", show_default=False, rich_help_panel=_IO,
        help="Write PNG renders of the test views (all views without --eval) to this folder.")] = None,
    start: Annotated[Start, typer.Option(
        "--start", rich_help_panel=_TRAIN, case_sensitive=False,
        help="Initial points: auto (the scene's points, else triangulated from the poses, else random), "
             "points, triangulate (SIFT + COLMAP with the poses fixed, cached in ~/.cache/genls/points) "
             "or random (in the region the cameras share).")] = "auto",
    backend: BackendOpt = "auto",
    device: DeviceOpt = "auto",
    seed: SeedOpt = 0,
    json_out: JsonOpt = False,
) -> None:
    """Fit a 3D Gaussian Splatting scene to posed images (the geometry the language field attaches to).

    Writes a 3DGS-compatible PLY. Ctrl-C saves a checkpoint and a valid PLY; --resume continues.

    Example: genls fit-rgb scenes/demo -o demo.ply --iterations 7000 --eval --json
    """
    from genls_cli.errors import GenlsError, Interrupted, require_dir
    from genls_cli.outputs import check_outputs

    root = require_dir(scene_dir, "scene directory")
    out = output or root / "scene.ply"
    ckpt = checkpoint or out.with_name(out.name + ".ckpt.safetensors")
    check_outputs(files=[out, ckpt], dirs=[save_renders])
    if resume and not ckpt.is_file():
        raise GenlsError(f"{ckpt}: no checkpoint to resume from")
    bg = parse_background(background)
    check_backend(backend)

    import torch

    from genls_cli import signals
    from genls_cli.device import resolve_device
    from genls_cli.fitting.densify import DensifyConfig
    from genls_cli.fitting.rgb import RGBConfig, RGBTrainer, train
    from genls_cli.formats.atomic import StagedFiles
    from genls_cli.formats.ply import write_ply
    from genls_cli.scenes import load_scene

    dev = resolve_device(device)
    torch.manual_seed(seed)
    scene = load_scene(root, resolution, background=bg)  # RGBA images are composited on it
    cfg = RGBConfig(iterations=iterations, sh_degree=sh_degree, lambda_dssim=lambda_dssim,
                    densify_from=densify_from, densify_until=densify_until, densify_interval=densify_interval,
                    opacity_reset_interval=opacity_reset_interval,
                    densify=DensifyConfig(grad_threshold=densify_grad_threshold),
                    random_background=random_background, background=bg, seed=seed, backend=backend, start=start.value)
    trainer = RGBTrainer(scene, cfg, device=dev, eval=eval, log=log)
    log(f"start: {trainer.start.describe()} in {trainer.start.seconds:.1f} s")
    render_cams = trainer.test_cams or trainer.train_cams
    if save_renders is not None:  # every render's file, before any work
        check_outputs(files=[save_renders / f"{c.stem}.png" for c in render_cams],
                      reads=[c.image_path for c in scene.cameras])
    resumed_from = None
    if resume:
        trainer.load_checkpoint(ckpt)
        resumed_from = trainer.iteration
        log(f"resumed from {ckpt} at iteration {trainer.iteration}")
    evals: list[dict] = []

    def on_eval(it: int, metrics: dict) -> None:
        evals.append({"iteration": it, **metrics})
        log(f"[iteration {it}] test PSNR {metrics['psnr']:.2f} dB, SSIM {metrics['ssim']:.4f}")

    recent: list[float] = []
    seconds = 0.0
    result = {}
    try:  # from here on Ctrl-C or SIGTERM saves the checkpoint and the PLY
        log(f"fit-rgb: {len(trainer.train_cams)} training and {len(trainer.test_cams)} test views, "
            f"{trainer.gaussians.num} initial Gaussians, device {dev}")
        with progress() as bar:
            task = bar.add_task("fit-rgb", total=iterations, completed=trainer.iteration, status="")

            def on_step(it: int, info: dict) -> None:
                recent.append(info["psnr"])
                del recent[:-100]
                if it % 10 == 0 or it == iterations:
                    bar.update(task, completed=it, status=f"loss {info['loss']:.4f}  PSNR "
                                                          f"{sum(recent) / len(recent):.2f}  "
                                                          f"{trainer.gaussians.num} Gaussians")

            seconds = train(trainer, iterations, on_step, test_every, on_eval, save_every, ckpt)

        result = {"output": str(out), "iterations": trainer.iteration, "gaussians": trainer.gaussians.num,
                  "seconds": round(seconds, 2), "device": dev, "backend": backend,
                  "train_psnr": round(sum(recent) / len(recent), 3) if recent else None,
                  "start": trainer.start.describe(), "resumed_from": resumed_from}
        if trainer.test_cams:
            final = trainer.evaluate()
            result["test"] = {k: round(v, 4) if isinstance(v, float) else v for k, v in final.items()}
            result["evaluations"] = evals
            log(f"test PSNR {final['psnr']:.2f} dB, SSIM {final['ssim']:.4f} on {final['views']} views")
            from genls_cli.fitting.metrics import lpips_fn

            lp = lpips_fn(dev)
            if lp is not None:
                result["test"]["lpips"] = round(sum(lp(trainer.render(c).image.clamp(0, 1),
                                                       trainer.test_images.get(c))
                                                    for c in trainer.test_cams) / len(trainer.test_cams), 4)
        with StagedFiles() as staged:  # the renders appear with the PLY or not at all
            if save_renders is not None:
                result["renders"] = _save_renders(trainer, render_cams, save_renders, staged)
            write_ply(out, trainer.cloud())
            if save_every:
                trainer.save_checkpoint(ckpt)
            staged.commit()
    except KeyboardInterrupt:
        trainer.save_checkpoint(ckpt)
        write_ply(out, trainer.cloud())
        raise Interrupted(f"{signals.stopped_by()} at iteration {trainer.iteration}: wrote {out} and {ckpt}; "
                          "continue with --resume") from None
    log(f"wrote {out} ({trainer.gaussians.num} Gaussians, {seconds:.1f} s)")
    if json_out:
        emit_json(result)


def _save_renders(trainer, cams, folder: Path, staged) -> list[str]:
    """Render ``cams`` to ``folder/<stem>.png`` through ``staged`` (committed by the caller)."""
    import cv2
    import numpy as np
    import torch

    from genls_cli.errors import GenlsError

    paths = []
    with torch.no_grad():
        for cam in cams:
            img = trainer.render(cam).image.clamp(0, 1).cpu().numpy()
            ok, buf = cv2.imencode(".png", cv2.cvtColor(np.round(img * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
            if not ok:
                raise GenlsError(f"could not encode the render of {cam.name}")
            path = folder / f"{cam.stem}.png"
            staged.path(path).write_bytes(buf.tobytes())
            paths.append(str(path))
    return paths
