"""Self-test of the rasterizer's CUDA backend on a GPU machine: build, agreement, benchmark.

    python -m genls_cli.ops.selftest [--json OUT] [--skip-bench] [--reps N]

1. Builds the CUDA kernel (TORCH_CUDA_ARCH_LIST set to the GPU's capability when unset) and, in a
   parallel process, the CPU kernel.
2. Checks cuda against the CPU kernel and the torch reference: stage by stage from identical
   inputs (projection; tile lists, exact; compositing: t_final and last exact, image to 1e-5;
   backward to 1e-3 normwise) and end to end, for channel counts 1, 3, 16, 19, 48, 70 (every
   register path and the generic one), image sizes 67x45 and 17x9, with and without background,
   antialiasing, hand-computed pixels, empty views, and gsplat's garden scene.
3. Benchmarks gsplat's profiling setup (tests/data/test_garden.npz cropped to [-2, 2]^3 = 111,785
   points, seeded attributes, camera 0 at 648x420) with 3 and 48 channels: forward and
   forward+backward milliseconds (median; CUDA events on the GPU) and peak GPU memory, for cuda,
   cpu and torch (the reference, on the GPU).

Prints one PASS/FAIL/SKIP line per check and a table, writes everything as JSON with --json, and
exits 1 when any check failed. Without a GPU it runs the CPU part (CPU kernel against the torch
reference, CPU benchmark at a quarter of the resolution) and says that the CUDA checks were skipped.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
import traceback
from pathlib import Path

from genls_cli.ops.scenes import random_scene
from genls_cli.ops.scenes import test_camera as camera

PACKAGE_PARENT = Path(__file__).resolve().parents[2]
FUNCTIONS = ("project_forward", "project_backward", "bin_tiles", "rasterize_forward", "rasterize_backward")
GARDEN_CANDIDATES = [PACKAGE_PARENT / "tests" / "data" / "test_garden.npz",
                     PACKAGE_PARENT.parent / "shared" / "data" / "test_garden.npz",
                     PACKAGE_PARENT.parent.parent / "shared" / "data" / "test_garden.npz"]


def log(msg: str = "") -> None:
    print(msg, flush=True)


class Skip(Exception):
    pass


class Report:
    def __init__(self):
        self.checks: list[dict] = []

    def check(self, name: str, fn, *args) -> bool:
        t0 = time.perf_counter()
        try:
            detail, status = fn(*args) or "", "PASS"
        except Skip as e:
            detail, status = str(e), "SKIP"
        except AssertionError as e:
            detail, status = str(e) or "assertion failed", "FAIL"
        except Exception as e:  # a crash in one check must not stop the others
            frames = traceback.extract_tb(e.__traceback__)
            where = f" at {Path(frames[-1].filename).name}:{frames[-1].lineno}" if frames else ""
            detail, status = f"{type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''}{where}", "FAIL"
        dt = time.perf_counter() - t0
        self.checks.append({"name": name, "status": status, "detail": detail, "seconds": round(dt, 2)})
        log(f"{status} {name} [{dt:.1f}s]{' ' + detail if detail else ''}")
        return status == "PASS"

    def failed(self) -> list[dict]:
        return [c for c in self.checks if c["status"] == "FAIL"]


# ---------------------------------------------------------------------------- scenes

def garden_path() -> Path:
    for p in GARDEN_CANDIDATES:
        if p.exists():
            return p
    raise Skip("test_garden.npz not found (looked in " + ", ".join(str(p.parent) for p in GARDEN_CANDIDATES) + ")")


def garden_scene(scale=1.0, channels=3):
    from genls_cli.ops.scenes import garden_scene as load

    return load(garden_path(), scale, channels)


# ---------------------------------------------------------------------------- comparisons

def rel_err(ref, got) -> tuple[float, float]:
    """(normwise relative error, max abs error relative to the largest |ref|)."""
    ref, got = ref.double().cpu(), got.double().cpu()
    scale = ref.abs().max().item()
    if scale == 0:
        return (0.0 if got.abs().max().item() == 0 else math.inf), got.abs().max().item()
    return ((ref - got).norm() / ref.norm()).item(), (ref - got).abs().max().item() / scale


def assert_grads(refs, gots, names, rtol=1e-3) -> float:
    worst = 0.0
    for name, a, b in zip(names, refs, gots):
        if a is None and b is None:
            continue
        assert b is not None and a is not None, f"{name}: gradient missing"
        assert bool(torch_isfinite(b)), f"{name}: non-finite gradient"
        l2, mx = rel_err(a, b)
        assert l2 < rtol and mx <= rtol, f"{name}: rel L2 {l2:.2e}, max {mx:.2e} (limit {rtol:g})"
        worst = max(worst, l2, mx)
    return worst


def torch_isfinite(t):
    import torch

    return torch.isfinite(t).all()


class Kernels:
    """The module under test and how to reach it: the real CUDA module through rasterize(backend='cuda'), or
    (--emulated, for developing this script) tests/cuda_emu's host build of the same sources on CPU tensors."""

    def __init__(self, mod, device, emulated):
        self.mod, self.device, self.emulated = mod, device, emulated

    def render(self, scene, viewmat, K, width, height, background=None, antialias=False):
        from genls_cli.ops import kernels, rasterize

        if not self.emulated:
            return rasterize(*scene, viewmat, K, width, height, background=background, backend="cuda",
                             antialias=antialias)
        m2d, con, dep, rad, op = kernels.project(self.mod, *scene[:4], viewmat, K, width, height, antialias)
        image, alpha = kernels.rasterize_pixels(self.mod, m2d, con, op, scene[4], background, rad, dep, width, height)
        return image, alpha, rad


def render_and_grads(render, scene, viewmat, K, width, height, device, background=None, antialias=False, seed=1):
    """Image, alpha, radii and the gradients of a seeded random loss, all on the CPU."""
    import torch

    ins = [t.detach().clone().to(device).requires_grad_(True) for t in scene]
    bg = background.detach().clone().to(device).requires_grad_(True) if background is not None else None
    out = render(ins, viewmat.to(device), K.to(device), width, height, bg, antialias)
    image, alpha, radii = (out.image, out.alpha, out.radii) if hasattr(out, "image") else out
    g = torch.Generator().manual_seed(seed)
    w_img = torch.randn(image.shape, generator=g).to(device)
    w_alpha = torch.randn(alpha.shape, generator=g).to(device)
    ((image * w_img).sum() + (alpha * w_alpha).sum()).backward()
    grads = [t.grad for t in ins] + ([bg.grad] if bg is not None else [])
    return (image.detach().cpu(), alpha.detach().cpu(), radii.cpu(),
            [None if t is None else t.cpu() for t in grads])


def torch_render(ins, viewmat, K, width, height, bg, antialias):
    from genls_cli.ops import rasterize

    return rasterize(*ins, viewmat, K, width, height, background=bg, backend="torch", antialias=antialias)


def cpu_render(ins, viewmat, K, width, height, bg, antialias):
    from genls_cli.ops import rasterize

    return rasterize(*ins, viewmat, K, width, height, background=bg, backend="cpu", antialias=antialias)


def check_stagewise(kern: Kernels, cpu, scene, viewmat, K, width, height, background):
    """Projection, binning, compositing fwd/bwd of the module against the CPU kernel and the torch reference."""
    import torch

    from genls_cli.ops import kernels, torch_backend

    dev = kern.device
    on = lambda t: t.detach().clone().contiguous().to(dev)  # noqa: E731
    means, quats, scales, opac, feats = scene
    notes = []
    # projection: the same header and rounding as the CPU kernel (logf aside: it only sets radii)
    p_cpu = cpu.project_forward(means, quats, scales, opac, viewmat, K, width, height, False)
    p_mod = [t.cpu() for t in kern.mod.project_forward(*map(on, (means, quats, scales, opac, viewmat, K)),
                                                      width, height, False)]
    same_radii = (p_mod[3] == p_cpu[3]).all(1).float().mean().item()
    assert same_radii > 0.9999, f"radii agree for only {same_radii:.5f} of the Gaussians"
    vis = (p_cpu[3] > 0).all(1) & (p_mod[3] == p_cpu[3]).all(1)
    diffs = [(p_mod[i][vis] - p_cpu[i][vis]).abs().max().item() if vis.any() else 0.0 for i in (0, 1, 2, 4)]
    assert max(diffs) < 1e-3 and diffs[1] < 1e-5, f"projection differs from the CPU kernel: {diffs}"
    bitwise = all(torch.equal(p_mod[i][vis], p_cpu[i][vis]) for i in (0, 1, 2, 4))
    notes.append(f"proj radii {same_radii:.5f} {'bitwise' if bitwise else 'max|d| %.1e' % max(diffs)}")

    # binning from the reference projection: the CPU kernel's lists element for element
    ref = torch_backend.project(means, quats, scales, opac, viewmat, K, width, height)
    m2d, con, op, dep = [t.detach().contiguous() for t in (ref.means2d, ref.conics, ref.opacities, ref.depths)]
    rad = ref.radii
    b_cpu = cpu.bin_tiles(m2d, rad, dep, width, height)
    b_mod = [t.cpu() for t in kern.mod.bin_tiles(on(m2d), on(rad), on(dep), width, height)]
    for name, a, b in zip(["tile_offsets", "gauss_ids", "key_slot", "gauss_offsets"], b_cpu, b_mod):
        assert torch.equal(a, b), f"bin_tiles {name} differs from the CPU kernel"
    notes.append(f"bins exact ({b_cpu[1].numel()} keys)")

    # compositing from identical inputs: identical decisions
    bgk = background if background is not None else feats.new_zeros(0)
    f_cpu = cpu.rasterize_forward(m2d, con, op, feats, bgk, rad, b_cpu[0], b_cpu[1], width, height)
    f_mod = [t.cpu() for t in kern.mod.rasterize_forward(*map(on, (m2d, con, op, feats, bgk, rad, b_cpu[0], b_cpu[1])),
                                                        width, height)]
    assert torch.equal(f_mod[2], f_cpu[2]), f"last differs at {(f_mod[2] != f_cpu[2]).sum().item()} pixels"
    assert torch.equal(f_mod[1], f_cpu[1]), f"t_final differs at {(f_mod[1] != f_cpu[1]).sum().item()} pixels"
    d_img = (f_mod[0] - f_cpu[0]).abs().max().item()
    assert d_img <= 1e-6, f"image differs from the CPU kernel by {d_img:.2e}"
    notes.append(f"fwd t_final/last exact, img |d| {d_img:.0e}")

    # forward and backward against the torch reference (autograd)
    a = [t.clone().requires_grad_(True) for t in (m2d, con, op, feats)]
    b = [on(t).requires_grad_(True) for t in (m2d, con, op, feats)]
    img_t, alpha_t = torch_backend.rasterize_pixels(*a, background, rad, dep, width, height)
    img_m, alpha_m = kernels.rasterize_pixels(kern.mod, *b, None if background is None else on(background), on(rad),
                                              on(dep), width, height)
    d_ref = max((img_t - img_m.detach().cpu()).abs().max().item(), (alpha_t - alpha_m.detach().cpu()).abs().max().item())
    assert d_ref < 1e-5, f"image/alpha differ from the torch reference by {d_ref:.2e}"
    g = torch.Generator().manual_seed(3)
    w_img, w_alpha = torch.randn(img_t.shape, generator=g), torch.randn(alpha_t.shape, generator=g)
    ((img_t * w_img).sum() + (alpha_t * w_alpha).sum()).backward()
    ((img_m * w_img.to(dev)).sum() + (alpha_m * w_alpha.to(dev)).sum()).backward()
    worst = assert_grads([t.grad for t in a], [t.grad.cpu() for t in b], ["v_means2d", "v_conics", "v_opac", "v_features"])
    notes.append(f"vs torch img {d_ref:.0e} grads {worst:.0e}")
    return "; ".join(notes)


def check_end_to_end(kern: Kernels, scene, viewmat, K, width, height, background, antialias=False):
    ref = render_and_grads(torch_render, scene, viewmat, K, width, height, "cpu", background, antialias)
    got = render_and_grads(kern_render(kern), scene, viewmat, K, width, height, kern.device, background, antialias)
    import torch

    assert torch.equal(ref[2], got[2]), f"radii differ for {(ref[2] != got[2]).any(1).sum().item()} Gaussians"
    d = max((ref[0] - got[0]).abs().max().item(), (ref[1] - got[1]).abs().max().item())
    assert d < 1e-5, f"image/alpha differ from the torch reference by {d:.2e}"
    names = ["means", "quats", "scales", "opacities", "features", "background"]
    worst = assert_grads(ref[3], got[3], names)
    return f"img {d:.0e}, grads {worst:.0e}"


def kern_render(kern: Kernels):
    return lambda ins, vm, K, w, h, bg, aa: kern.render(ins, vm, K, w, h, bg, aa)


def check_hand_pixels(kern: Kernels):
    """Gaussians centred on one pixel centre, alpha = opacity there: clamp, stop and skip rules by hand."""
    import numpy as np
    import torch

    cases = {"clamp": ([1.0], [[1.0, 0.0]]), "stop": ([0.99, 0.99, 0.5], [[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]]),
             "skip": ([0.6, 0.0038, 0.5], [[0.2, 0.4], [50.0, 50.0], [1.0, 0.0]])}
    bg = torch.tensor([0.25, 0.75])
    for name, (opac, cols) in cases.items():
        n = len(opac)
        K = torch.tensor([[10.0, 0, 1.5], [0, 10.0, 1.5], [0, 0, 1]])
        depth = torch.arange(1, n + 1, dtype=torch.float32) * 2.0
        means = torch.stack([torch.zeros(n), torch.zeros(n), depth], 1)
        scene = [means, torch.tensor([[1.0, 0, 0, 0]] * n), torch.full((n, 3), 0.05) * depth[:, None],
                 torch.tensor(opac), torch.tensor(cols)]
        image, alpha, _, _ = render_and_grads(kern_render(kern), scene, torch.eye(4), K, 3, 3, kern.device, bg)
        T, out = 1.0, np.zeros(2)
        for a, c in zip(opac, cols):
            a = min(np.float32(0.99), np.float32(a))
            if a < np.float32(1 / 255):
                continue
            if T * float(np.float32(1) - a) <= 1e-4:
                break
            out += np.asarray(c) * float(a) * T
            T *= float(np.float32(1) - a)
        expected = out + T * bg.numpy()
        assert np.allclose(image[1, 1].numpy(), expected, rtol=1e-6, atol=1e-6), f"{name}: {image[1, 1]} vs {expected}"
        assert abs(alpha[1, 1, 0].item() - (1 - T)) < 1e-6, f"{name}: alpha"
    return "clamp, stop, skip"


def check_empty(kern: Kernels):
    import torch

    viewmat, K = camera(20, 12)
    scene = random_scene(n=30, channels=3)
    scene[0][:, 2] = -5.0
    bg = torch.tensor([0.1, 0.2, 0.3])
    image, alpha, radii, grads = render_and_grads(kern_render(kern), scene, viewmat, K, 20, 12, kern.device, bg)
    assert (radii == 0).all() and (alpha == 0).all(), "an all-behind view drew something"
    assert torch.allclose(image, bg.expand(12, 20, 3)), "an empty view is not the background"
    assert all(g is None or (g == 0).all() for g in grads[:-1]), "an empty view has non-zero gradients"
    empty = [torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 2)]
    image, alpha, _, _ = render_and_grads(kern_render(kern), empty, viewmat, K, 10, 10, kern.device)
    assert image.shape == (10, 10, 2) and (image == 0).all() and (alpha == 0).all(), "zero Gaussians"
    return "all-behind view and zero Gaussians"


def check_bad_inputs(kern: Kernels):
    from genls_cli.ops import rasterize

    if kern.emulated:
        raise Skip("the emulation takes host tensors")
    viewmat, K = camera(10, 10)
    means, quats, scales, opac, feats = random_scene(n=5)
    try:
        kern.mod.project_forward(means, quats, scales, opac, viewmat, K, 10, 10, False)
    except RuntimeError as e:
        assert "CUDA tensor" in str(e), str(e)
    else:
        raise AssertionError("host tensors were accepted")
    try:
        rasterize(*[t.cuda().double() for t in (means, quats, scales, opac, feats)], viewmat.cuda(), K.cuda(), 10, 10,
                  backend="cuda")
    except ValueError as e:
        assert "float32" in str(e), str(e)
    else:
        raise AssertionError("float64 was accepted by backend 'cuda'")
    return "host tensors and float64 refused"


def check_garden_stagewise(kern: Kernels, cpu, channels):
    """Garden at a quarter of the resolution: compositing of the reference projection against the torch
    reference (fwd, bwd), and end to end against the CPU kernel (projection ulps may flip a decision)."""
    import torch

    from genls_cli.ops import kernels, torch_backend

    scene, viewmat, K, width, height = garden_scene(0.25, channels)
    means, quats, scales, opac, feats = scene
    dev = kern.device
    on = lambda t: t.detach().clone().contiguous().to(dev)  # noqa: E731
    ref = torch_backend.project(means, quats, scales, opac, viewmat, K, width, height)
    rad = kern.mod.project_forward(*map(on, scene[:4]), on(viewmat), on(K), width, height, False)[3].cpu()
    same = (rad == ref.radii).all(1).float().mean().item()
    assert same > 0.9999, f"radii agree for only {same:.5f}"
    inputs = [t.detach().clone() for t in (ref.means2d, ref.conics, ref.opacities, feats)]
    a = [t.clone().requires_grad_(True) for t in inputs]
    b = [on(t).requires_grad_(True) for t in inputs]
    img_t, alpha_t = torch_backend.rasterize_pixels(*a, None, ref.radii, ref.depths.detach(), width, height)
    img_m, alpha_m = kernels.rasterize_pixels(kern.mod, *b, None, on(ref.radii), on(ref.depths), width, height)
    d = max((img_t - img_m.detach().cpu()).abs().max().item(), (alpha_t - alpha_m.detach().cpu()).abs().max().item())
    assert d < 1e-5, f"stage-wise image differs from the torch reference by {d:.2e}"
    w = torch.rand(img_t.shape, generator=torch.Generator().manual_seed(3))
    (img_t * w).sum().backward()
    (img_m * w.to(dev)).sum().backward()
    worst = assert_grads([t.grad for t in a], [t.grad.cpu() for t in b], ["v_means2d", "v_conics", "v_opac", "v_features"])
    r_cpu = render_and_grads(cpu_render, scene, viewmat, K, width, height, "cpu")
    r_mod = render_and_grads(kern_render(kern), scene, viewmat, K, width, height, dev)
    diff = (r_cpu[0] - r_mod[0]).abs()
    frac = (diff < 1e-5).float().mean().item()
    assert frac > 0.999 and diff.max().item() < 0.05, f"end to end: {frac:.5f} of pixels within 1e-5, max {diff.max():.2e}"
    rels = [((x - y).norm() / x.norm()).item() for x, y in zip(r_cpu[3], r_mod[3])]
    assert max(rels) < 1e-3, f"end-to-end gradients differ from the CPU kernel's: {rels}"
    return f"{width}x{height} radii {same:.5f}; stage img {d:.0e} grads {worst:.0e}; e2e vs cpu {frac:.5f} px, grads {max(rels):.0e}"


# ---------------------------------------------------------------------------- benchmark

def time_ms(fn, cuda: bool, warmup: int, reps: int, budget_s: float) -> tuple[float, int]:
    import torch

    for _ in range(warmup):
        fn()
    if cuda:
        torch.cuda.synchronize()
    times, start = [], time.perf_counter()
    for _ in range(reps):
        if cuda:
            e0, e1 = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            e0.record()
            fn()
            e1.record()
            e1.synchronize()
            times.append(e0.elapsed_time(e1))
        else:
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
        if time.perf_counter() - start > budget_s:
            break
    return statistics.median(times), len(times)


def bench_one(backend: str, device: str, channels: int, scale: float, reps: int):
    import torch

    from genls_cli.ops import rasterize

    scene, viewmat, K, width, height = garden_scene(scale, channels)
    ins = [t.to(device).requires_grad_(True) for t in scene]
    viewmat, K = viewmat.to(device), K.to(device)
    w = torch.rand(height, width, channels, generator=torch.Generator().manual_seed(1)).to(device)
    cuda = device == "cuda"

    def fwd():
        return rasterize(*ins, viewmat, K, width, height, backend=backend)

    def fwd_bwd():
        for t in ins:
            t.grad = None
        out = fwd()
        (out.image * w).sum().backward()

    slow = backend != "cuda"
    row = {"backend": backend, "device": device, "channels": channels, "width": width, "height": height,
           "gaussians": scene[0].shape[0]}
    t0 = time.perf_counter()
    first = fwd()  # also the warm-up of the first call (kernel load, allocator)
    first_s = time.perf_counter() - t0
    row["visible"] = int((first.radii[:, 0] > 0).sum())
    image = first.image.detach().cpu()
    del first
    budget = 8.0 if slow else 5.0
    warm = 0 if (slow and first_s > 2) else (1 if slow else 3)  # a slow backend is warm after one call
    n = max(3, reps // 4) if slow else reps
    row["fwd_ms"], row["fwd_reps"] = time_ms(fwd, cuda, warm, n, budget)
    row["fwd_bwd_ms"], row["fwd_bwd_reps"] = time_ms(fwd_bwd, cuda, min(warm, 1), n, budget)
    row["peak_mb"] = None
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        fwd_bwd()
        torch.cuda.synchronize()
        row["peak_mb"] = round((torch.cuda.max_memory_allocated() - base) / 2 ** 20, 1)
    return row, image


def run_bench(report: Report, backends: list[tuple[str, str]], scale: float, reps: int, results: list):
    import torch

    for channels in (3, 48):
        images = {}
        for backend, device in backends:
            name = f"bench {backend}({device}) garden C={channels}"

            def one():
                row, image = bench_one(backend, device, channels, scale, reps)
                results.append(row)
                images[backend] = image
                return (f"{row['width']}x{row['height']} fwd {row['fwd_ms']:.2f} ms, fwd+bwd {row['fwd_bwd_ms']:.2f} ms"
                        + (f", peak {row['peak_mb']} MB" if row["peak_mb"] is not None else ""))

            report.check(name, one)
            if device == "cuda":
                torch.cuda.empty_cache()
        if "cuda" in images and "torch" in images:
            def agree():
                diff = (images["cuda"] - images["torch"]).abs()
                frac = (diff < 1e-5).float().mean().item()
                assert frac > 0.999 and diff.max().item() < 0.05, f"{frac:.5f} of pixels within 1e-5, max {diff.max():.2e}"
                return f"{frac:.6f} of pixels within 1e-5 of the torch reference, max {diff.max():.1e}"

            report.check(f"garden full-size cuda vs torch image C={channels}", agree)


def print_table(rows: list[dict]) -> None:
    if not rows:
        return
    log()
    log(f"{'backend':<14}{'C':>4}{'size':>10}{'fwd ms':>11}{'fwd+bwd ms':>13}{'peak MB':>10}{'x cuda fwd':>12}{'x cuda f+b':>12}")
    for r in rows:
        base = next((b for b in rows if b["backend"] == "cuda" and b["channels"] == r["channels"]), None)
        ratio = lambda k: f"{r[k] / base[k]:.1f}" if base else "-"  # noqa: E731
        peak = "-" if r["peak_mb"] is None else f"{r['peak_mb']:.0f}"
        log(f"{r['backend'] + '(' + r['device'] + ')':<14}{r['channels']:>4}{str(r['width']) + 'x' + str(r['height']):>10}"
            f"{r['fwd_ms']:>11.2f}{r['fwd_bwd_ms']:>13.2f}{peak:>10}{ratio('fwd_ms'):>12}{ratio('fwd_bwd_ms'):>12}")
    log()


# ---------------------------------------------------------------------------- main

def start_cpu_build() -> subprocess.Popen:
    """Build the CPU kernel in a second process while this one builds the CUDA kernel (both cached)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(PACKAGE_PARENT) + os.pathsep + env.get("PYTHONPATH", "")
    code = "from genls_cli.ops.build import load_cpu_kernels; load_cpu_kernels(required=True)"
    return subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m genls_cli.ops.selftest", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="write the results as JSON here")
    ap.add_argument("--skip-bench", action="store_true", help="checks only")
    ap.add_argument("--reps", type=int, default=20, help="timed repetitions of the cuda benchmark (default 20)")
    ap.add_argument("--bench-scale", type=float, default=None,
                    help="benchmark image scale (default 1 = 648x420 with a GPU, 0.25 without)")
    ap.add_argument("--emulated", action="store_true",
                    help="without a GPU: run the CUDA checks on tests/cuda_emu's host build of the CUDA sources "
                         "(for developing this script; slow, no benchmark)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()

    import torch

    gpu = torch.cuda.is_available()
    if gpu and "TORCH_CUDA_ARCH_LIST" not in os.environ:
        os.environ["TORCH_CUDA_ARCH_LIST"] = "%d.%d" % torch.cuda.get_device_capability()
    torch.backends.cuda.matmul.allow_tf32 = False  # the torch reference on the GPU stays float32
    env = {"python": platform.python_version(), "torch": torch.__version__, "torch_cuda": torch.version.cuda,
           "host": platform.node(), "cpus": os.cpu_count(), "gpu": torch.cuda.get_device_name() if gpu else None,
           "capability": "%d.%d" % torch.cuda.get_device_capability() if gpu else None,
           "arch_list": os.environ.get("TORCH_CUDA_ARCH_LIST")}
    log(f"genls CUDA self-test: torch {env['torch']} (CUDA {env['torch_cuda']}), {env['cpus']} CPUs, "
        f"GPU: {env['gpu'] or 'none'}" + (f" (sm {env['capability']}, TORCH_CUDA_ARCH_LIST={env['arch_list']})" if gpu else ""))
    report = Report()
    builds: dict[str, float | None] = {}
    from genls_cli.ops import build

    cpu_proc = start_cpu_build()
    log("building the CUDA kernel (and the CPU kernel in parallel) ...")
    cuda_mod = None
    if torch.version.cuda is None or not build.nvcc_available():
        def no_toolkit():
            raise Skip("needs nvcc and a CUDA build of torch")

        report.check("build cuda", no_toolkit)
    else:
        def build_cuda():
            nonlocal cuda_mod
            t0 = time.perf_counter()
            cuda_mod = build.load_cuda_kernels(required=True)
            builds["cuda_s"] = round(time.perf_counter() - t0, 1)
            missing = [f for f in FUNCTIONS if not callable(getattr(cuda_mod, f, None))]
            assert not missing, f"missing functions {missing}"
            return f"{builds['cuda_s']} s (0 when cached), {build.cache_root()}"

        report.check("build cuda", build_cuda)
    cpu = None

    def build_cpu():
        nonlocal cpu
        t0 = time.perf_counter()
        out, _ = cpu_proc.communicate(timeout=900)
        assert cpu_proc.returncode == 0, "the CPU build failed: " + out.strip()[-500:]
        cpu = build.load_cpu_kernels(required=True)
        builds["cpu_wait_s"] = round(time.perf_counter() - t0, 1)
        return f"ready {builds['cpu_wait_s']} s after the CUDA build"

    report.check("build cpu", build_cpu)

    kern = None
    if gpu and cuda_mod is not None:
        kern = Kernels(cuda_mod, "cuda", False)
    elif args.emulated:
        import importlib.util

        spec = importlib.util.spec_from_file_location("genls_cuda_emu_build",
                                                      PACKAGE_PARENT / "tests" / "cuda_emu" / "build_emu.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        if report.check("build emulated cuda (host)", lambda: str(module.load_emulated_cuda().__file__)):
            kern = Kernels(module.load_emulated_cuda(), "cpu", True)
    if kern is None:
        why = "no GPU visible (torch.cuda.is_available() is False)" if not gpu else "the CUDA kernel did not build"
        log(f"SKIP cuda checks: {why}")
        report.checks.append({"name": "cuda checks", "status": "SKIP", "detail": why, "seconds": 0})

    if cpu is not None:
        log("checks ...")
        if kern is not None:
            for channels in (1, 3, 16, 19, 48, 70):
                for size in ((67, 45), (17, 9)):
                    for with_bg in (True, False):
                        if kern.emulated and not with_bg:
                            continue  # keep the host emulation short
                        viewmat, K = camera(*size)
                        scene = random_scene(channels=channels, seed=channels)
                        bg = torch.linspace(0.1, 0.9, channels) if with_bg else None
                        tag = f"C={channels} {size[0]}x{size[1]} {'bg' if with_bg else 'no bg'}"
                        report.check(f"stagewise {tag}", check_stagewise, kern, cpu, scene, viewmat, K, *size, bg)
                        report.check(f"end-to-end {tag}", check_end_to_end, kern, scene, viewmat, K, *size, bg)
            for aa in (False, True):
                viewmat, K = camera(48, 40)
                report.check(f"end-to-end antialias={aa} C=4 48x40", check_end_to_end, kern,
                             random_scene(n=120, channels=4, seed=7), viewmat, K, 48, 40, None, aa)
            report.check("hand-computed pixels", check_hand_pixels, kern)
            report.check("empty view, zero Gaussians", check_empty, kern)
            report.check("bad inputs", check_bad_inputs, kern)
            if not kern.emulated:
                for channels in (3, 48):
                    report.check(f"garden stagewise C={channels}", check_garden_stagewise, kern, cpu, channels)
        else:  # the CPU part: the CPU kernel against the torch reference
            for channels, size in ((3, (67, 45)), (48, (17, 9))):
                viewmat, K = camera(*size)
                scene = random_scene(channels=channels, seed=channels)
                bg = torch.linspace(0.1, 0.9, channels)

                def cpu_vs_torch(scene=scene, viewmat=viewmat, K=K, size=size, bg=bg):
                    ref = render_and_grads(torch_render, scene, viewmat, K, *size, "cpu", bg)
                    got = render_and_grads(cpu_render, scene, viewmat, K, *size, "cpu", bg)
                    d = (ref[0] - got[0]).abs().max().item()
                    assert d < 1e-5, f"image differs by {d:.2e}"
                    worst = assert_grads(ref[3], got[3], ["means", "quats", "scales", "opacities", "features", "bg"])
                    return f"img {d:.0e}, grads {worst:.0e}"

                report.check(f"cpu vs torch end-to-end C={channels} {size[0]}x{size[1]}", cpu_vs_torch)

    results: list[dict] = []
    if not args.skip_bench:
        if args.emulated and not gpu:
            log("SKIP benchmark: --emulated runs no benchmark")
        else:
            scale = args.bench_scale if args.bench_scale is not None else (1.0 if gpu else 0.25)
            backends = ([("cuda", "cuda")] if kern is not None and not kern.emulated else [])
            backends += [("cpu", "cpu")] if cpu is not None else []
            backends += [("torch", "cuda" if gpu else "cpu")]
            log(f"benchmark: garden at scale {scale}, backends {', '.join(b for b, _ in backends)} ...")
            try:
                garden_path()
                run_bench(report, backends, scale, args.reps, results)
            except Skip as e:
                report.checks.append({"name": "benchmark", "status": "SKIP", "detail": str(e), "seconds": 0})
                log(f"SKIP benchmark: {e}")
            print_table(results)

    failed = report.failed()
    counts = {s: sum(c["status"] == s for c in report.checks) for s in ("PASS", "FAIL", "SKIP")}
    total_s = round(time.perf_counter() - t_start, 1)
    log(f"{counts['PASS']} passed, {counts['FAIL']} failed, {counts['SKIP']} skipped in {total_s} s")
    for c in failed:
        log(f"FAILED: {c['name']}: {c['detail']}")
    if args.json:
        doc = {"env": env, "builds": builds, "checks": report.checks, "bench": results, "summary": counts,
               "seconds": total_s, "ok": not failed}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.json.with_name(args.json.name + ".tmp")
        tmp.write_text(json.dumps(doc, indent=2))
        tmp.replace(args.json)
        log(f"wrote {args.json}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
