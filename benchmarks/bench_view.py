"""genls view at 100k and 1M Gaussians on a CPU: load time and query-to-recolour time.

The field is bench_query.py's (SH degree 3, 3 levels of 16-d ``scene``-like latents, a
default-size autoencoder briefly trained on tiny-CLIP embeddings of the synthetic vocabulary),
written as a PLY and opened the way ``genls view`` opens it. Per size:

* load: ``open_session`` (PLY + autoencoder + checks + CLIP text tower), the display subsample
  (``--max-splats``, covariances, colours) and the viser server with the splats added;
* the 3D feature cache, built (cold: a fresh cache folder) and loaded (warm);
* query-to-recolour: the text box's path in the viewer's worker, without a browser: the query over
  ALL Gaussians (relevancy at 3 levels, selection at 0.5), the heatmap colours of the displayed
  ones and their assignment to viser's splat handle (which queues the message to the browsers);
  the median over the queries. Switching the colour mode without a new query is timed as well.

    python benchmarks/bench_view.py [--sizes 100000,1000000] [--max-splats 200000] [-o bench_view.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from bench_query import QUERIES, make_cloud, make_latents, vocabulary_autoencoder  # noqa: E402


def run_size(n: int, args, ae_path: Path, mask_latents: np.ndarray, tmp: Path) -> dict:
    from genls_cli.formats.ply import write_ply
    from genls_cli.viewer.server import Viewer
    from genls_cli.viewer.session import open_session

    rng = np.random.default_rng(0)
    lat = {lv: make_latents("scene", n, mask_latents, rng) for lv in ("s", "m", "l")}
    cloud = make_cloud(n, lat, rng)
    from genls_cli.models.autoencoder import autoencoder_sha256

    cloud.meta = {"ae_sha256": autoencoder_sha256(ae_path)}
    ply = tmp / f"field_{n}.ply"
    write_ply(ply, cloud)
    del cloud, lat
    os.environ["GENLS_QUERY_CACHE"] = str(tmp / f"cache_{n}")
    row = {"gaussians": n, "max_splats": args.max_splats}

    t = time.perf_counter()
    s = open_session(ply, ae_path, "genls-tiny", None, max_splats=args.max_splats)
    row["open_session_s"] = time.perf_counter() - t
    t = time.perf_counter()
    sp = s.splats
    row["display_s"] = time.perf_counter() - t
    t = time.perf_counter()
    v = Viewer(s, port=0)
    row["server_s"] = time.perf_counter() - t
    row["load_s"] = row["open_session_s"] + row["display_s"] + row["server_s"]
    row["splat_message_mb"] = sp.num * 32 / 1e6
    try:
        t = time.perf_counter()
        while not s.cache_ready() or not v.idle():  # the worker builds it at start, as in genls view
            time.sleep(0.05)
        row["cache_build_s"] = time.perf_counter() - t
        from genls_cli.query.cache import get_cache

        t = time.perf_counter()
        get_cache(s.field, s.field.levels)
        row["cache_load_s"] = time.perf_counter() - t

        times, qtimes = [], []
        for text in QUERIES[: args.queries]:
            t = time.perf_counter()
            r = s.query(text, "auto", 0.5)
            q = time.perf_counter() - t
            v.splats.rgbs = s.colors("relevancy", 0)
            times.append(time.perf_counter() - t)
            qtimes.append(q)
        row["query_s"] = float(np.median(qtimes))
        row["query_to_recolour_s"] = float(np.median(times))
        t = time.perf_counter()
        v.splats.rgbs = s.colors("selection", 0)
        row["mode_switch_s"] = time.perf_counter() - t
        row["selected"] = int(len(r.selections[0].index))
    finally:
        v.close()
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="100000,1000000")
    ap.add_argument("--max-splats", type=int, default=200_000)
    ap.add_argument("--queries", type=int, default=5)
    ap.add_argument("--ae-steps", type=int, default=300)
    ap.add_argument("-o", "--output", type=Path, default=ROOT / "benchmarks" / "results" / "bench_view.json")
    args = ap.parse_args()
    from genls_cli.models.clip import load_clip

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        ae_path, mask_latents = vocabulary_autoencoder(load_clip("genls-tiny", None), tmp, args.ae_steps, "bench_view")
        rows = [run_size(int(n), args, ae_path, mask_latents, tmp) for n in args.sizes.split(",")]
    print(
        f"\n{'N':>9s} {'shown':>7s} {'load':>6s} {'(open':>6s} {'display':>7s} {'server)':>7s} {'cache':>7s} "
        f"{'cached':>7s} {'query':>6s} {'q->recolour':>11s} {'mode':>6s} {'MB':>5s}"
    )
    for r in rows:
        print(
            f"{r['gaussians']:9d} {min(r['gaussians'], r['max_splats']):7d} {r['load_s']:6.2f} "
            f"{r['open_session_s']:6.2f} {r['display_s']:7.2f} {r['server_s']:7.2f} {r['cache_build_s']:7.2f} "
            f"{r['cache_load_s']:7.2f} {r['query_s']:6.3f} {r['query_to_recolour_s']:11.3f} "
            f"{r['mode_switch_s']:6.3f} {r['splat_message_mb']:5.1f}"
        )
    print(
        "(seconds; load = open_session (PLY, autoencoder, CLIP) + display subsample + viser server with the "
        "splats; cache = built once per field (cold), cached = loaded (warm); q->recolour = query over all "
        "Gaussians + heatmap colours + splat update, median; MB = the splat buffer sent to a browser)"
    )
    doc = {
        "benchmark": "genls view",
        "host": platform.node(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "rows": rows,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
