"""genls query on a 1M-Gaussian language field: load, feature cache, query time, and the cache's error.

Builds a field of N Gaussians (default 1,000,000; SH degree 3; 3 levels of 16-d latents) with a
default-size autoencoder (512-256-128-64-32-16, decoder 16-32-64-128-256-256-512), briefly
trained on tiny-CLIP embeddings of the synthetic vocabulary. Two latent distributions:

* ``scene``: like a lifted field: each Gaussian's latent is a normalised blend of 1-3 of ~300
  mask latents (Dirichlet weights, as at boundaries) plus noise (σ = 0.03 per channel); 40% of
  the Gaussians have no latent at a level (zeros);
* ``clustered``: the same with σ = 0.005 (Gaussians inside one mask region, as lift makes them);
* ``uniform``: every latent uniform on the unit sphere (the low-rank cache's worst case).

For each: PLY write/read, ``load_field``, the feature cache (genls_cli/query/cache.py) built
(cold) and loaded (warm), a query of 1 and of 10 competing texts (relevancy of every Gaussian at
3 levels and the selection at 0.5, the undecided latents decoded exactly), and the error
against exact decoding on a random subset of Gaussians: max, p99 and mean |Δ relevancy| of the
cached scores, and selections that differ (0 by construction; checked). Reference row: exact
decoding of all N x 3 latents, timed on the subset and scaled (measured in the same run).

    python benchmarks/bench_query.py [--gaussians 1000000] [--subset 100000] [-o bench_query.json]

Whole processes (``--whole FIELD.ply --ae AE``): ``genls query FIELD "white teapot"`` run as a shell
pipeline runs it, cold (fresh cache folder: no sidecar, no grouping, no feature cache, no stored
text or text tower), warm (the same text again), warm with a new text (encoded by the stored text
tower, or by CLIP where the tree stores none), and a new field with a known CLIP (a fresh cache
folder holding only the text tower), 3 times each (medians), for this tree and for every
``--baseline TREE`` (another checkout, e.g. ``git worktree add /tmp/base <commit>``), wall and CPU
seconds, and the selection of each compared with ``--exact`` (decoding every latent). The fields:
``--make-field DIR`` writes the synthetic ones (``--cases``) with their autoencoder, ``--make-field
DIR --tile LANG_PLY`` a real lift field tiled to a million Gaussians::

    python benchmarks/bench_query.py --make-field /tmp/f --cases scene --gaussians 1000000
    python benchmarks/bench_query.py --whole /tmp/f/scene.ply --ae /tmp/f/ae.safetensors --baseline /tmp/base
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import genls_cli  # noqa: E402,F401

COLORS = ("red", "orange", "yellow", "green", "teal", "blue", "purple", "pink", "white", "grey", "brown")
NOUNS = (
    "ball",
    "cup",
    "mug",
    "teapot",
    "book",
    "block",
    "lamp",
    "vase",
    "bowl",
    "bottle",
    "potted plant",
    "soda can",
    "apple",
)
PARTS = (
    "mug body",
    "mug handle",
    "teapot body",
    "teapot lid",
    "teapot spout",
    "teapot handle",
    "lamp base",
    "lamp pole",
    "lamp shade",
    "bottle body",
    "bottle neck",
    "bottle cap",
    "plant pot",
    "plant leaves",
)
GROUPS = ("tea set", "book stack", "fruit bowl", "toy blocks")
QUERIES = [
    "red teapot",
    "teapot lid",
    "tea set",
    "green apple",
    "blue vase",
    "lamp shade",
    "toy blocks",
    "white mug",
    "fruit bowl",
    "grey soda can",
]


def vocabulary() -> list[str]:
    return [f"{c} {n}" for c in COLORS for n in NOUNS] + list(PARTS) + list(GROUPS)


def vocabulary_autoencoder(clip, folder: Path, steps: int, kind: str):
    """An autoencoder trained on the vocabulary's tiny-CLIP embeddings, saved in ``folder``:
    (its path, the latents of the vocabulary's texts, which the benchmark fields are made of)."""
    from genls_cli.models.autoencoder import encode, save_autoencoder

    emb = clip.encode_text(vocabulary())
    model = train_ae(emb, steps)
    ae_path = folder / "ae.safetensors"
    save_autoencoder(ae_path, model, {"kind": f"{kind}: vocabulary embeddings"})
    return ae_path, encode(model, emb)


def train_ae(emb: np.ndarray, steps: int, seed: int = 0):
    from genls_cli.ae.train import loss_terms
    from genls_cli.models.autoencoder import LanguageAutoencoder

    torch.manual_seed(seed)
    model = LanguageAutoencoder()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    x = torch.from_numpy(emb)
    for _ in range(steps):
        batch = x[torch.randint(0, len(x), (256,))]
        batch = torch.nn.functional.normalize(batch + 0.01 * torch.randn_like(batch), dim=1)
        recon, _ = model(batch)
        loss = loss_terms(recon, batch, "l1", 0.1)[0].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    return model


def make_latents(kind: str, n: int, mask_latents: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    k = mask_latents.shape[1]
    if kind == "uniform":
        z = rng.standard_normal((n, k)).astype(np.float32)
    else:
        m = len(mask_latents)
        count = rng.integers(1, 4, n)
        z = np.zeros((n, k), np.float32)
        for c in (1, 2, 3):
            rows = np.flatnonzero(count == c)
            w = rng.dirichlet(np.ones(c), len(rows)).astype(np.float32)
            pick = rng.integers(0, m, (len(rows), c))
            z[rows] = np.einsum("rc,rck->rk", w, mask_latents[pick])
        z += (0.005 if kind == "clustered" else 0.03) * rng.standard_normal((n, k)).astype(np.float32)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    if kind != "uniform":
        z[rng.random(n) < 0.4] = 0.0
    return z


def make_cloud(n: int, latents: dict, rng: np.random.Generator):
    from genls_cli.formats.ply import GaussianCloud

    return GaussianCloud(
        means=rng.uniform(-1, 1, (n, 3)).astype(np.float32),
        sh=(0.3 * rng.standard_normal((n, 16, 3))).astype(np.float32),
        opacity_logits=rng.standard_normal(n).astype(np.float32),
        log_scales=rng.uniform(-5, -3, (n, 3)).astype(np.float32),
        quats=rng.standard_normal((n, 4)).astype(np.float32),
        lang=latents,
    )


def timed(fn, repeat: int = 1):
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return out, float(np.median(times))


def run_case(kind: str, args, ae_path: Path, clip, mask_latents: np.ndarray, tmp: Path) -> dict:
    from genls_cli.formats.ply import read_ply, write_ply
    from genls_cli.models.autoencoder import autoencoder_sha256
    from genls_cli.query import encode_queries, load_field
    from genls_cli.query.cache import get_cache, scores
    from genls_cli.query.selection import gaussian_relevancy, select

    rng = np.random.default_rng([1, len(kind)])
    n = args.gaussians
    lat = {lv: make_latents(kind, n, mask_latents, rng) for lv in ("s", "m", "l")}
    cloud = make_cloud(n, lat, rng)
    cloud.meta = {"ae_sha256": autoencoder_sha256(ae_path)}
    ply = tmp / f"{kind}.ply"
    # partial binds the cloud now: a lambda would read a name the del below removes
    _, t_write = timed(partial(write_ply, ply, cloud))
    del cloud
    _, t_read = timed(lambda: read_ply(ply))
    field, t_load = timed(lambda: load_field(ply, ae_path))
    os.environ["GENLS_QUERY_CACHE"] = str(tmp / "query_cache")
    cache_cold, t_cold = timed(lambda: get_cache(field, rank=args.rank))
    cache_warm, t_warm = timed(lambda: get_cache(field, rank=args.rank))
    assert cache_warm.stats.get("cached")
    row = {
        "latents": kind,
        "gaussians": n,
        "ply_mb": round(ply.stat().st_size / 2**20, 1),
        "write_s": t_write,
        "read_ply_s": t_read,
        "load_field_s": t_load,
        "cache_build_s": t_cold,
        "cache_load_s": t_warm,
        "cache": cache_cold.stats,
    }

    def query(texts: list[str], info: dict):
        q = encode_queries(clip, texts, compete=len(texts) > 1)
        return select(gaussian_relevancy(field, q, cache=cache_warm, threshold=0.5, info=info), texts, 0.5)

    for nq in (1, 10):
        info: dict = {}
        _, row[f"query_{nq}_s"] = timed(partial(query, QUERIES[:nq], info), repeat=3)
        row[f"query_{nq}_decoded_exactly"] = sum(v["decoded_exactly"] for v in info.values())

    # error against exact decoding on a subset (every level, 10 queries, compete)
    q = encode_queries(clip, QUERIES, compete=True)
    idx = np.sort(rng.choice(n, min(args.subset, n), replace=False))
    errs, flips, count, t_exact = [], 0, 0, 0.0
    for lv in ("s", "m", "l"):
        z = field.latents(lv)[idx]
        has = np.abs(z).max(1) > 0
        t = time.perf_counter()
        exact = np.zeros((len(idx), q.num), np.float32)
        exact[has] = q.scores(field.decoder(z[has]))
        t_exact += time.perf_counter() - t
        approx = scores(cache_warm, field, q, lv)[0][idx]  # no threshold: the cached scores only
        checked = scores(cache_warm, field, q, lv, threshold=0.5)[0][idx]
        errs.append(np.abs(exact - approx)[has].ravel())
        flips += int(((exact > 0.5) != (checked > 0.5))[has].sum())
        count += int(has.sum()) * q.num
    e = np.concatenate(errs)
    total_latents = sum(int(field.has_language(lv).sum()) for lv in ("s", "m", "l"))
    subset_latents = count // q.num
    row.update(
        {
            "error_subset": len(idx),
            "max_abs_rel_error": float(e.max()),
            "mean_abs_rel_error": float(e.mean()),
            "p99_abs_rel_error": float(np.quantile(e, 0.99)),
            "selection_flips": flips / max(count, 1),
            "exact_subset_s": t_exact,
            "exact_all_s_extrapolated": t_exact * total_latents / max(subset_latents, 1),
        }
    )
    ply.unlink()
    return row


def run_query(tree: Path, ply: Path, ae: Path, cache: Path, texts: list[str], exact: bool = False) -> dict:
    import resource
    import subprocess

    env = {**os.environ, "PYTHONPATH": str(tree), "GENLS_QUERY_CACHE": str(cache)}
    cmd = [
        sys.executable,
        "-m",
        "genls_cli",
        "query",
        str(ply),
        *texts,
        "--ae",
        str(ae),
        "--clip-model",
        "genls-tiny",
        "--clip-pretrained",
        "none",
    ] + (["--exact"] if exact else [])
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tree)  # -m puts the cwd first
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr}")
    doc = json.loads(proc.stdout)
    return {
        "wall_s": wall,
        "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
        "selections": [(g["best_level"], g["count"]) for g in doc["gaussians"]],
        "log": [line for line in proc.stderr.splitlines() if "3D query" in line or "feature cache" in line],
    }


def whole_processes(args) -> dict:
    """Cold and warm `genls query` processes per tree (medians of --repeat), selections vs --exact."""
    texts = QUERIES[:1]
    trees = [("this tree", ROOT)] + [(f"baseline {b}", Path(b).resolve()) for b in args.baseline]
    args.whole, args.ae = args.whole.resolve(), args.ae.resolve()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        exact = run_query(ROOT, args.whole, args.ae, Path(d) / "exact", texts, exact=True)
        for name, tree in trees:
            cold = [run_query(tree, args.whole, args.ae, Path(d) / f"{name}_{i}", texts) for i in range(args.repeat)]
            warm = [run_query(tree, args.whole, args.ae, Path(d) / f"{name}_0", texts) for i in range(args.repeat)]
            # a later query with a text the store has never seen: CLIP is loaded for it
            new = [
                run_query(tree, args.whole, args.ae, Path(d) / f"{name}_0", [QUERIES[1 + i]])
                for i in range(args.repeat)
            ]
            # the first query of a field never seen before, with a CLIP model used before (its
            # text tower stored, where the tree stores one: no CLIP child) and a text new to it
            field = []
            for i in range(args.repeat):
                fresh, towers = Path(d) / f"{name}_field_{i}", Path(d) / f"{name}_0" / "text" / "towers"
                if towers.is_dir():
                    shutil.copytree(towers, fresh / "text" / "towers")
                field.append(run_query(tree, args.whole, args.ae, fresh, texts))
            med = lambda rs, k: float(np.median([r[k] for r in rs]))  # noqa: E731
            rows.append(
                {
                    "tree": name,
                    "cold_wall_s": med(cold, "wall_s"),
                    "cold_cpu_s": med(cold, "cpu_s"),
                    "warm_wall_s": med(warm, "wall_s"),
                    "warm_cpu_s": med(warm, "cpu_s"),
                    "warm_new_text_wall_s": med(new, "wall_s"),
                    "warm_new_text_cpu_s": med(new, "cpu_s"),
                    "new_field_known_clip_wall_s": med(field, "wall_s"),
                    "new_field_known_clip_cpu_s": med(field, "cpu_s"),
                    "same_selection_as_exact": all(r["selections"] == exact["selections"] for r in cold + warm + field),
                    "log_cold": cold[0]["log"],
                    "log_warm": warm[0]["log"],
                }
            )
    print(
        f"\n{'tree':30s} {'cold wall':>9s} {'cold cpu':>9s} {'warm wall':>9s} {'warm cpu':>9s} "
        f"{'new text wall':>13s} {'cpu':>6s} {'new field, known CLIP':>21s} {'cpu':>6s}  same as --exact"
    )
    for r in rows:
        print(
            f"{r['tree']:30s} {r['cold_wall_s']:9.2f} {r['cold_cpu_s']:9.2f} {r['warm_wall_s']:9.2f} "
            f"{r['warm_cpu_s']:9.2f} {r['warm_new_text_wall_s']:13.2f} {r['warm_new_text_cpu_s']:6.2f} "
            f"{r['new_field_known_clip_wall_s']:21.2f} {r['new_field_known_clip_cpu_s']:6.2f}  "
            f"{r['same_selection_as_exact']}"
        )
    print(f"--exact: {exact['wall_s']:.2f} s wall, {exact['cpu_s']:.2f} s cpu; selections {exact['selections']}")
    return {
        "benchmark": "genls query, whole processes",
        "ply": str(args.whole),
        "queries": texts,
        "host": platform.node(),
        "exact": exact,
        "rows": rows,
    }


def make_fields(args) -> None:
    """``--make-field DIR``: the fields ``--whole`` times, written once."""
    from genls_cli.formats.ply import read_ply, write_ply
    from genls_cli.models.autoencoder import autoencoder_sha256
    from genls_cli.models.clip import load_clip

    out = args.make_field
    out.mkdir(parents=True, exist_ok=True)
    if args.tile is not None:
        src = read_ply(args.tile)
        copies = -(-args.gaussians // src.num)
        big = src.subset(np.tile(np.arange(src.num), copies))
        span = float(np.ptp(src.means, axis=0).max()) * 1.2
        g = np.arange(copies)
        side = int(np.ceil(copies ** (1 / 3)))
        grid = np.stack([g % side, (g // side) % side, g // side**2], 1) * span
        big.means[:] = big.means + np.repeat(grid, src.num, 0).astype(np.float32)
        write_ply(out / "tiled.ply", big)
        print(f"wrote {out / 'tiled.ply'} ({big.num} Gaussians, {copies} copies of {args.tile})", file=sys.stderr)
        return
    clip = load_clip("genls-tiny", None)
    ae_path, mask_latents = vocabulary_autoencoder(clip, out, args.ae_steps, "bench_query")
    for kind in args.cases.split(","):
        rng = np.random.default_rng([1, len(kind)])
        lat = {lv: make_latents(kind, args.gaussians, mask_latents, rng) for lv in ("s", "m", "l")}
        cloud = make_cloud(args.gaussians, lat, rng)
        cloud.meta = {"ae_sha256": autoencoder_sha256(ae_path)}
        write_ply(out / f"{kind}.ply", cloud)
        print(f"wrote {out / f'{kind}.ply'} ({args.gaussians} Gaussians)", file=sys.stderr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--whole", type=Path, help="time whole `genls query` processes on this field instead")
    ap.add_argument("--ae", type=Path, help="the field's autoencoder (with --whole)")
    ap.add_argument("--baseline", action="append", default=[], help="another checkout to time (with --whole)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement (with --whole; medians)")
    ap.add_argument("--gaussians", type=int, default=1_000_000)
    ap.add_argument("--subset", type=int, default=100_000)
    ap.add_argument("--ae-steps", type=int, default=600)
    ap.add_argument("--cases", default="clustered,scene,uniform")
    ap.add_argument("--rank", type=int, default=128, help="rank of the cached features")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument(
        "--make-field",
        type=Path,
        metavar="DIR",
        help="only write benchmark fields for --whole into DIR: <case>.ply of --gaussians Gaussians "
        "for each of --cases and their ae.safetensors, or with --tile tiled.ply",
    )
    ap.add_argument(
        "--tile",
        type=Path,
        metavar="LANG_PLY",
        help="with --make-field: tile this language field (e.g. the demo's unseen/scene_lang.ply) "
        "to --gaussians Gaussians, copies side by side (query it with its own autoencoder)",
    )
    ap.add_argument("-o", "--output", type=Path, default=ROOT / "benchmarks" / "results" / "bench_query.json")
    args = ap.parse_args()
    if args.whole is not None:
        doc = whole_processes(args)
        out = args.output.with_name(args.output.stem + "_whole.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {out}", file=sys.stderr)
        return
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.make_field is not None:
        make_fields(args)
        return
    from genls_cli.models.clip import load_clip

    clip = load_clip("genls-tiny", None)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        ae_path, mask_latents = vocabulary_autoencoder(clip, tmp, args.ae_steps, "bench_query")
        rows = [run_case(kind, args, ae_path, clip, mask_latents, tmp) for kind in args.cases.split(",")]

    print(
        f"\n{'latents':9s} {'N':>9s} {'read PLY':>9s} {'load':>6s} {'cache':>7s} {'cached':>7s} "
        f"{'1 query':>8s} {'10 q':>7s} {'exact (ref)':>11s} {'x':>5s} {'max |dr|':>9s} {'p99':>8s} "
        f"{'mean |dr|':>10s} {'flips':>6s} {'redecoded 1q/10q':>17s}"
    )
    for r in rows:
        print(
            f"{r['latents']:9s} {r['gaussians']:9d} {r['read_ply_s']:9.2f} {r['load_field_s']:6.2f} "
            f"{r['cache_build_s']:7.2f} {r['cache_load_s']:7.2f} {r['query_1_s']:8.3f} {r['query_10_s']:7.3f} "
            f"{r['exact_all_s_extrapolated']:11.1f} {r['exact_all_s_extrapolated'] / r['query_1_s']:5.0f} "
            f"{r['max_abs_rel_error']:9.4f} {r['p99_abs_rel_error']:8.4f} {r['mean_abs_rel_error']:10.5f} "
            f"{r['selection_flips']:6.4f} {r['query_1_decoded_exactly']:8d}/{r['query_10_decoded_exactly']:<8d}"
        )
    print(
        "(seconds; load = load_field: PLY + autoencoder + checks; cache = build (cold), cached = load (warm); "
        "x = exact time / 1-query time; errors of the cached scores on a random subset, every level, 10 "
        "competing queries; flips = selections at 0.5 that differ from exact decoding)"
    )
    doc = {
        "benchmark": "genls query, 3D mode",
        "host": platform.node(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "rank": args.rank,
        "rows": rows,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.output}", file=sys.stderr)


if __name__ == "__main__":
    main()
