"""The garden benchmark of the op layer, as gsplat profiles its rasterizer.

tests/data/test_garden.npz cropped to [-2, 2]^3 (111,785 points), scales uniform in [1e-4, 0.02],
quaternions normalised standard normals, opacities uniform in [0, 1] (seed 0), camera 0 at
648x420; channels 3 and 48. For each backend: forward ms, forward+backward ms (median of
--repeats), peak memory of a process that only does that (ru_maxrss), and the speed-up of the
CPU kernel over the torch reference measured in the same run; then where the CPU kernel's time
goes (projection, tile sorting, compositing, backward). Writes the figures to JSON.

    python benchmarks/bench_rasterize.py [--threads 2] [--json benchmarks/results/bench_rasterize.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


GARDEN = ROOT / "tests" / "data" / "test_garden.npz"


def garden(channels: int):
    from genls_cli.selfcheck.workloads import garden_npz

    scene, viewmat, K, w, h = garden_npz(GARDEN, channels=channels)
    return tuple(scene), viewmat, K, w, h


def time_backend(backend: str, channels: int, repeats: int) -> dict:
    """Runs in its own process so that ru_maxrss is this backend's peak."""
    from genls_cli.ops import rasterize

    scene, viewmat, K, w, h = garden(channels)
    fwd, total = [], []
    for _ in range(repeats + 1):  # the first run is a warm-up (kernel load, allocator)
        ins = [t.clone().requires_grad_(True) for t in scene]
        t0 = time.perf_counter()
        out = rasterize(*ins, viewmat, K, w, h, backend=backend)
        t1 = time.perf_counter()
        out.image.sum().backward()
        t2 = time.perf_counter()
        fwd.append(1000 * (t1 - t0))
        total.append(1000 * (t2 - t0))
    fwd, total = fwd[1:], total[1:]
    return {
        "backend": backend,
        "channels": channels,
        "forward_ms": statistics.median(fwd),
        "forward_backward_ms": statistics.median(total),
        "runs": repeats,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "visible": int((out.radii[:, 0] > 0).sum()),
    }


def cpu_stages(channels: int, repeats: int) -> dict:
    import torch

    from genls_cli.ops.build import load_cpu_kernels

    mod = load_cpu_kernels(required=True)
    (means, quats, scales, opac, feats), viewmat, K, w, h = garden(channels)
    bg = feats.new_zeros(0)

    def best(fn):
        times = []
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            r = fn()
            times.append(1000 * (time.perf_counter() - t0))
        return r, statistics.median(times[1:])

    (m2, con, dep, rad, op), t_proj = best(
        lambda: mod.project_forward(means, quats, scales, opac, viewmat, K, w, h, False)
    )
    (toff, gids, slot, goff), t_bin = best(lambda: mod.bin_tiles(m2, rad, dep, w, h))
    (img, tf, last), t_fwd = best(lambda: mod.rasterize_forward(m2, con, op, feats, bg, rad, toff, gids, w, h))
    v_img = torch.ones_like(img)
    v_alpha = torch.zeros(h, w)
    (vm2, vcon, vop, vf), t_bwd = best(
        lambda: mod.rasterize_backward(
            m2, con, op, feats, bg, rad, toff, gids, slot, goff, tf, last, v_img, v_alpha, w, h
        )
    )
    _, t_pbwd = best(
        lambda: mod.project_backward(
            means, quats, scales, opac, viewmat, K, w, h, False, rad, vm2, vcon, torch.zeros_like(dep), vop
        )
    )
    return {
        "channels": channels,
        "keys": int(gids.numel()),
        "project_ms": t_proj,
        "bin_sort_ms": t_bin,
        "composite_forward_ms": t_fwd,
        "composite_backward_ms": t_bwd,
        "project_backward_ms": t_pbwd,
    }


def run_child(args: list[str], threads: int) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--torch-repeats", type=int, default=1, help="the torch reference takes ~1 minute per run")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "bench_rasterize.json"))
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--stages", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        import torch

        torch.set_num_threads(a.threads)
        print(json.dumps(time_backend(a.child[0], int(a.child[1]), int(a.child[2]))))
        return
    if a.stages:
        import torch

        torch.set_num_threads(a.threads)
        print(json.dumps(cpu_stages(a.stages, a.repeats)))
        return

    rows, stages = [], []
    for channels in (3, 48):
        cpu = run_child(["--threads", str(a.threads), "--child", "cpu", str(channels), str(a.repeats)], a.threads)
        ref = run_child(
            ["--threads", str(a.threads), "--child", "torch", str(channels), str(a.torch_repeats)], a.threads
        )
        cpu["speedup_vs_torch_fwd"] = ref["forward_ms"] / cpu["forward_ms"]
        cpu["speedup_vs_torch_fwd_bwd"] = ref["forward_backward_ms"] / cpu["forward_backward_ms"]
        rows += [ref, cpu]
        stages.append(
            run_child(["--threads", str(a.threads), "--stages", str(channels), "--repeats", str(a.repeats)], a.threads)
        )
    print(f"garden, 111,785 Gaussians, 648x420, {a.threads} threads", file=sys.stderr)
    print(f"{'backend':8} {'C':>3} {'fwd ms':>9} {'fwd+bwd ms':>11} {'peak MB':>8} {'speed-up fwd / fwd+bwd':>24}")
    for r in rows:
        sp = (
            f"{r['speedup_vs_torch_fwd']:.0f}x / {r['speedup_vs_torch_fwd_bwd']:.0f}x"
            if "speedup_vs_torch_fwd" in r
            else "1x (reference)"
        )
        print(
            f"{r['backend']:8} {r['channels']:>3} {r['forward_ms']:>9.1f} {r['forward_backward_ms']:>11.1f} "
            f"{r['peak_rss_mb']:>8.0f} {sp:>24}"
        )
    print("\nCPU kernel stages (ms): project | bin+sort | composite fwd | composite bwd | project bwd")
    for s in stages:
        print(
            f"  C={s['channels']:>2}  {s['project_ms']:7.1f} | {s['bin_sort_ms']:8.1f}"
            f" | {s['composite_forward_ms']:13.1f} | {s['composite_backward_ms']:13.1f}"
            f" | {s['project_backward_ms']:11.1f}   ({s['keys']} tile keys)"
        )
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps({"threads": a.threads, "rows": rows, "cpu_stages": stages}, indent=2) + "\n")
    print(f"\nwrote {a.json}", file=sys.stderr)


if __name__ == "__main__":
    main()
