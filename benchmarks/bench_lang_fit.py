"""fit-lang: lift against LangSplat's gradient fitting on the synthetic test world.

Builds the world of tests/lang_world.py (held-out synthetic scene with planted features, an
autoencoder pretrained on other scenes, a fit-rgb), then fits the language field with

* ``lift`` (timed over several runs),
* ``gradient`` (genls' start: random latents of length 0.1), scored at increasing iteration
  counts (one run, the clock paused while scoring), and with LangSplat's zero start,
* ``lift+gradient`` (lift, then 200 gradient iterations),
* an *oracle*: each Gaussian gets the latent of its ground-truth entity (from the ray caster's
  id and depth maps; what the geometry allows without any fitting),

and scores each by the IoU of ``relevancy > 0.5`` (queries: every entity name of the scene,
``--compete``) against the ground-truth masks of the test views, per entity and level. Reference
row: gradient at the paper's 30000 iterations is extrapolated from the measured time per
iteration (running it takes hours on a CPU); the speed-up columns are measured times.

    python benchmarks/bench_lang_fit.py [--root DIR] [--iterations 250,500,...] [-o bench_lang_fit.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import genls_cli  # noqa: E402,F401


def score(world, lang_ply: Path, test_views=None) -> dict:
    from lang_world import entity_ious

    from genls_cli.fitting.lang_targets import FrozenGeometry, fit_error
    from genls_cli.query import encode_queries, load_field

    field = load_field(lang_ply, world.ae_path)
    q = encode_queries(world.clip, world.names, compete=True)
    rows = entity_ious(world, field, q)
    ious = [r.iou for r in rows]
    err = {}
    if test_views is not None:
        lat = torch.stack([field.gaussians.lang[lv] for lv in ("s", "m", "l")], 1)
        err = fit_error(FrozenGeometry(field.gaussians), lat, test_views, ("s", "m", "l"))
    return {
        "min_iou": min(ious),
        "mean_iou": float(np.mean(ious)),
        "heldout_cosine": {lv: round(e["cosine"], 4) for lv, e in err.items()},
        "entities": {f"{r.name}/{r.level}": round(r.iou, 4) for r in rows},
        "widths": {f"{r.name}/{r.level}": round(r.width, 2) for r in rows},
    }


def write_field(world, g, latents, levels, out: Path, method: str) -> Path:
    from genls_cli.formats.ply import write_ply
    from genls_cli.models.autoencoder import autoencoder_sha256
    from genls_cli.splats import Gaussians

    h = Gaussians(
        g.means,
        g.sh_dc,
        g.sh_rest,
        g.opacity_logits,
        g.log_scales,
        g.quats,
        lang={lv: latents[:, i].contiguous() for i, lv in enumerate(levels)},
    )
    write_ply(out, h.to_cloud({"ae_sha256": autoencoder_sha256(world.ae_path), "lang_method": method}))
    return out


def oracle_latents(world, g) -> torch.Tensor:
    """Each Gaussian gets the latent of its ground-truth entity (LangWorld.gaussian_labels: the
    ray caster's id maps where the centre lies on a visible surface; elsewhere the entity of the
    nearest ground-truth 3D point); table Gaussians get none."""
    from genls_cli.models.autoencoder import encode, load_autoencoder

    ae, _ = load_autoencoder(world.ae_path)
    means = g.means.numpy()
    labels = world.gaussian_labels(means)
    with np.load(world.scene_dir / "gt" / "points3D.npz") as z:
        xyz, ids = z["xyz"].astype(np.float32), z["ids"]
    nearest = torch.cdist(g.means, torch.from_numpy(xyz)).argmin(1).numpy()
    out = []
    for li, lv in enumerate(("s", "m", "l")):
        Z = encode(ae, world.embed(world.levels[lv]))
        e = np.where(labels[:, li] == -2, ids[nearest, li], labels[:, li])
        out.append(np.where(e[:, None] >= 0, Z[np.maximum(e, 0)], 0.0))
    return torch.from_numpy(np.stack(out, 1).astype(np.float32))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, default=None, help="Build the world here (default: a temp folder).")
    ap.add_argument("--iterations", default="25,50,100,200,1000", help="Gradient checkpoints.")
    ap.add_argument("--lift-runs", type=int, default=3)
    ap.add_argument("--zero-init-iterations", type=int, default=400)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("-o", "--output", type=Path, default=ROOT / "benchmarks" / "results" / "bench_lang_fit.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from lang_world import build_lang_world

    from genls_cli.fitting.lang import LangConfig, fit_language
    from genls_cli.fitting.lang_gradient import GradientFitter
    from genls_cli.fitting.lang_targets import FrozenGeometry, load_targets
    from genls_cli.fitting.lift import lift_sums
    from genls_cli.formats.ply import read_ply
    from genls_cli.models.autoencoder import load_autoencoder
    from genls_cli.splats import Gaussians

    tmp = tempfile.TemporaryDirectory() if args.root is None else None
    root = Path(tmp.name) if tmp else args.root
    t = time.perf_counter()
    world = build_lang_world(root / "world")
    print(f"world built in {time.perf_counter() - t:.1f} s: {world.timings}", file=sys.stderr)
    levels = ("s", "m", "l")
    ae, _ = load_autoencoder(world.ae_path)
    views = load_targets(world.scene_dir, world.train_cams, ae, levels)
    test_views = load_targets(world.scene_dir, world.test_cams, ae, levels)
    g = Gaussians.from_cloud(read_ply(world.rgb_ply))
    rows = []

    times = []
    for _ in range(args.lift_runs):
        t = time.perf_counter()
        res = fit_language(g, views, LangConfig(method="lift"))
        times.append(time.perf_counter() - t)
    lift_s = float(np.median(times))
    lat = torch.stack([res.gaussians.lang[lv] for lv in levels], 1)
    rows.append(
        {
            "method": "lift",
            "iterations": 0,
            "seconds": lift_s,
            **score(world, write_field(world, g, lat, levels, root / "lift.ply", "lift"), test_views),
        }
    )
    print(f"lift: {lift_s:.2f} s, min IoU {rows[-1]['min_iou']:.3f}", file=sys.stderr)

    geom = FrozenGeometry(g)
    support = lift_sums(geom, views).support(0.5)
    fitter = GradientFitter(geom, views, LangConfig(method="gradient"))
    zero = GradientFitter(geom, views, LangConfig(method="gradient", init_norm=0.0))
    t = time.perf_counter()
    for _ in range(args.zero_init_iterations):  # LangSplat's zero start (see GradientFitter's docstring)
        zero.step()
    zero_s = time.perf_counter() - t
    lat = zero.latents() * support[..., None]
    rows.append(
        {
            "method": "gradient, zero init (LangSplat)",
            "iterations": args.zero_init_iterations,
            "seconds": zero_s,
            **score(world, write_field(world, g, lat, levels, root / "zero.ply", "zero"), test_views),
        }
    )
    checkpoints = [int(x) for x in args.iterations.split(",")]
    spent = 0.0
    for target in checkpoints:
        t = time.perf_counter()
        while fitter.iteration < target:
            fitter.step()
        spent += time.perf_counter() - t
        lat = fitter.latents() * support[..., None]
        rows.append(
            {
                "method": "gradient",
                "iterations": target,
                "seconds": spent,
                **score(world, write_field(world, g, lat, levels, root / "grad.ply", "gradient"), test_views),
            }
        )
        print(
            f"gradient {target}: {spent:.1f} s, min IoU {rows[-1]['min_iou']:.3f} mean {rows[-1]['mean_iou']:.3f}",
            file=sys.stderr,
        )
    per_it = spent / checkpoints[-1]

    t = time.perf_counter()
    res = fit_language(g, views, LangConfig(method="lift+gradient", iterations=200))
    lg_s = time.perf_counter() - t
    lat = torch.stack([res.gaussians.lang[lv] for lv in levels], 1)
    rows.append(
        {
            "method": "lift+gradient",
            "iterations": 200,
            "seconds": lg_s,
            **score(world, write_field(world, g, lat, levels, root / "lg.ply", "lift+gradient"), test_views),
        }
    )
    rows.append(
        {
            "method": "oracle (ground-truth entity per Gaussian)",
            "iterations": 0,
            "seconds": None,
            **score(
                world,
                write_field(world, g, oracle_latents(world, g), levels, root / "oracle.ply", "oracle"),
                test_views,
            ),
        }
    )

    lift_row = rows[0]
    print(
        f"\n{'method':44s} {'iters':>6s} {'seconds':>9s} {'x lift':>7s} {'min IoU':>8s} {'mean IoU':>9s} "
        f"{'mean - lift':>11s}  held-out cos s/m/l"
    )
    for r in rows:
        sec = f"{r['seconds']:9.2f}" if r["seconds"] is not None else f"{'-':>9s}"
        ratio = f"{r['seconds'] / lift_s:7.1f}" if r["seconds"] is not None else f"{'-':>7s}"
        print(
            f"{r['method']:44s} {r['iterations']:6d} {sec} {ratio} {r['min_iou']:8.3f} {r['mean_iou']:9.3f} "
            f"{r['mean_iou'] - lift_row['mean_iou']:+11.3f}  "
            + "/".join(f"{c:.3f}" for c in r["heldout_cosine"].values())
        )
    paper = 30000 * per_it
    print(f"{'gradient, 30000 iterations (extrapolated)':44s} {30000:6d} {paper:9.0f} {paper / lift_s:7.0f}")
    print("\nper entity (IoU; mean mask width in px):")
    for key in lift_row["entities"]:
        vals = "  ".join(f"{r['entities'][key]:.2f}" for r in rows)
        print(f"  {key:24s} w={lift_row['widths'][key]:5.1f}  {vals}")
    doc = {
        "benchmark": "fit-lang lift vs gradient",
        "host": platform.node(),
        "threads": args.threads,
        "torch": torch.__version__,
        "world": {k: round(v, 3) for k, v in world.timings.items()},
        "gaussians": g.num,
        "train_views": len(views),
        "test_views": len(world.test_cams),
        "rows": rows,
        "gradient_seconds_per_iteration": per_it,
        "gradient_30000_extrapolated_seconds": paper,
        "methods_order": [r["method"] for r in rows],
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"\nwrote {args.output}", file=sys.stderr)
    if tmp:
        tmp.cleanup()


if __name__ == "__main__":
    main()
