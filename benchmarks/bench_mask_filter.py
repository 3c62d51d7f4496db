"""Mask filter: LangSplat's Python double loop vs genls's vectorised mask_filter.

The loop below follows LangSplat's ``mask_nms`` algorithm step by step (masks ranked by score;
for every pair i <= j, full-resolution logical AND/OR counts; IoU and "inner" matrices; column
maxima; the three keep rules), written for this benchmark in the same torch CPU operations.
Both run on the same random masks (discs, ellipses and boxes, some nested, some near-duplicates,
like SAM's output) at 738x994; the kept sets must agree. Prints a table and the speed-up measured
in this run, and writes JSON.

    python benchmarks/bench_mask_filter.py                # 100 and 300 masks; the loop takes minutes
    python benchmarks/bench_mask_filter.py --sizes 20 --height 120 --width 160   # smoke run
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from genls_cli.preprocess.mask_filter import mask_filter  # noqa: E402

IOU_THR, SCORE_THR, INNER_THR = 0.8, 0.7, 0.5  # LangSplat's preprocess.py


def random_masks(n: int, h: int, w: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    import cv2

    rng = np.random.default_rng(seed)
    masks = np.zeros((n, h, w), np.uint8)
    for k in range(n):
        kind = rng.integers(5) if k else 0
        if kind in (0, 1):
            center = (int(rng.integers(w)), int(rng.integers(h)))
            axes = (int(rng.integers(5, w // 3)), int(rng.integers(5, h // 3)))
            cv2.ellipse(masks[k], center, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        elif kind == 2:
            x0, y0 = int(rng.integers(w - 10)), int(rng.integers(h - 10))
            cv2.rectangle(masks[k], (x0, y0), (int(rng.integers(x0 + 5, w)), int(rng.integers(y0 + 5, h))), 1, -1)
        elif kind == 3:  # near-duplicate of an earlier mask
            masks[k] = masks[rng.integers(k)]
            cv2.circle(masks[k], (int(rng.integers(w)), int(rng.integers(h))), int(rng.integers(3, 20)), 0, -1)
        else:  # a part of an earlier mask
            part = np.zeros((h, w), np.uint8)
            cv2.circle(part, (int(rng.integers(w)), int(rng.integers(h))), int(rng.integers(20, h // 2)), 1, -1)
            masks[k] = masks[rng.integers(k)] & part
    scores = torch.from_numpy(rng.uniform(0.55, 1.0, n))
    return torch.from_numpy(masks.astype(bool)), scores


def loop_mask_nms(
    masks: torch.Tensor, scores: torch.Tensor, iou_thr=IOU_THR, score_thr=SCORE_THR, inner_thr=INNER_THR
) -> torch.Tensor:
    """LangSplat's algorithm: a Python double loop over full-resolution masks."""
    scores, idx = scores.sort(dim=0, descending=True, stable=True)
    n = idx.shape[0]
    masks_ord = masks[idx]
    areas = torch.sum(masks_ord, dim=(1, 2), dtype=torch.float)
    iou_m = torch.zeros((n, n), dtype=torch.float)
    inner_m = torch.zeros((n, n), dtype=torch.float)
    for i in range(n):
        for j in range(i, n):
            inter = torch.sum(torch.logical_and(masks_ord[i], masks_ord[j]), dtype=torch.float)
            union = torch.sum(torch.logical_or(masks_ord[i], masks_ord[j]), dtype=torch.float)
            iou_m[i, j] = inter / union
            r_i, r_j = inter / areas[i], inter / areas[j]
            if r_i < 0.5 and r_j >= 0.85:
                inner_m[i, j] = 1 - r_j * r_i
            if r_i >= 0.85 and r_j < 0.5:
                inner_m[j, i] = 1 - r_j * r_i
    iou_m.triu_(diagonal=1)
    iou_max = iou_m.max(dim=0).values
    inner_u = torch.triu(inner_m, diagonal=1).max(dim=0).values
    inner_l = torch.tril(inner_m, diagonal=1).max(dim=0).values
    keep = iou_max <= iou_thr
    keep_conf = scores > score_thr
    if keep_conf.sum() == 0:  # LangSplat's intent: the top 3 by score
        keep_conf[:3] = True
    keep &= keep_conf & (inner_u <= 1 - inner_thr) & (inner_l <= 1 - inner_thr)
    return torch.sort(idx[keep]).values


def median_of(fn, repeats: int) -> tuple[float, object]:
    """Median wall time of ``repeats`` runs (this machine is shared: the median resists outliers)."""
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="100,300", help="mask counts, comma-separated")
    ap.add_argument("--height", type=int, default=738)
    ap.add_argument("--width", type=int, default=994)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=5, help="runs of the vectorised filter (the median is reported)")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "bench_mask_filter.json"))
    args = ap.parse_args()

    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        masks, scores = random_masks(n, args.height, args.width, args.seed + n)
        mask_filter(masks[:4], scores[:4])  # warm-up: oneDNN kernel selection
        t_loop, ref = median_of(partial(loop_mask_nms, masks, scores), 1)
        t_vec, got = median_of(partial(mask_filter, masks, scores), args.repeats)
        t_float, got_f = median_of(partial(mask_filter, masks, scores, method="float"), max(1, args.repeats // 2))
        same = torch.equal(ref, got) and torch.equal(ref, got_f)
        rows.append(
            {
                "masks": n,
                "height": args.height,
                "width": args.width,
                "kept": int(len(ref)),
                "loop_s": t_loop,
                "vectorised_s": t_vec,
                "vectorised_float_s": t_float,
                "speedup": t_loop / t_vec,
                "speedup_float": t_loop / t_float,
                "same_kept": bool(same),
            }
        )
        if not same:
            print(f"MISMATCH at {n} masks: loop kept {ref.tolist()}, vectorised {got.tolist()}", file=sys.stderr)

    print(
        f"mask filter, {args.height}x{args.width} masks, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, {platform.processor() or platform.machine()}"
    )
    print(
        f"{'masks':>6} {'kept':>5} {'loop (s)':>10} {'vectorised (s)':>15} {'speed-up':>9} "
        f"{'float path (s)':>15} {'speed-up':>9} {'same':>5}"
    )
    for r in rows:
        print(
            f"{r['masks']:>6} {r['kept']:>5} {r['loop_s']:>10.3f} {r['vectorised_s']:>15.4f} {r['speedup']:>8.0f}x "
            f"{r['vectorised_float_s']:>15.4f} {r['speedup_float']:>8.0f}x {str(r['same_kept']):>5}"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {"benchmark": "mask_filter", "torch": torch.__version__, "threads": torch.get_num_threads(), "rows": rows},
            indent=2,
        )
        + "\n"
    )
    print(f"wrote {out}")
    if not all(r["same_kept"] for r in rows):
        sys.exit(1)


if __name__ == "__main__":
    main()
