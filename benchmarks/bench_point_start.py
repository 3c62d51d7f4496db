"""fit-rgb's start on scenes without points (tracker issue 13): held-out PSNR by start, and the
cost of the nearest-neighbour initial scale.

``fit`` (the default) writes two synthetic captures, each as a COLMAP scene with its points and as
a Blender-style copy without points (transforms_train.json / transforms_test.json,
camera_angle_x, OpenGL camera-to-world ``transform_matrix``, ``file_path`` ./train/r_0 without
extension, PNG images), then fits each start for the same iterations and prints
scene | start used | points | start s (points, Gaussians and image cache: the trainer's set-up) |
train PSNR (all training views after the fit) | test PSNR:

* ``demo``: ``genls synth --preset demo --seed 0`` (160x120, 24 train / 4 test views);
* ``photo``: a capture of the demo layout with photo-like textures (fine multi-scale noise on
  every surface instead of the presets' soft patterns) and 48 views (42 train / 6 test).

Starts: the scene's points (COLMAP copy), and on the Blender copy: triangulated, random in the
cameras' shared region, and genls's earlier random start along the frusta.

``knn`` times :func:`genls_cli.fitting.init_points.knn_mean_sq_dist` on random clouds, each size in
a fresh child process, and reports its wall time and the child's peak RSS.

    python benchmarks/bench_point_start.py fit [--iterations 1000] [--threads 2]
    python benchmarks/bench_point_start.py knn [--points 100000 1000000]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


# ---------------------------------------------------------------------------- captures


def colmap_to_blender(colmap_dir: Path, out: Path) -> None:
    """Write the COLMAP scene ``colmap_dir`` (one centred PINHOLE camera with fx = fy) as a
    Blender-style scene without points, with the same train/test split (genls's every 8th view)."""
    import cv2

    from genls_cli.scenes import load_scene

    scene = load_scene(colmap_dir)
    train, test = scene.split(eval=True)
    for split, cams in (("train", train), ("test", test)):
        (out / split).mkdir(parents=True, exist_ok=True)
        frames = []
        for i, cam in enumerate(cams):
            K = cam.K
            assert abs(K[0, 0] - K[1, 1]) < 1e-6 * K[0, 0] and abs(K[0, 2] - cam.width / 2) < 1e-6, (
                "the Blender dialect has one field of view and a centred principal point"
            )
            img = cv2.imread(str(cam.image_path), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(out / split / f"r_{i}.png"), img)
            c2w = np.linalg.inv(cam.viewmat) @ _GL_TO_CV
            frames.append({"file_path": f"./{split}/r_{i}", "rotation": 0.0, "transform_matrix": c2w.tolist()})
        angle_x = 2.0 * math.atan(cams[0].width / (2.0 * cams[0].K[0, 0]))
        (out / f"transforms_{split}.json").write_text(
            json.dumps({"camera_angle_x": angle_x, "frames": frames}, indent=1)
        )


def photo_capture(
    out: Path, seed: int = 0, views: int = 48, width: int = 240, height: int = 180, points: int = 20_000
) -> None:
    """A COLMAP scene of the demo layout with photo-like textures: every surface gets fine noise
    (16 cosine waves, wavelengths 1-2x a period of 1.5-3 cm, crisp tanh edges, strong contrast)."""
    import cv2

    from genls_cli.synth.cameras import orbit_views
    from genls_cli.synth.catalog import build_scene
    from genls_cli.synth.presets import Preset
    from genls_cli.synth.raycast import SynthScene
    from genls_cli.synth.textures import Texture, random_waves
    from genls_cli.synth.writer import write_colmap_text

    spec = Preset("photo", width, height, views, 6, 2, 2, points, "photo-like capture")
    layout = build_scene(spec, seed)
    scene = layout.scene
    rng = np.random.default_rng([seed, 7])

    def photo(tex: Texture) -> Texture:
        period = rng.uniform(0.015, 0.03)
        other = np.clip(tex.color2 if np.abs(tex.color2 - tex.color).max() > 0.2 else 0.35 * tex.color, 0, 1)
        return Texture(
            "noise",
            tex.color,
            other,
            amount=0.9,
            period=period,
            sharpness=4.0,
            waves=random_waves(rng, period, count=16),
            origin=tex.origin,
            yaw=tex.yaw,
        )

    for obj in scene.objects:
        for part in obj.parts:
            part.shapes = [(shape, photo(tex)) for shape, tex in part.shapes]
    scene = SynthScene(
        scene.objects, scene.groups, scene.ground, photo(scene.ground_texture), scene.background, scene.lighting
    )  # rebuilt: the scene indexes its shapes and textures when made
    distance = 1.15 * (2.0 * layout.place_radius + 0.3)
    cams = orbit_views(views, width, height, distance, layout.target, np.random.default_rng([seed, 1]))
    (out / "images").mkdir(parents=True)
    (out / "sparse" / "0").mkdir(parents=True)
    per_view = -(-points // views)
    xyz, rgb = [], []
    for k, view in enumerate(cams):
        r = scene.render(view, spec.samples, np.random.default_rng([seed, 2, k]))
        rgb8 = np.clip(np.round(r.image * 255.0), 0, 255).astype(np.uint8)
        cv2.imwrite(str(out / "images" / view.name), cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR))
        hit = np.flatnonzero(np.isfinite(r.depth).ravel())
        take = np.sort(np.random.default_rng([seed, 3, k]).choice(hit, size=min(per_view, len(hit)), replace=False))
        xyz.append(r.points.reshape(-1, 3)[take])
        rgb.append(np.clip(np.round(r.centre_rgb.reshape(-1, 3)[take] * 255.0), 0, 255).astype(np.uint8))
    write_colmap_text(out / "sparse" / "0", cams, np.concatenate(xyz)[:points], np.concatenate(rgb)[:points])


# ---------------------------------------------------------------------------- fitting


def fit(scene_dir: Path, start: str, iterations: int) -> dict:
    """Fit ``scene_dir`` from ``start`` (a --start value, or "frusta" for the earlier start)."""
    from genls_cli.fitting.rgb import RGBConfig, RGBTrainer, train
    from genls_cli.scenes import load_scene
    from genls_cli.scenes.points import Start, random_in_frusta

    scene = load_scene(scene_dir)
    cfg = RGBConfig(iterations=iterations, start=start if start != "frusta" else "random")
    given = None
    t0 = time.perf_counter()
    if start == "frusta":
        train_cams, _ = scene.split(eval=True)
        pts, cols = random_in_frusta(train_cams, cfg.max_points, cfg.seed, scene.bounds, scene.root)
        given = Start(pts, cols, "random in frusta (earlier start)", time.perf_counter() - t0)
    trainer = RGBTrainer(scene, cfg, eval=True, start=given)
    start_s = time.perf_counter() - t0  # the start, the Gaussians made from it, the images loaded
    fit_s = train(trainer, iterations)
    return {
        "start": trainer.start.describe(),
        "points": len(trainer.start.points),
        "start_s": round(start_s, 2),
        "train_psnr": round(trainer.evaluate(trainer.train_cams)["psnr"], 2),
        "test_psnr": round(trainer.evaluate()["psnr"], 2),
        "fit_s": round(fit_s, 1),
        "gaussians": trainer.gaussians.num,
    }


def run_fit(a) -> None:
    import torch

    from genls_cli.synth import generate

    torch.set_num_threads(a.threads)
    os.environ["GENLS_POINTS_CACHE"] = tempfile.mkdtemp(prefix="genls-bench-points-")  # time it uncached
    rows = []
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        captures = {}
        if "demo" in a.scenes:
            generate(tmp / "demo", preset="demo", seed=a.seed)
            captures["demo"] = tmp / "demo"
        if "photo" in a.scenes:
            photo_capture(tmp / "photo", seed=a.seed)
            captures["photo"] = tmp / "photo"
        for name, colmap in captures.items():
            blender = tmp / f"{name}_blender"
            colmap_to_blender(colmap, blender)
            runs = [
                ("COLMAP + points", colmap, "points"),
                ("Blender", blender, "triangulate"),
                ("Blender", blender, "random"),
                ("Blender", blender, "frusta"),
            ]
            for label, path, start in runs:
                if start not in a.starts:
                    continue
                r = fit(path, start, a.iterations)
                r["scene"] = f"{name} {label}"
                rows.append(r)
                print(
                    f"  {r['scene']:<22} {r['start']:<44} {r['test_psnr']:6.2f} dB test ({r['fit_s']} s)",
                    file=sys.stderr,
                    flush=True,
                )
    total = time.perf_counter() - t_all
    head = (
        f"{'scene':<22} | {'start used':<44} | {'points':>7} | {'start s':>7} | {'train PSNR':>10} | {'test PSNR':>9}"
    )
    print(f"{a.iterations} iterations each, {a.threads} torch threads, {total:.0f} s in all")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r['scene']:<22} | {r['start']:<44} | {r['points']:>7} | {r['start_s']:>7.2f} | "
            f"{r['train_psnr']:>10.2f} | {r['test_psnr']:>9.2f}"
        )
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(
            json.dumps(
                {"iterations": a.iterations, "threads": a.threads, "seconds": round(total, 1), "rows": rows}, indent=2
            )
            + "\n"
        )


# ---------------------------------------------------------------------------- knn

_KNN_CHILD = """
import resource, sys, time, torch
sys.path.insert(0, {root!r})
from genls_cli.fitting.init_points import knn_mean_sq_dist
torch.set_num_threads({threads})
pts = torch.rand({n}, 3, generator=torch.Generator().manual_seed(0)) * 4.0
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
d = knn_mean_sq_dist(pts)
dt, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
cpu = r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime
print(dt, cpu, base, r1.ru_maxrss, float(d.mean()))
"""


def run_knn(a) -> None:
    print(f"knn_mean_sq_dist (3 nearest, cKDTree), {a.threads} threads; fresh process per size")
    print(f"{'points':>9} | {'wall s':>7} | {'CPU s':>7} | {'RSS before MB':>13} | {'peak RSS MB':>11}")
    for n in a.points:
        code = _KNN_CHILD.format(root=str(ROOT), n=n, threads=a.threads)
        out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.split()
        print(
            f"{n:>9} | {float(out[0]):>7.2f} | {float(out[1]):>7.2f} | {int(out[2]) / 1024:>13.0f} | "
            f"{int(out[3]) / 1024:>11.0f}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what")
    f = sub.add_parser("fit", help="held-out PSNR by start")
    f.add_argument("--iterations", type=int, default=1000)
    f.add_argument("--threads", type=int, default=2)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--scenes", nargs="+", default=["demo", "photo"], choices=["demo", "photo"])
    f.add_argument("--starts", nargs="+", default=["points", "triangulate", "random", "frusta"])
    f.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "bench_point_start.json"))
    k = sub.add_parser("knn", help="time and peak RSS of the initial scale")
    k.add_argument("--points", type=int, nargs="+", default=[100_000, 1_000_000])
    k.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(sys.argv[1:] or ["fit"])
    run_knn(a) if a.what == "knn" else run_fit(a)


if __name__ == "__main__":
    main()
