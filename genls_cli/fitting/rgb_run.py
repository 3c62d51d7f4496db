"""``genls fit-rgb`` as a function: fit, evaluate (PSNR, SSIM, LPIPS when installed), write the PLY
and the test renders together, and on Ctrl-C or SIGTERM save a checkpoint and a valid PLY
(docs/design.md, "Errors, outputs and signals")."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from genls_cli.fitting.rgb import RGBConfig, RGBTrainer, train
from genls_cli.scenes import Camera

StepProgress = Callable[[str, int, int, str], None]  # (task, done, total, status)
START_TASK, FIT_TASK = "fit-rgb start", "fit-rgb"  # the start's stages (a triangulation), the iterations
Log = Callable[[str], None]


@dataclass
class RGBRun:
    """What one fit-rgb run reads and writes; the training itself is ``cfg``."""

    root: Path
    output: Path
    checkpoint: Path
    cfg: RGBConfig
    resolution: int | None = None
    eval: bool = False
    test_every: int = 0  # evaluate the test views every N iterations (0: at the end only)
    save_every: int = 0  # checkpoint every N iterations (0: only when interrupted)
    resume: bool = False
    save_renders: Path | None = None  # PNG renders of the test views (all views without eval)
    device: str = "cpu"


def run_fit_rgb(run: RGBRun, progress: StepProgress | None = None, log: Log | None = None) -> dict:
    """Fit ``run.root`` and write ``run.output``; returns the JSON report. Raises Interrupted
    (after writing the checkpoint and the PLY) when the run is stopped."""
    from genls_cli import signals
    from genls_cli.errors import Interrupted
    from genls_cli.formats.ply import write_ply
    from genls_cli.output_guard import check_outputs
    from genls_cli.scenes import load_scene

    say = log or (lambda m: None)
    torch.manual_seed(run.cfg.seed)
    scene = load_scene(run.root, run.resolution, background=run.cfg.background)  # RGBA images are composited on it
    from genls_cli.scenes.points import Start

    # a resumed run's Gaussians come from the checkpoint: its start (a triangulation) is not computed
    start = Start.resumed() if run.resume else None
    stages = (lambda done, total, status: progress(START_TASK, done, total, status)) if progress else None
    trainer = RGBTrainer(scene, run.cfg, device=run.device, eval=run.eval, log=say, start=start, start_progress=stages)
    say(f"start: {trainer.start.describe()} in {trainer.start.seconds:.1f} s")
    render_cams = trainer.test_cams or trainer.train_cams
    if run.save_renders is not None:  # every render's file, before any work
        check_outputs(
            files=[run.save_renders / c.output_name(".png") for c in render_cams],
            reads=[c.image_path for c in scene.cameras],
        )
    resumed_from = None
    if run.resume:
        trainer.load_checkpoint(run.checkpoint)
        resumed_from = trainer.iteration
        say(f"resumed from {run.checkpoint} at iteration {trainer.iteration}")
    try:  # from here on Ctrl-C or SIGTERM saves the checkpoint and the PLY
        result, seconds = _fit(trainer, run, resumed_from, progress, say)
        _write(trainer, run, render_cams, result)
    except KeyboardInterrupt:
        trainer.save_checkpoint(run.checkpoint)
        write_ply(run.output, trainer.cloud())
        raise Interrupted(
            f"{signals.stopped_by()} at iteration {trainer.iteration}: wrote {run.output} and "
            f"{run.checkpoint}; continue with --resume"
        ) from None
    say(f"wrote {run.output} ({trainer.gaussians.num} Gaussians, {seconds:.1f} s)")
    return result


def _fit(
    trainer: RGBTrainer, run: RGBRun, resumed_from: int | None, progress: StepProgress | None, say: Log
) -> tuple[dict, float]:
    """Train to ``cfg.iterations``, then evaluate the test views: the report without the outputs,
    and the training seconds."""
    iterations = run.cfg.iterations
    say(
        f"fit-rgb: {len(trainer.train_cams)} training and {len(trainer.test_cams)} test views, "
        f"{trainer.gaussians.num} initial Gaussians, device {run.device}"
    )
    evals: list[dict] = []
    recent: list[float] = []

    def on_eval(it: int, metrics: dict) -> None:
        evals.append({"iteration": it, **metrics})
        say(f"[iteration {it}] test PSNR {metrics['psnr']:.2f} dB, SSIM {metrics['ssim']:.4f}")

    def on_step(it: int, info: dict) -> None:
        recent.append(info["psnr"])
        del recent[:-100]
        if progress and (it % 10 == 0 or it == iterations):
            progress(
                FIT_TASK,
                it,
                iterations,
                f"loss {info['loss']:.4f}  PSNR {sum(recent) / len(recent):.2f}  {trainer.gaussians.num} Gaussians",
            )

    if progress:
        progress(FIT_TASK, trainer.iteration, iterations, "")
    seconds = train(trainer, iterations, on_step, run.test_every, on_eval, run.save_every, run.checkpoint)
    hidden = trainer.prune_inside_near_plane()
    if hidden:
        say(f"pruned {hidden} Gaussians that a training camera culls at its near plane while they cover it")
    result = {
        "output": str(run.output),
        "iterations": trainer.iteration,
        "gaussians": trainer.gaussians.num,
        "seconds": round(seconds, 2),
        "device": run.device,
        "backend": run.cfg.backend,
        "train_psnr": round(sum(recent) / len(recent), 3) if recent else None,
        "start": trainer.start.describe(),
        "resumed_from": resumed_from,
    }
    if trainer.test_cams:
        final = trainer.evaluate()
        result["test"] = {k: round(v, 4) if isinstance(v, float) else v for k, v in final.items()}
        result["evaluations"] = evals
        say(f"test PSNR {final['psnr']:.2f} dB, SSIM {final['ssim']:.4f} on {final['views']} views")
        lp = _test_lpips(trainer, run.device)
        if lp is not None:
            result["test"]["lpips"] = round(lp, 4)
    return result, seconds


def _test_lpips(trainer: RGBTrainer, device: str) -> float | None:
    """Mean LPIPS (VGG) over the test views, or None without the lpips package and its weights."""
    from genls_cli.fitting.metrics import lpips_fn

    lp = lpips_fn(device)
    if lp is None:
        return None
    return sum(lp(trainer.render(c).image.clamp(0, 1), trainer.test_images.get(c)) for c in trainer.test_cams) / len(
        trainer.test_cams
    )


def _write(trainer: RGBTrainer, run: RGBRun, render_cams: list[Camera], result: dict) -> None:
    """The PLY, the renders and (with save_every) the checkpoint, appearing together or not at all."""
    from genls_cli.formats.atomic import StagedFiles
    from genls_cli.formats.ply import write_ply

    with StagedFiles() as staged:
        if run.save_renders is not None:
            result["renders"] = _save_renders(trainer, render_cams, run.save_renders, staged)
        write_ply(run.output, trainer.cloud())
        if run.save_every:
            trainer.save_checkpoint(run.checkpoint)
        staged.commit()


def _save_renders(trainer: RGBTrainer, cams: list[Camera], folder: Path, staged) -> list[str]:
    """Render ``cams`` to ``folder/<image name>.png`` (``Camera.output_name``) through ``staged``
    (committed by the caller)."""
    from genls_cli.formats.images import encode_png

    paths = []
    with torch.no_grad():
        for cam in cams:
            img = trainer.render(cam).image.clamp(0, 1).cpu().numpy()
            path = folder / cam.output_name(".png")
            staged.path(path).write_bytes(encode_png(img, name=f"the render of {cam.name}"))
            paths.append(str(path))
    return paths
