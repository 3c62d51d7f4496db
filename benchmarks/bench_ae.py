"""Autoencoder throughput: training samples/s at batch 4096, the streamed ae-pretrain loop, encode/decode.

Reference row: a training step at LangSplat's per-scene batch size (64) with the same model; every
other row's ratio is to it, measured in the same run on the same threads.

    python benchmarks/bench_ae.py [--threads N] [--device cpu|cuda] [-o bench_ae.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402


def unit_rows(n: int, seed: int = 0) -> torch.Tensor:
    x = torch.from_numpy(np.random.default_rng(seed).standard_normal((n, 512)).astype(np.float32))
    return x / x.norm(dim=1, keepdim=True)


def bench_train_step(batch: int, norm: str, device: str, seconds: float) -> dict:
    from genls_cli.ae.train import loss_terms
    from genls_cli.models.autoencoder import LanguageAutoencoder

    torch.manual_seed(0)
    model = LanguageAutoencoder(norm=norm).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    data = unit_rows(max(batch * 4, 8192)).to(device)

    def step(i: int) -> None:
        x = data[(i * batch) % (len(data) - batch + 1) :][:batch]
        recon, _ = model(x)
        loss = loss_terms(recon, x, "l1", 0.1)[0].mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return _timed(step, batch, device, seconds)


def bench_api(fn_name: str, device: str, seconds: float, n: int = 65536) -> dict:
    from genls_cli.models import autoencoder as ae

    model = ae.LanguageAutoencoder().to(device).eval()
    x = unit_rows(n).to(device)
    if fn_name == "decode":
        x = ae.encode(model, x)
    fn = getattr(ae, fn_name)
    return _timed(lambda i: fn(model, x), n, device, seconds)


def _timed(step, rows_per_call: int, device: str, seconds: float) -> dict:
    for i in range(3):
        step(i)
    _sync(device)
    calls, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or calls < 3:
        step(calls)
        calls += 1
        if device.startswith("cuda") and calls % 10 == 0:
            _sync(device)
    _sync(device)
    dt = time.perf_counter() - t0
    return {"samples_per_s": calls * rows_per_call / dt, "calls": calls, "seconds": dt}


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def bench_pipeline(device: str, epochs: int = 2) -> dict:
    """The real ae-pretrain loop from NPZ files: streaming, shuffling, held-out evaluation, checkpoints."""
    from genls_cli.ae.config import TrainConfig
    from genls_cli.ae.data import scan_scenes
    from genls_cli.ae.distributed import Dist
    from genls_cli.ae.synthetic import write_synthetic_scenes
    from genls_cli.ae.train import train_autoencoder

    with tempfile.TemporaryDirectory() as tmp:
        train = write_synthetic_scenes(tmp, 8, intrinsic_dim=8, images=8, masks_per_image=512)
        val = write_synthetic_scenes(tmp, 1, intrinsic_dim=8, images=4, masks_per_image=512, seed=1, prefix="val")
        cfg = TrainConfig(epochs=epochs, batch_size=4096, buffer_rows=16384)  # pool < data: really streamed
        t0 = time.perf_counter()
        res = train_autoencoder(
            scan_scenes(train),
            scan_scenes(val),
            cfg,
            Path(tmp) / "ae.safetensors",
            dist=Dist(device=torch.device(device)),
        )
        wall = time.perf_counter() - t0
    return {
        "samples_per_s": res.samples_per_s,
        "wall_s": wall,
        "epochs": epochs,
        "training_rows": 8 * 8 * 512,
        "heldout_cosine": res.heldout["cosine"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--seconds", type=float, default=3.0, help="time per row")
    ap.add_argument("-o", "--output", default="bench_ae.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    rows = []

    def add(name: str, r: dict) -> None:
        rows.append({"case": name, **r})
        print(f"  {name}: {r['samples_per_s']:,.0f} samples/s", file=sys.stderr, flush=True)

    add(
        "train step, batch 64 (LangSplat per-scene; reference)",
        bench_train_step(64, "layer", args.device, args.seconds),
    )
    add("train step, batch 4096, LayerNorm (default)", bench_train_step(4096, "layer", args.device, args.seconds))
    add("train step, batch 4096, BatchNorm", bench_train_step(4096, "batch", args.device, args.seconds))
    add("ae-pretrain loop from NPZ, batch 4096 (streamed)", bench_pipeline(args.device))
    add("encode 65536 rows", bench_api("encode", args.device, args.seconds))
    add("decode 65536 rows", bench_api("decode", args.device, args.seconds))
    ref = rows[0]["samples_per_s"]
    for r in rows:
        r["ratio_to_reference"] = r["samples_per_s"] / ref

    print(
        f"\ngenls autoencoder (512-256-128-64-32-16, decoder 16-...-512), device {args.device}, "
        f"{args.threads} thread(s), {platform.processor() or platform.machine()}"
    )
    print(f"{'case':<54} {'samples/s':>12} {'x ref':>7}")
    for r in rows:
        print(f"{r['case']:<54} {r['samples_per_s']:>12,.0f} {r['ratio_to_reference']:>7.2f}")
    doc = {
        "benchmark": "bench_ae",
        "device": args.device,
        "threads": args.threads,
        "torch": torch.__version__,
        "machine": platform.machine(),
        "rows": rows,
    }
    Path(args.output).write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
