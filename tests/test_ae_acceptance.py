"""Acceptance of the generalized autoencoder on features lying on a known 8-dim manifold.

One synthetic data set (6 training scenes, 2 held-out scenes, d* = 8) and one ae-ablate run are
shared by the three checks: saturation of the ablation at k = d*, cross-scene generalization
against a per-scene autoencoder, and a 2-process torchrun run against the 1-process k = 16 run.
Every metric the tests rely on is recomputed here from the checkpoints and the feature files.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, run_genls

from genls_cli.ae.synthetic import write_synthetic_scenes
from genls_cli.formats.features import read_features
from genls_cli.models.autoencoder import decode, encode, load_autoencoder

D_STAR = 8
DIMS = [1, 2, 4, 8, 16, 32]
ENV = {"OMP_NUM_THREADS": "1"}
# small widths and few epochs so that six trainings fit the test budget on two shared cores
TRAIN = ["--encoder-dims", "128", "--decoder-dims", "128", "--epochs", "12", "--batch-size", "256", "--lr", "2e-3"]
# the paper's ablation is of its plain MLP: a residual one keeps gaining MSE beyond d* through its
# linear map (at k >= the span of the features PCA alone is exact), as it should
ABLATE = [*TRAIN, "--no-residual"]


def scene_rows(scene_dir: Path) -> np.ndarray:
    files = sorted((scene_dir / "language_features").glob("*.npz"))
    x = np.concatenate([read_features(f).features.astype(np.float32) for f in files])
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def metrics(checkpoint: Path, x: np.ndarray) -> tuple[float, float]:
    """(MSE, mean cosine) of a checkpoint on features x, computed here."""
    model, _ = load_autoencoder(checkpoint)
    y = decode(model, encode(model, x))
    cos = (x * y).sum(1) / np.linalg.norm(x, axis=1) / np.linalg.norm(y, axis=1)
    return float(((x - y) ** 2).mean()), float(cos.mean())


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("manifold8")
    train = write_synthetic_scenes(root, 6, intrinsic_dim=D_STAR, images=4, masks_per_image=250, seed=0)
    val = write_synthetic_scenes(
        root / "heldout", 2, intrinsic_dim=D_STAR, images=4, masks_per_image=250, seed=1, prefix="val"
    )  # held-out scenes in their own folder
    return root, train, val


@pytest.fixture(scope="module")
def ablation(data):
    root, train, val = data
    out = root / "ablation"
    proc = run_genls(
        "ae-ablate",
        *train,
        "--val-scenes",
        val[0],
        "--val-scenes",
        val[1],
        "--dims",
        ",".join(map(str, DIMS)),
        "-o",
        out,
        *ABLATE,
        "--json",
        env=ENV,
    )
    assert proc.returncode == 0, proc.stderr
    return out, json.loads(proc.stdout), proc.stderr


def test_ablation_rises_then_saturates_at_the_intrinsic_dim(data, ablation):
    _, _, val = data
    out, doc, stderr = ablation
    held = np.concatenate([scene_rows(v) for v in val])
    rows = {r["latent_dim"]: r for r in doc["rows"]}
    assert sorted(rows) == DIMS
    mse, cos = {}, {}
    for k in DIMS:  # the reported held-out numbers are what the checkpoints really do
        mse[k], cos[k] = metrics(out / f"ae_k{k}.safetensors", held)
        assert rows[k]["heldout_cosine"] == pytest.approx(cos[k], abs=1e-4)
        assert rows[k]["heldout_mse"] == pytest.approx(mse[k], rel=1e-3)
    print("\nk, held-out MSE, cosine:", [(k, f"{mse[k]:.3e}", round(cos[k], 4)) for k in DIMS])
    below = [k for k in DIMS if k <= D_STAR]
    for a, b in zip(below, below[1:]):  # rising (cosine) and falling (MSE) up to d*
        assert cos[b] > cos[a] + 0.02, (a, b, cos)
        assert mse[b] < 0.9 * mse[a], (a, b, mse)
    above = [k for k in DIMS if k >= D_STAR]
    assert cos[D_STAR] > 0.95
    assert max(cos[k] for k in above) - cos[D_STAR] < 0.1 * (cos[D_STAR] - cos[D_STAR // 2])  # saturated
    assert max(cos[k] for k in above) - min(cos[k] for k in above) < 0.01
    assert min(mse[k] for k in above) > 0.5 * mse[D_STAR]  # MSE flattens too: no large gain beyond d*
    assert doc["knee"] == D_STAR
    # the written artefacts
    with open(out / "ablation.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [int(r["latent_dim"]) for r in table] == DIMS
    assert [float(r["heldout_cosine"]) for r in table] == [rows[k]["heldout_cosine"] for k in DIMS]
    assert [r["knee"] for r in table] == [str(k == D_STAR) for k in DIMS]
    assert json.loads((out / "ablation.json").read_text())["knee"] == D_STAR
    png = (out / "ablation.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    h, w = matplotlib.image.imread(str(out / "ablation.png")).shape[:2]
    assert w > 2 * h > 300
    assert "knee" in stderr


def test_pretrained_autoencoder_generalizes_to_an_unseen_scene(data, ablation):
    root, _, val = data
    out, _, _ = ablation
    unseen = val[0]
    # LangSplat's way: an autoencoder trained on the scene itself (given more steps than the
    # generalized one: small batches, more epochs)
    own = root / "own.safetensors"
    proc = run_genls(
        "ae-pretrain", unseen, "-o", own, "--latent-dim", "16", *TRAIN, "--batch-size", "64", "--epochs", "40", env=ENV
    )
    assert proc.returncode == 0, proc.stderr
    x = scene_rows(unseen)
    _, cos_own = metrics(own, x)
    _, cos_gen = metrics(out / "ae_k16.safetensors", x)  # never saw this scene
    print(f"\nunseen scene cosine: generalized {cos_gen:.4f}, own-scene {cos_own:.4f}, gap {cos_own - cos_gen:+.4f}")
    assert cos_own > 0.95  # the per-scene reference is itself a good autoencoder
    assert cos_gen >= cos_own - 0.02


def _torchrun() -> str | None:
    sibling = Path(sys.executable).parent / "torchrun"
    return str(sibling) if sibling.exists() else shutil.which("torchrun")


def test_torchrun_two_processes_match_one_process(data, ablation):
    torchrun = _torchrun()
    if torchrun is None:
        pytest.skip("torchrun is not installed")
    root, train, val = data
    out, doc, _ = ablation
    one = next(r for r in doc["rows"] if r["latent_dim"] == 16)  # the same flags, one process
    ddp = root / "ddp.safetensors"
    env = {**os.environ, **ENV, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run(
        [
            torchrun,
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "genls_cli",
            "ae-pretrain",
            *map(str, train),
            "--val-scenes",
            str(val[0]),
            "--val-scenes",
            str(val[1]),
            "-o",
            str(ddp),
            "--latent-dim",
            "16",
            *ABLATE,  # the one-process run's flags
            "--device",
            "cpu",
            "--json",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout)  # one JSON document: only rank 0 prints
    assert res["world_size"] == 2
    _, meta = load_autoencoder(ddp)
    assert meta["training"]["world_size"] == 2 and meta["training"]["finished"]
    assert meta["training"]["steps_per_epoch"] == 6000 // 256  # the global batch is the same
    held = np.concatenate([scene_rows(v) for v in val])
    mse2, cos2 = metrics(ddp, held)
    mse1, cos1 = metrics(out / "ae_k16.safetensors", held)
    assert res["heldout"]["cosine"] == pytest.approx(cos2, abs=1e-4)
    assert one["heldout_cosine"] == pytest.approx(cos1, abs=1e-4)
    print(f"\nheld-out: 1 process cos {cos1:.4f} mse {mse1:.3e}; 2 processes cos {cos2:.4f} mse {mse2:.3e}")
    assert abs(cos2 - cos1) < 0.01
    assert 0.8 < mse2 / mse1 < 1.25
