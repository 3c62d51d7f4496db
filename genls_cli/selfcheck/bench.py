"""Side-by-side timings: genls's kernel against a baseline on the same inputs, in the same run.

On a GPU the baseline is gsplat (when installed and built); on the CPU it is genls's own torch
reference. Each row times forward and forward+backward (the loss is a fixed random weighting of the
image), as the median of ``reps`` runs after warm-up (CUDA events, synchronised), records the peak
GPU memory above the inputs (``torch.cuda.max_memory_allocated``), the time ratio genls / baseline,
and how far the two images are apart.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from genls_cli.ops import rasterize
from genls_cli.selfcheck.table import time_ms


@dataclass
class Case:
    name: str  # "garden" or "random"
    channels: int
    build: Callable[[], tuple]  # () -> (scene, viewmat, K, width, height)


@dataclass
class Impl:
    """One way to render: ``fn(inputs, viewmat, K, width, height) -> (image, alpha)`` on ``device``,
    where ``inputs`` are the five scene tensors (requiring grad)."""

    name: str
    device: str
    fn: Callable


def genls_impl(backend: str, device: str) -> Impl:
    def fn(ins, viewmat, K, width, height):
        out = rasterize(*ins, viewmat, K, width, height, backend=backend)
        return out.image, out.alpha

    return Impl(f"genls {backend}", device, fn)


def gsplat_impl(version: str) -> Impl:
    from genls_cli.selfcheck import gsplat_compare

    def fn(ins, viewmat, K, width, height):
        image, alpha, _ = gsplat_compare.render(gsplat_compare.to_gsplat(ins, viewmat, K), width, height)
        return image, alpha

    return Impl(f"gsplat {version}", "cuda", fn)


def time_impl(impl: Impl, scene, viewmat, K, width, height, reps: int, budget_s: float):
    """(timings dict, image on the CPU) of one implementation on one scene."""
    dev = impl.device
    cuda = dev == "cuda"
    ins = [t.detach().to(dev).contiguous().requires_grad_(True) for t in scene]
    viewmat, K = viewmat.to(dev), K.to(dev)
    w = torch.rand(height, width, scene[4].shape[1], generator=torch.Generator().manual_seed(1)).to(dev)

    def fwd():
        return impl.fn(ins, viewmat, K, width, height)

    def fwd_bwd():
        for t in ins:
            t.grad = None
        image, _ = fwd()
        (image * w).sum().backward()

    image, alpha = fwd()  # the first call loads kernels and warms the allocator
    image, alpha = image.detach().cpu(), alpha.detach().cpu()
    slow = not cuda
    warm = 1 if slow else 3
    row = {}
    row["fwd_ms"], row["fwd_runs"] = time_ms(fwd, cuda, warm, reps, budget_s)
    row["fwd_bwd_ms"], row["fwd_bwd_runs"] = time_ms(fwd_bwd, cuda, 1, reps, budget_s)
    row["peak_mb"] = None
    if cuda:
        for t in ins:
            t.grad = None
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        fwd_bwd()
        torch.cuda.synchronize()
        row["peak_mb"] = round((torch.cuda.max_memory_allocated() - base) / 2**20, 1)
    for k in ("fwd_ms", "fwd_bwd_ms"):
        row[k] = round(row[k], 3)
    return row, image, alpha  # the inputs and gradients are freed with this frame


AGREE_FRACTION = 0.999  # images agree when this share of pixels is within the tolerance in every channel


def agreement(a_img, a_alpha, b_img, b_alpha, tol: float) -> dict:
    """How far two renderings are apart; ``agree`` as defined by AGREE_FRACTION."""
    d = (a_img - b_img).abs()
    within = float((d.amax(-1) <= tol).float().mean())
    return {
        "image_max_abs_diff": float(d.max()),
        "alpha_max_abs_diff": float((a_alpha - b_alpha).abs().max()),
        "tolerance": tol,
        "pixels_within_tolerance": within,
        "agree": within >= AGREE_FRACTION,
    }


def run_case(
    case: Case, genls: Impl, baseline: Impl | None, baseline_skip: str | None, reps: int, budget_s: float, tol: float
) -> dict:
    """One row: genls and (unless skipped, with the reason) the baseline on the same scene."""
    scene, viewmat, K, width, height = case.build()
    row = {
        "case": case.name,
        "channels": case.channels,
        "gaussians": int(scene[0].shape[0]),
        "size": f"{width}x{height}",
    }
    timing, img, alpha = time_impl(genls, scene, viewmat, K, width, height, reps, budget_s)
    _release(genls)
    row["genls"] = {"impl": genls.name, "device": genls.device, **timing}
    if baseline is None:
        row["baseline"] = {"skipped": baseline_skip}
        return row
    timing, b_img, b_alpha = time_impl(baseline, scene, viewmat, K, width, height, reps, budget_s)
    _release(baseline)
    row["baseline"] = {"impl": baseline.name, "device": baseline.device, **timing}
    row["ratio_fwd"] = round(row["genls"]["fwd_ms"] / row["baseline"]["fwd_ms"], 3)
    row["ratio_fwd_bwd"] = round(row["genls"]["fwd_bwd_ms"] / row["baseline"]["fwd_bwd_ms"], 3)
    row["agreement"] = agreement(img, alpha, b_img, b_alpha, tol)
    return row


def _release(impl: Impl) -> None:
    """Give the cached GPU blocks of one implementation back before the next one is measured."""
    if impl.device == "cuda":
        torch.cuda.empty_cache()


def table(rows: list[dict]) -> str:
    """The rows as a fixed-width text table (ratio = genls time / baseline time)."""
    head = (
        f"{'case':<8}{'C':>4}{'N':>9}{'size':>11}  {'genls':<12}{'fwd ms':>9}{'f+b ms':>9}{'peak MB':>9}"
        f"  {'baseline':<14}{'fwd ms':>9}{'f+b ms':>9}{'peak MB':>9}{'ratio f':>9}{'ratio f+b':>10}{'max|d|':>9}"
    )
    lines = [head]
    mb = lambda v: "-" if v is None else f"{v:.0f}"  # noqa: E731
    for r in rows:
        g, b = r["genls"], r["baseline"]
        left = (
            f"{r['case']:<8}{r['channels']:>4}{r['gaussians']:>9}{r['size']:>11}  {g['impl']:<12}"
            f"{g['fwd_ms']:>9.2f}{g['fwd_bwd_ms']:>9.2f}{mb(g['peak_mb']):>9}"
        )
        if "skipped" in b:
            lines.append(f"{left}  skipped: {b['skipped']}")
            continue
        lines.append(
            f"{left}  {b['impl']:<14}{b['fwd_ms']:>9.2f}{b['fwd_bwd_ms']:>9.2f}{mb(b['peak_mb']):>9}"
            f"{r['ratio_fwd']:>9.3g}{r['ratio_fwd_bwd']:>10.3g}{r['agreement']['image_max_abs_diff']:>9.1e}"
        )
    return "\n".join(lines)
