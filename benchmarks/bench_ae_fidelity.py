"""The autoencoder on real CLIP features: MLP vs PCA over k, and the fidelity cases of issue 21.

Real OpenAI CLIP ViT-B/32 text embeddings (``../shared/data/clip_text``, README there; ViT-B/16
sets are not used): 1203 LVIS names, "a {name}", split by name into 1000 training and 203
held-out names; 1000 ImageNet class embeddings (80-template means) and 80 COCO names. Labels
kept: the share of rows whose nearest COCO class name (argmax of the dot product) is the same for
the feature and its reconstruction. Image-like features: ``tests/real_clip.image_like`` of the
ImageNet embeddings (a modality gap and a rotation, the LVIS training mean as centre; 800
training, 200 held-out rows), labelled against the COCO names moved by the same map.

Adapting (issue 21's out-of-domain goal): ``ae-pretrain --init`` from the generalized
autoencoder on the 200 held-out image-like features themselves, against the per-scene autoencoder
trained from scratch on them, both scored on those rows (labels kept, cosine, epochs to the best,
wall seconds).

Every number comes from the genls CLI (ae-ablate, ae-pretrain, ae-eval) run here; labels kept
are computed from the checkpoints it wrote. Usage::

    python benchmarks/bench_ae_fidelity.py [--dims 4,8,16,32,64] [--out DIR] [-- TRAINING FLAGS]
    python benchmarks/bench_ae_fidelity.py --calibrate AE.safetensors ...   # the thresholds' data

Prints a JSON document (and writes it to DIR/result.json); README, "Autoencoder fidelity".
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import real_clip as rc  # noqa: E402


def genls(*args, timeout=7200) -> tuple[dict, float, str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "genls_cli", *map(str, args), "--json"],
        capture_output=True,
        text=True,
        env=env,
        timeout=timeout,
    )
    if proc.returncode:
        raise SystemExit(f"genls {' '.join(map(str, args))} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout), time.perf_counter() - t0, proc.stderr


def kept_and_cosine(ckpt: Path, x: np.ndarray, bank: np.ndarray) -> dict:
    from genls_cli.models.autoencoder import decode, encode, load_autoencoder

    model, meta = load_autoencoder(ckpt)
    y = rc.unit(decode(model, encode(model, x)))
    return {
        "labels_kept": rc.labels_kept(x, y, bank),
        "cosine": float((x * y).sum(1).mean()),
        "epochs_run": meta.get("training", {}).get("epochs_run"),
        "best_epoch": meta.get("training", {}).get("best_epoch"),
    }


def calibrate(checkpoints) -> None:
    """The fidelity measures of each autoencoder (trained on the LVIS training names) on its own
    domain (held-out LVIS names, ImageNet and COCO class embeddings) and outside it (image-like
    features, planted features of genls's synthetic manifold, random unit vectors)."""
    from genls_cli.ae.fidelity import measure_fidelity
    from genls_cli.ae.synthetic import make_manifold, scene_codes
    from genls_cli.models.ae_file import read_feature_stats
    from genls_cli.models.autoencoder import load_autoencoder

    train, held = rc.lvis_split()
    inet = rc.load("imagenet")
    rng = np.random.default_rng(5)
    sets = {
        "held-out LVIS names": held,
        "ImageNet classes": inet,
        "COCO names": rc.load("coco"),
        "image-like": rc.image_like(inet, center=train.mean(0)),
        "image-like, half gap": rc.image_like(inet, gap=0.5, center=train.mean(0)),
        "planted": rc.unit(make_manifold(8, seed=0).features(scene_codes(1000, 8, rng))),
        "random": rc.unit(rng.standard_normal((1000, 512))),
    }
    doc = {}
    for p in checkpoints:
        model, _ = load_autoencoder(p)
        stats = read_feature_stats(p)
        for name, x in sets.items():
            f = measure_fidelity(model, {"s": x}, stats)
            lv = f["levels"]["s"]
            doc.setdefault(str(p), {})[name] = {
                k: round(lv[k], 3) for k in ("cosine", "neighbours_kept", "outside_excess") if lv[k] is not None
            } | {"ok": f["ok"]}
    print(json.dumps(doc, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dims", default="4,8,16,32,64")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--calibrate", nargs="+", type=Path, help="LVIS-trained autoencoders: their fidelity per set")
    ap.add_argument("train_flags", nargs="*", help="after --: flags for every MLP training (ae-ablate, ae-pretrain)")
    a = ap.parse_args()
    if not rc.available():
        raise SystemExit(rc.missing_reason())
    if a.calibrate:
        return calibrate(a.calibrate)
    from genls_cli.ae.synthetic import write_feature_scene

    out = a.out or Path(tempfile.mkdtemp(prefix="bench_ae_fidelity_"))
    flags = a.train_flags
    train, held = rc.lvis_split()
    coco, inet = rc.load("coco"), rc.load("imagenet")
    center = train.mean(0)
    image, image_coco = rc.image_like(inet, center=center), rc.image_like(coco, center=center)
    d = {
        "lvis": write_feature_scene(out / "text" / "train" / "lvis", train, 4),
        "lvis_val": write_feature_scene(out / "text" / "val" / "lvis_val", held, 1),
        "image": write_feature_scene(out / "image" / "train" / "image", image[:800], 4),
        "image_val": write_feature_scene(out / "image" / "val" / "image_val", image[800:], 1),
    }
    doc: dict = {"cpu": platform.processor() or platform.machine(), "train_flags": flags, "commands": {}}

    # 1. MLP vs PCA over k, on held-out LVIS names
    cmd = ["ae-ablate", d["lvis"], "--val-scenes", d["lvis_val"], "--dims", a.dims, "-o", out / "ablation", *flags]
    abl, secs, _ = genls(*cmd)
    doc["commands"]["ablation"] = "genls " + " ".join(map(str, cmd))
    doc["ablation"] = [
        {
            "k": r["latent_dim"],
            "mlp_cosine": r["heldout_cosine"],
            "pca_cosine": r["pca_heldout_cosine"],
            "mlp_neighbours_kept": r["heldout_neighbours_kept"],
            "pca_neighbours_kept": r["pca_heldout_neighbours_kept"],
            "mlp_labels_kept": kept_and_cosine(Path(r["checkpoint"]), held, coco)["labels_kept"],
            "pca_labels_kept": kept_and_cosine(Path(r["pca_checkpoint"]), held, coco)["labels_kept"],
            "mlp_epochs": f"{r['best_epoch']}/{r['epochs_run']}",
        }
        for r in abl["rows"]
    ]
    doc["ablation_seconds"] = round(secs, 1)

    # 2. the fidelity cases at k = 16
    general = out / "ablation" / "ae_k16.safetensors"
    pca = out / "ablation" / "pca_k16.safetensors"
    per_scene = out / "per_scene_text.safetensors"
    _, t_text, _ = genls("ae-pretrain", d["lvis_val"], "-o", per_scene, *flags)
    per_image = out / "per_scene_image.safetensors"
    _, t_img, _ = genls("ae-pretrain", d["image_val"], "-o", per_image, *flags)
    cases = {}
    for name, ckpt, scene, x, bank in (
        ("generalized AE, in domain (trained on the other LVIS names)", general, "lvis_val", held, coco),
        ("per-scene AE (trained on the held-out names themselves)", per_scene, "lvis_val", held, coco),
        ("PCA-16 fitted on the training names", pca, "lvis_val", held, coco),
        ("generalized AE on image-like features (out of domain)", general, "image_val", image[800:], image_coco),
        ("PCA-16 on image-like features (out of domain)", pca, "image_val", image[800:], image_coco),
        (
            "per-scene AE on the image-like held-out features themselves",
            per_image,
            "image_val",
            image[800:],
            image_coco,
        ),
    ):
        ev, _, err = genls("ae-eval", ckpt, d[scene])
        f = ev["fidelity"]["scenes"][scene]
        cases[name] = {
            **kept_and_cosine(ckpt, x, bank),
            "fidelity_ok": f["ok"],
            "neighbours_kept": f["neighbours_kept"],
            "outside_share": f["outside_share"],
            "warning_on_stderr": any(line.startswith("warning:") for line in err.splitlines()),
        }
    doc["cases"] = cases
    doc["per_scene_seconds"] = {"text": round(t_text, 1), "image": round(t_img, 1)}

    # 3. adapting to the new scene: --init from the generalized AE on the 200 image-like features
    # against the per-scene AE trained from scratch on them, both scored on those same rows
    adapt = out / "adapt_image.safetensors"
    cmd = ["ae-pretrain", d["image_val"], "--init", general, "-o", adapt, *flags]
    _, t_adapt, _ = genls(*cmd)
    doc["adapt"] = {
        "per-scene AE from scratch": {
            **kept_and_cosine(per_image, image[800:], image_coco),
            "seconds": round(t_img, 1),
        },
        "--init generalized AE": {**kept_and_cosine(adapt, image[800:], image_coco), "seconds": round(t_adapt, 1)},
        "command": "genls " + " ".join(map(str, cmd)),
    }

    # 4. remedies on the image-like domain: --init from the generalized AE vs scratch, and PCA
    remedies = {}
    for name, extra in (("--init generalized AE", ["--init", general]), ("from scratch", [])):
        ckpt = out / f"remedy_{'init' if extra else 'scratch'}.safetensors"
        cmd = ["ae-pretrain", d["image"], "--val-scenes", d["image_val"], "-o", ckpt, *extra, *flags]
        _, secs, _ = genls(*cmd)
        remedies[name] = {**kept_and_cosine(ckpt, image[800:], image_coco), "seconds": round(secs, 1)}
        remedies[name]["command"] = "genls " + " ".join(map(str, cmd))
    ckpt = out / "remedy_pca.safetensors"
    _, secs, _ = genls("ae-pretrain", d["image"], "--method", "pca", "-o", ckpt)
    remedies["--method pca"] = {**kept_and_cosine(ckpt, image[800:], image_coco), "seconds": round(secs, 1)}
    doc["remedies"] = remedies
    text = json.dumps(doc, indent=2)
    (out / "result.json").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
