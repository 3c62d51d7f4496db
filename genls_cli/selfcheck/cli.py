"""Self-check of genls's rasterizer kernels, with a side-by-side benchmark against gsplat.

    python -m genls_cli.selfcheck [--json OUT] [--skip-bench] [--no-gsplat] [size flags]

On a CUDA machine: builds the CUDA kernel (and the CPU kernel beside it, and gsplat's extension in
a third process when gsplat is installed: pip install genls[gpu-compare]); checks the CUDA kernel
against the CPU kernel stage by stage and against the torch reference end to end with gradients
(channel counts 1..70, edge tiles, background, antialiasing, hand-computed pixels, empty views,
bad inputs, the garden scene at 3, 16 and 48 channels); then times forward and forward+backward
beside gsplat on the same inputs: the garden-like scene (111,785 Gaussians, 648x420) at 3, 16 and
48 channels and 1M random Gaussians at 1920x1080 at 3 and 48 channels, with peak GPU memory, the
time ratio and the largest image difference.

Without CUDA it runs the CPU part (the CPU kernel against the torch reference, gsplat's pure-torch
projection against genls's when gsplat is installed, and CPU timings at reduced sizes) and says
that the GPU part was skipped and why. The scenes are generated from seeds (--garden-npz PATH
uses gsplat's own garden asset instead). Check lines go to stderr, the table to stdout, everything
as JSON with --json; the exit status is 1 when a check failed.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from genls_cli.errors import GenlsError
from genls_cli.ops import build
from genls_cli.selfcheck import bench, checks, gsplat_compare
from genls_cli.selfcheck.table import Report, log
from genls_cli.selfcheck.workloads import GARDEN_POINTS, garden_like, garden_npz, random_gaussians, random_scene
from genls_cli.selfcheck.workloads import test_camera as camera

CHECK_CHANNELS = (1, 3, 16, 19, 48, 70)  # every register path of the kernels and the generic one
CHECK_SIZES = ((67, 45), (17, 9))  # partial edge tiles


@dataclass
class Run:
    """What the steps share: the options, the report, and what earlier steps produced."""

    args: argparse.Namespace
    report: Report = field(default_factory=Report)
    env: dict = field(default_factory=dict)
    builds: dict = field(default_factory=dict)
    gpu: bool = False
    gpu_skip: str | None = None  # why the GPU part does not run
    cuda_mod: object = None
    cpu_mod: object = None
    gsplat_proc: subprocess.Popen | None = None
    gsplat_t0: float = 0.0
    gsplat_skip: str | None = None  # why gsplat is not compared
    bench_rows: list = field(default_factory=list)


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m genls_cli.selfcheck", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="write the results as JSON here")
    ap.add_argument("--skip-bench", action="store_true", help="checks only, no timings")
    ap.add_argument("--no-gsplat", action="store_true", help="do not build or compare gsplat even if installed")
    ap.add_argument(
        "--reps", type=int, default=None, help="timed runs per measurement (default 10 on a GPU, 3 on the CPU)"
    )
    ap.add_argument(
        "--budget", type=float, default=None, help="seconds at most per measurement (default 5 GPU, 20 CPU)"
    )
    ap.add_argument("--garden-channels", default="3,16,48", help="channel counts of the garden rows (default 3,16,48)")
    ap.add_argument(
        "--garden-scale",
        type=float,
        default=None,
        help="garden image scale (default 1 = 648x420 on a GPU, 0.25 on the CPU)",
    )
    ap.add_argument("--garden-points", type=int, default=GARDEN_POINTS, help="points of the generated garden")
    ap.add_argument(
        "--garden-npz",
        type=Path,
        help="gsplat's garden asset (.npz: means3d, viewmats, Ks, width, height): its points, not generated ones",
    )
    ap.add_argument("--random-channels", default="3,48", help="channel counts of the random rows (default 3,48)")
    ap.add_argument("--random-gaussians", type=int, default=None, help="default 1,000,000 on a GPU, 20,000 on the CPU")
    ap.add_argument("--random-size", default=None, help="WxH of the random rows (default 1920x1080 GPU, 320x180 CPU)")
    ap.add_argument(
        "--gsplat-build-timeout",
        type=float,
        default=420.0,
        help="seconds to wait for gsplat's first compile (default 420)",
    )
    args = ap.parse_args(argv)
    try:
        args.garden_channels = [int(c) for c in args.garden_channels.split(",") if c]
        args.random_channels = [int(c) for c in args.random_channels.split(",") if c]
        if args.random_size is not None:
            w, h = args.random_size.lower().split("x")
            args.random_size = (int(w), int(h))
    except ValueError:
        ap.error("--garden-channels/--random-channels take comma-separated integers, --random-size WxH")
    if args.garden_npz is not None and not args.garden_npz.is_file():
        ap.error(f"--garden-npz {args.garden_npz}: no such file")
    return args


def environment(run: Run) -> None:
    """Versions and the device; TORCH_CUDA_ARCH_LIST set to the GPU's capability when unset (one
    architecture compiles fastest)."""
    run.gpu = torch.cuda.is_available()
    if run.gpu and "TORCH_CUDA_ARCH_LIST" not in os.environ:
        os.environ["TORCH_CUDA_ARCH_LIST"] = "{}.{}".format(*torch.cuda.get_device_capability())
    torch.backends.cuda.matmul.allow_tf32 = False  # the torch reference on the GPU stays float32
    run.env = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "host": platform.node(),
        "cpus": os.cpu_count(),
        "gpu": torch.cuda.get_device_name() if run.gpu else None,
        "capability": "{}.{}".format(*torch.cuda.get_device_capability()) if run.gpu else None,
        "arch_list": os.environ.get("TORCH_CUDA_ARCH_LIST"),
        "gsplat": gsplat_compare.gsplat_version(),
    }
    if not run.gpu:
        run.gpu_skip = "no CUDA device (torch.cuda.is_available() is False)"
    elif torch.version.cuda is None or not build.nvcc_available():
        run.gpu_skip = "needs nvcc and a CUDA build of torch"
    log(
        f"genls self-check: torch {run.env['torch']} (CUDA {run.env['torch_cuda']}), {run.env['cpus']} CPUs, "
        f"GPU: {run.env['gpu'] or 'none'}, gsplat: {run.env['gsplat'] or 'not installed'}"
    )


def start_gsplat_build(run: Run) -> None:
    """gsplat compiles on first use (minutes): start that now, beside genls's build and checks."""
    if run.args.no_gsplat:
        run.gsplat_skip = "--no-gsplat"
    elif run.env["gsplat"] is None:
        run.gsplat_skip = gsplat_compare.INSTALL_HINT
    elif run.gpu_skip:
        run.gsplat_skip = f"GPU part skipped: {run.gpu_skip}"
    if run.gsplat_skip:
        return
    cache = os.environ.setdefault("TORCH_EXTENSIONS_DIR", str(build.cache_root().parent / "torch_extensions"))
    log(f"building gsplat's CUDA extension in the background ({cache}) ...")
    run.gsplat_t0 = time.perf_counter()
    run.gsplat_proc = gsplat_compare.start_build(os.environ.get("TORCH_CUDA_ARCH_LIST"), cache)


def _start_cpu_build() -> subprocess.Popen:
    """Build the CPU kernel in a second process (with this process's import path) while this one
    builds the CUDA kernel; both are cached."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    code = "from genls_cli.ops.build import load_cpu_kernels; load_cpu_kernels(required=True)"
    return subprocess.Popen(
        [sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def build_kernels(run: Run) -> None:
    """The CUDA kernel (when the GPU part runs) and the CPU kernel, built in parallel."""
    cpu_proc = _start_cpu_build()
    if run.gpu_skip:
        run.report.add("build cuda", "SKIP", run.gpu_skip)
    else:
        log("building the CUDA kernel (and the CPU kernel in parallel) ...")

        def build_cuda():
            t0 = time.perf_counter()
            run.cuda_mod = build.load_cuda_kernels(required=True)
            run.builds["cuda_s"] = round(time.perf_counter() - t0, 1)
            checks.Kernels(run.cuda_mod, "cuda", True)  # has every function
            return f"{run.builds['cuda_s']} s (0 when cached), {build.cache_root()}"

        run.report.check("build cuda", build_cuda)

    def build_cpu():
        t0 = time.perf_counter()
        out, _ = cpu_proc.communicate(timeout=900)
        assert cpu_proc.returncode == 0, "the CPU build failed: " + out.strip()[-500:]
        run.cpu_mod = build.load_cpu_kernels(required=True)
        run.builds["cpu_wait_s"] = round(time.perf_counter() - t0, 1)
        return f"ready {run.builds['cpu_wait_s']} s after the CUDA build"

    run.report.check("build cpu", build_cpu)


def check_cuda(run: Run) -> None:
    """The CUDA kernel against the CPU kernel and the torch reference (see genls_cli.selfcheck.checks)."""
    if run.cuda_mod is None or run.cpu_mod is None:
        why = run.gpu_skip or "the CUDA or the CPU kernel did not build"
        run.report.add("cuda checks", "SKIP", why)
        return
    run_cuda_checks(
        run.report,
        checks.Kernels(run.cuda_mod, "cuda", True),
        run.cpu_mod,
        garden_channels=run.args.garden_channels,
        garden=lambda c: garden_scene(run.args, c, 0.25),
    )


def run_cuda_checks(
    report: Report,
    kern: checks.Kernels,
    cpu,
    channels=CHECK_CHANNELS,
    sizes=CHECK_SIZES,
    backgrounds=(True, False),
    garden_channels=(),
    garden=None,
) -> None:
    """Every agreement check of ``kern`` (the test suite runs this on its host build of the CUDA
    sources, with fewer cases)."""
    for c in channels:
        for size in sizes:
            for with_bg in backgrounds:
                viewmat, K = camera(*size)
                scene = random_scene(channels=c, seed=c)
                bg = torch.linspace(0.1, 0.9, c) if with_bg else None
                tag = f"C={c} {size[0]}x{size[1]} {'bg' if with_bg else 'no bg'}"
                report.check(f"stagewise {tag}", checks.check_stagewise, kern, cpu, scene, viewmat, K, *size, bg)
                report.check(f"end-to-end {tag}", checks.check_end_to_end, kern, scene, viewmat, K, *size, bg)
    for aa in (False, True):
        viewmat, K = camera(48, 40)
        report.check(
            f"end-to-end antialias={aa} C=4 48x40",
            checks.check_end_to_end,
            kern,
            random_scene(n=120, channels=4, seed=7),
            viewmat,
            K,
            48,
            40,
            None,
            aa,
        )
    report.check("hand-computed pixels", checks.check_hand_pixels, kern)
    report.check("empty view, zero Gaussians", checks.check_empty, kern)
    report.check("bad inputs", checks.check_bad_inputs, kern)
    for c in garden_channels:
        report.check(f"garden stagewise C={c}", lambda c=c: checks.check_scene_stagewise(kern, *garden(c)))


def check_cpu(run: Run) -> None:
    """The part that needs no GPU: the CPU kernel against the torch reference, and gsplat's
    pure-torch projection against genls's."""
    if run.cpu_mod is not None:
        for c, size in ((3, (67, 45)), (48, (17, 9))):
            viewmat, K = camera(*size)
            run.report.check(
                f"cpu vs torch end-to-end C={c} {size[0]}x{size[1]}",
                checks.check_cpu_vs_torch,
                random_scene(channels=c, seed=c),
                viewmat,
                K,
                *size,
                torch.linspace(0.1, 0.9, c),
            )
    else:
        run.report.add("cpu vs torch", "SKIP", "the CPU kernel did not build")
    if run.env["gsplat"] is None:
        run.report.add("gsplat torch projection", "SKIP", gsplat_compare.INSTALL_HINT)
        return
    viewmat, K = camera(67, 45)
    run.report.check(
        "gsplat torch projection, random C=3 67x45",
        checks.check_gsplat_projection,
        random_scene(n=500, seed=3),
        viewmat,
        K,
        67,
        45,
    )
    run.report.check(
        "gsplat torch projection, garden 1/4", lambda: checks.check_gsplat_projection(*garden_scene(run.args, 3, 0.25))
    )


def garden_scene(args, channels: int, scale: float):
    if args.garden_npz is not None:
        return garden_npz(args.garden_npz, channels, scale)
    return garden_like(channels, scale, n=args.garden_points)


def wait_for_gsplat(run: Run) -> None:
    if run.gsplat_proc is None:
        return
    left = run.args.gsplat_build_timeout - (time.perf_counter() - run.gsplat_t0)
    log(f"waiting for gsplat's build (at most {max(left, 0):.0f} s more) ...")
    t0 = time.perf_counter()
    try:
        out, _ = run.gsplat_proc.communicate(timeout=max(left, 1.0))
    except subprocess.TimeoutExpired:
        run.gsplat_proc.kill()
        run.gsplat_proc.communicate()
        run.gsplat_skip = (
            f"gsplat's build did not finish in {run.args.gsplat_build_timeout:.0f} s (--gsplat-build-timeout)"
        )
    else:
        if run.gsplat_proc.returncode != 0:
            run.gsplat_skip = "gsplat's build failed: " + out.strip()[-300:]
    run.builds["gsplat_s"] = round(time.perf_counter() - run.gsplat_t0, 1)
    run.builds["gsplat_wait_s"] = round(time.perf_counter() - t0, 1)
    run.report.add(
        "build gsplat",
        "SKIP" if run.gsplat_skip else "PASS",
        run.gsplat_skip
        or f"{run.builds['gsplat_s']} s after start (0 when cached), {run.builds['gsplat_wait_s']} s of it waited for",
    )


def benchmark(run: Run) -> None:
    """genls beside gsplat on the GPU (or beside the torch reference on the CPU), row by row."""
    a = run.args
    on_gpu = run.cuda_mod is not None
    if a.skip_bench:
        return
    if not on_gpu and run.cpu_mod is None:
        run.report.add("benchmark", "SKIP", "no kernel built")
        return
    reps = a.reps or (10 if on_gpu else 3)
    budget = a.budget or (5.0 if on_gpu else 20.0)
    scale = a.garden_scale if a.garden_scale is not None else (1.0 if on_gpu else 0.25)
    n_random = a.random_gaussians or (1_000_000 if on_gpu else 20_000)
    size = a.random_size or ((1920, 1080) if on_gpu else (320, 180))
    cases = [bench.Case("garden", c, lambda c=c: garden_scene(a, c, scale)) for c in a.garden_channels]
    cases += [bench.Case("random", c, lambda c=c: random_gaussians(n_random, c, *size)) for c in a.random_channels]
    if on_gpu:
        wait_for_gsplat(run)
        genls = bench.genls_impl("cuda", "cuda")
        baseline = None if run.gsplat_skip else bench.gsplat_impl(run.env["gsplat"])
        # gsplat's alpha cap 0.999 (genls 0.99) and fast-math exp move a few pixels by ~1e-3 (genls's
        # torch reference with the cap at 0.999 differs from itself at 0.99 by at most 1.4e-3 on the
        # random scene): 1e-2 separates those from a convention error, which moves whole regions
        skip, tol = run.gsplat_skip, 1e-2
    else:
        genls = bench.genls_impl("cpu", "cpu")
        baseline, skip, tol = bench.genls_impl("torch", "cpu"), None, 1e-5
        run.report.add("gsplat comparison", "SKIP", run.gsplat_skip)
    log(
        f"benchmark: {genls.name} beside {baseline.name if baseline else 'nothing (' + skip + ')'}, "
        f"{reps} runs each ..."
    )
    for case in cases:

        def one(case=case):
            row = bench.run_case(case, genls, baseline, skip, reps, budget, tol)
            run.bench_rows.append(row)
            g = row["genls"]
            detail = f"{row['size']} {g['impl']} fwd {g['fwd_ms']:.2f} ms, fwd+bwd {g['fwd_bwd_ms']:.2f} ms"
            if "ratio_fwd" in row:
                detail += (
                    f"; x{row['ratio_fwd']:.3g} / x{row['ratio_fwd_bwd']:.3g} of {row['baseline']['impl']}, "
                    f"max|d| {row['agreement']['image_max_abs_diff']:.1e}"
                )
            return detail

        if run.report.check(f"bench {case.name} C={case.channels}", one) and "agreement" in run.bench_rows[-1]:
            run.report.check(f"image agreement {case.name} C={case.channels}", _agrees, run.bench_rows[-1])


def _agrees(row: dict) -> str:
    a = row["agreement"]
    detail = (
        f"{a['pixels_within_tolerance']:.6f} of pixels within {a['tolerance']:g} of {row['baseline']['impl']}, "
        f"max |d| {a['image_max_abs_diff']:.1e} (alpha {a['alpha_max_abs_diff']:.1e})"
    )
    assert a["agree"], detail
    return detail


def finish(run: Run, t_start: float) -> int:
    """The table on stdout, the summary, the JSON; the exit status."""
    import json

    from genls_cli.formats.atomic import write_text_atomic

    if run.bench_rows:
        print(bench.table(run.bench_rows), flush=True)
        print(
            "ratio = genls time / baseline time (below 1: genls is faster); max|d| = largest image difference",
            flush=True,
        )
    counts = run.report.counts()
    total_s = round(time.perf_counter() - t_start, 1)
    log(
        f"{counts['PASS']} passed, {counts['FAIL']} failed, {counts['SKIP']} skipped in {total_s} s"
        + (f"; GPU part skipped: {run.gpu_skip}" if run.gpu_skip else "")
    )
    for c in run.report.failed():
        log(f"FAILED: {c['name']}: {c['detail']}")
    if run.args.json:
        doc = {
            "env": run.env,
            "builds": run.builds,
            "gpu_part": "skipped: " + run.gpu_skip if run.gpu_skip else "ran",
            "gsplat": "skipped: " + run.gsplat_skip if run.gsplat_skip else "compared",
            "checks": run.report.checks,
            "bench": run.bench_rows,
            "summary": counts,
            "seconds": total_s,
            "ok": not run.report.failed(),
        }
        write_text_atomic(run.args.json, json.dumps(doc, indent=2) + "\n")
        log(f"wrote {run.args.json}")
    return 1 if run.report.failed() else 0


def main(argv=None) -> int:
    t_start = time.perf_counter()
    run = Run(parse_args(argv))
    try:
        if run.args.json:
            from genls_cli.formats.atomic import check_writable

            check_writable(run.args.json)
    except GenlsError as e:
        print(f"genls: error: {e}", file=sys.stderr)
        return 2
    environment(run)
    start_gsplat_build(run)
    build_kernels(run)
    check_cuda(run)
    check_cpu(run)
    benchmark(run)
    if run.gsplat_proc is not None and run.gsplat_proc.poll() is None:  # --skip-bench: do not leave it behind
        run.gsplat_proc.kill()
        run.gsplat_proc.communicate()
    return finish(run, t_start)
