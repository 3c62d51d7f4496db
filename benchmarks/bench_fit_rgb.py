"""fit-rgb on the demo scene: test-view PSNR against CPU time (the acceptance of issue 4).

Generates `genls synth --preset demo --seed 0`, runs

    genls fit-rgb DEMO -o DEMO/scene.ply --iterations N --eval --test-every K --json

as a child process and reports the test-view PSNR/SSIM, the Gaussian count, wall time and the
child's CPU time (user + system, all threads), then writes JSON.

    python benchmarks/bench_fit_rgb.py [--iterations 2000] [--json benchmarks/results/bench_fit_rgb.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=2000)
    ap.add_argument("--test-every", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "bench_fit_rgb.json"))
    a = ap.parse_args()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    genls = [sys.executable, "-m", "genls_cli"]
    with tempfile.TemporaryDirectory() as tmp:
        scene = Path(tmp) / "demo"
        subprocess.run(
            genls + ["synth", str(scene), "--preset", "demo", "--seed", str(a.seed)],
            check=True,
            env=env,
            capture_output=True,
        )
        cmd = [
            "fit-rgb",
            str(scene),
            "-o",
            str(scene / "scene.ply"),
            "--iterations",
            str(a.iterations),
            "--eval",
            "--test-every",
            str(a.test_every),
            "--json",
        ]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run(genls + cmd, check=True, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    doc = json.loads(proc.stdout)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    result = {
        "command": "genls " + " ".join(cmd).replace(str(scene), "DEMO"),
        "iterations": a.iterations,
        "test_psnr": doc["test"]["psnr"],
        "test_ssim": doc["test"]["ssim"],
        "gaussians": doc["gaussians"],
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu, 1),
        "evaluations": doc.get("evaluations", []),
    }
    print(f"demo scene (160x120, 24 train / 4 test views), {a.iterations} iterations")
    for e in result["evaluations"]:
        print(f"  iteration {e['iteration']:>6}: test PSNR {e['psnr']:.2f} dB  SSIM {e['ssim']:.4f}")
    print(
        f"final: test PSNR {result['test_psnr']:.2f} dB, SSIM {result['test_ssim']:.4f}, "
        f"{result['gaussians']} Gaussians"
    )
    print(f"time: {result['wall_s']} s wall, {result['cpu_s']} s CPU (user+sys, all threads)")
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
