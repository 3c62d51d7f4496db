"""Feature streaming, the training loop (metrics, checkpoints, resume) and ae-pretrain's input errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from conftest import assert_one_line_error, run_genls

from genls_cli.ae.ablate import knee, widen
from genls_cli.ae.data import FeatureFile, partition, read_rows, scan_scene, scan_scenes, shuffled_batches
from genls_cli.ae.synthetic import make_manifold, write_synthetic_scenes
from genls_cli.ae.train import TrainConfig, loss_terms, resume_path, train_autoencoder
from genls_cli.errors import GenlsError
from genls_cli.formats.features import make_features, read_features, write_features
from genls_cli.models.autoencoder import decode, encode, load_autoencoder

THREADS = {"OMP_NUM_THREADS": "1"}
SMALL = ["--encoder-dims", "64", "--decoder-dims", "64", "--batch-size", "128", "--lr", "2e-3", "--no-residual"]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    train = write_synthetic_scenes(root, 3, intrinsic_dim=4, images=3, masks_per_image=100)
    val = write_synthetic_scenes(
        root / "heldout", 1, intrinsic_dim=4, images=2, masks_per_image=100, seed=5, prefix="val"
    )  # held-out scenes in their own folder
    return train, val


def scene_rows(scene_dir):
    files = sorted((scene_dir / "language_features").glob("*.npz"))
    x = np.concatenate([read_features(f).features.astype(np.float32) for f in files])
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def numpy_metrics(model, x):
    """Held-out metrics recomputed outside the training code."""
    y = decode(model, encode(model, x))
    cos = (x * y).sum(1) / np.linalg.norm(x, axis=1) / np.linalg.norm(y, axis=1)
    return float(((x - y) ** 2).mean()), float(cos.mean())


# ----------------------------------------------------------------------------- closed forms


def test_loss_terms_closed_form():
    d = 512
    x = torch.zeros(2, d)
    x[:, 0] = 1
    r = torch.zeros(2, d)
    r[0, 0] = r[0, 1] = 1 / math.sqrt(2)  # 45 degrees from x
    r[1, 0] = 1  # exact
    s = 1 / math.sqrt(2)
    l1, mse, cos = loss_terms(r, x, "l1", 0.5)
    torch.testing.assert_close(cos, torch.tensor([s, 1.0]))
    torch.testing.assert_close(mse, torch.tensor([((1 - s) ** 2 + s**2) / d, 0.0]))
    torch.testing.assert_close(l1, torch.tensor([((1 - s) + s) / d + 0.5 * (1 - s), 0.0]))
    l2, _, _ = loss_terms(r, x, "l2", 0.0)
    torch.testing.assert_close(l2, mse)
    # for unit vectors the per-dim MSE is (2 - 2 cos) / D
    torch.testing.assert_close(mse[0], torch.tensor((2 - 2 * s) / d))


def test_knee_rule_and_widening():
    assert knee([1, 2, 4, 8, 16, 32], [0.3, 0.5, 0.8, 0.977, 0.985, 0.986], eps=0.01) == 8
    assert knee([1, 2, 4, 8, 16, 32], [0.3, 0.5, 0.8, 0.96, 0.985, 0.986], eps=0.01) == 16
    assert knee([4, 8], [0.9, 0.85], eps=0.01) == 4  # the best need not be the largest k
    assert widen((256, 128, 64, 32), 64) == (256, 128, 64, 64)


# ----------------------------------------------------------------------------- data


def test_scan_reads_headers_and_accepts_langsplat_files(tmp_path, scenes):
    train, _ = scenes
    s = scan_scene(train[0])
    assert s.name == "scene000" and s.rows == 300 and len(s.files) == 3
    assert scan_scene(train[0] / "language_features").path == s.path
    # the same features exported as LangSplat _f.npy (float32) read back as the same rows
    lang = tmp_path / "lang" / "language_features"
    lang.mkdir(parents=True)
    for i, f in enumerate(s.files):
        np.save(lang / f"frame_{i:05d}_f.npy", read_features(f.path).features.astype(np.float32))
    ls = scan_scene(tmp_path / "lang")
    assert ls.rows == 300 and {f.kind for f in ls.files} == {"langsplat"} and ls.name == "lang"
    for a, b in zip(s.files, ls.files):
        np.testing.assert_array_equal(read_rows(a), read_rows(b))


def test_read_rows_normalises_and_rejects_bad_rows(tmp_path):
    p = tmp_path / "s" / "language_features"
    p.mkdir(parents=True)
    x = np.random.default_rng(0).standard_normal((5, 512)).astype(np.float32) * 3
    np.save(p / "a_f.npy", x)
    rows = read_rows(scan_scene(p).files[0]).astype(np.float32)
    np.testing.assert_allclose(rows, x / np.linalg.norm(x, axis=1, keepdims=True), atol=1e-3)
    x[3, 7] = np.nan
    np.save(p / "a_f.npy", x)
    with pytest.raises(GenlsError, match="row 3"):
        read_rows(scan_scene(p).files[0])
    x[3, 7] = 0
    x[1] = 0
    np.save(p / "a_f.npy", x)
    with pytest.raises(GenlsError, match="all zeros.*row 1"):
        read_rows(scan_scene(p).files[0])


def test_partition_balances_rows():
    files = [FeatureFile(None, "npz", r, 512) for r in [100, 90, 80, 30, 30, 20, 10, 5]]
    shards = partition(files, 2, seed=0)
    assert sorted(i for s in shards for i in s) == list(range(8))
    loads = [sum(files[i].rows for i in s) for s in shards]
    assert abs(loads[0] - loads[1]) <= 10  # 365 rows: best split 183 / 182
    assert partition(files, 2, seed=0) == shards


def test_shuffled_batches_stream_within_the_memory_bound():
    file_rows, n_files, batch, buffer = 30, 10, 16, 100
    data = [np.arange(i * file_rows, (i + 1) * file_rows, dtype=np.float16)[:, None] for i in range(n_files)]
    loaded = []

    def load(i):
        loaded.append(i)
        return data[i]

    steps = (file_rows * n_files) // batch
    seen, resident_max, out_rows = [], 0, 0
    rng = np.random.default_rng(0)
    for b in shuffled_batches(load, list(range(n_files)), batch, steps, buffer, rng):
        assert b.shape == (batch, 1)
        out_rows += batch
        resident_max = max(resident_max, len(loaded) * file_rows - out_rows + batch)
        seen.extend(int(v) for v in b[:, 0])
    assert len(seen) == steps * batch and len(set(seen)) == len(seen)  # no row twice in an epoch
    assert resident_max <= buffer + file_rows + batch  # never the whole data set at once
    assert len(loaded) == n_files
    assert seen != sorted(seen)  # shuffled
    # fewer steps than the data allows: stops early, reads no more than needed
    loaded.clear()
    assert len(list(shuffled_batches(load, list(range(n_files)), batch, 2, buffer, rng))) == 2
    assert len(loaded) * file_rows < buffer + file_rows + 1


# ----------------------------------------------------------------------------- training


def _cfg(**kw):
    """The plain MLP (the mechanics of training; the residual default's own are tests/test_ae_residual.py)."""
    base = dict(
        latent_dim=4, encoder_dims=(64,), decoder_dims=(64,), batch_size=128, lr=2e-3, epochs=4, seed=0, residual=False
    )
    base.update(kw)
    return TrainConfig(**base)


def test_training_reports_true_heldout_metrics_and_is_deterministic(tmp_path, scenes):
    train, val = scenes
    tr, va = scan_scenes(train), scan_scenes(val)
    out = tmp_path / "ae.safetensors"
    res = train_autoencoder(tr, va, _cfg(), out)
    model, meta = load_autoencoder(out)
    mse, cos = numpy_metrics(model, scene_rows(val[0]))
    assert res.heldout["cosine"] == pytest.approx(cos, abs=1e-4)
    assert res.heldout["mse"] == pytest.approx(mse, rel=1e-3)
    assert meta["metrics"]["heldout"]["cosine"] == res.heldout["cosine"]
    assert res.heldout["features"] == 200 and res.train["features"] == (900 // 128) * 128  # whole batches
    t = meta["training"]
    assert [s["name"] for s in t["scenes"]] == ["scene000", "scene001", "scene002"]
    assert [s["features"] for s in t["scenes"]] == [300, 300, 300] and t["features"] == 900
    assert t["heldout_scenes"][0]["name"] == "val000" and t["heldout_features"] == 200
    assert t["finished"] and t["epochs_run"] == 4 and len(meta["history"]) == 4
    assert not resume_path(out).exists()
    # better than the untrained model it started from, and the same again with the same seed
    assert res.history[-1]["heldout"]["cosine"] > res.history[0]["heldout"]["cosine"]
    again = train_autoencoder(tr, va, _cfg(), tmp_path / "again.safetensors")
    assert again.weights_sha256 == res.weights_sha256


def test_early_stopping_keeps_the_best_epoch(tmp_path, scenes):
    train, val = scenes
    # a huge learning rate makes the held-out loss wander; patience 1 stops at the first miss
    res = train_autoencoder(
        scan_scenes(train), scan_scenes(val), _cfg(lr=0.3, epochs=30, patience=1), tmp_path / "ae.safetensors"
    )
    losses = [h["heldout"]["loss"] for h in res.history]
    best = int(np.argmin(losses))
    assert res.best_epoch == best + 1 and res.heldout["loss"] == min(losses)
    assert res.stopped_early and res.epochs_run == best + 2 < 30  # one miss after the best, then stop
    _, meta = load_autoencoder(tmp_path / "ae.safetensors")
    assert meta["metrics"]["heldout"]["loss"] == min(losses)


def test_interrupted_run_keeps_last_good_checkpoint_and_resumes_exactly(tmp_path, scenes):
    train, val = scenes
    tr, va = scan_scenes(train), scan_scenes(val)
    cfg = _cfg(epochs=3, patience=0)
    ref = train_autoencoder(tr, va, cfg, tmp_path / "ref.safetensors")

    out = tmp_path / "ae.safetensors"
    saved = {}

    def crash(event, **kw):
        if event == "epoch":
            saved[kw["epoch"]] = load_autoencoder(out)[1]["weights_sha256"]
        if event == "step" and kw["epoch"] == 1 and kw["step"] == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_autoencoder(tr, va, cfg, out, on_event=crash)
    model, meta = load_autoencoder(out)  # intact, the epoch-1 weights
    assert meta["weights_sha256"] == saved[1] and meta["training"]["finished"] is False
    assert resume_path(out).exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left
    # a different configuration may not continue this state
    with pytest.raises(GenlsError, match="different run.*lr"):
        train_autoencoder(tr, va, _cfg(epochs=3, patience=0, lr=1e-3), out, resume=True)
    # the CLI continues it and ends where the uninterrupted run ended
    proc = run_genls(
        "ae-pretrain",
        *train,
        "--val-scenes",
        val[0],
        "-o",
        out,
        "--latent-dim",
        "4",
        *SMALL,
        "--epochs",
        "3",
        "--patience",
        "0",
        "--resume",
        "--json",
        env=THREADS,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["resumed_from_epoch"] == 1 and doc["epochs_run"] == 3
    assert doc["weights_sha256"] == ref.weights_sha256
    assert not resume_path(out).exists()


# ----------------------------------------------------------------------------- CLI


def test_ae_pretrain_and_ae_eval_cli(tmp_path, scenes):
    train, val = scenes
    out = tmp_path / "ae.safetensors"
    proc = run_genls(
        "ae-pretrain",
        *train,
        "--val",
        val[0],
        "-o",
        out,
        "--latent-dim",
        "4",
        *SMALL,
        "--epochs",
        "2",
        "--json",
        env=THREADS,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)  # stdout holds the JSON document only
    assert doc["output"] == str(out) and doc["latent_dim"] == 4 and doc["world_size"] == 1
    assert "held-out scenes" in proc.stderr and "epoch   2" in proc.stderr
    model, meta = load_autoencoder(out)
    assert doc["weights_sha256"] == meta["weights_sha256"]
    proc = run_genls("ae-eval", out, val[0], train[1], "--json", env=THREADS)
    assert proc.returncode == 0, proc.stderr
    ev = json.loads(proc.stdout)
    for scene_dir, row in zip([val[0], train[1]], ev["scenes"]):
        mse, cos = numpy_metrics(model, scene_rows(scene_dir))
        assert row["cosine"] == pytest.approx(cos, abs=1e-4) and row["mse"] == pytest.approx(mse, rel=1e-3)
    assert ev["scenes"][0]["cosine"] == pytest.approx(doc["heldout"]["cosine"], abs=1e-6)


def test_ae_pretrain_input_errors(tmp_path, scenes):
    train, val = scenes
    out = tmp_path / "ae.safetensors"
    empty = tmp_path / "empty"
    empty.mkdir()
    narrow = tmp_path / "narrow"
    write_features(
        narrow / "language_features" / "a.npz",
        make_features(np.ones((4, 256), np.float32), np.zeros((4, 1, 1), np.int32)),
    )
    nan = tmp_path / "nan" / "language_features"
    nan.mkdir(parents=True)
    x = make_manifold(4).features(np.zeros((6, 4)))
    x[4, 0] = np.nan
    np.savez_compressed(nan / "a.npz", features=x.astype(np.float16), seg_maps=np.zeros((4, 1, 1), np.int32))

    def fails(*args, needles=()):
        proc = run_genls("ae-pretrain", "-o", out, *SMALL, "--epochs", "1", *args, env=THREADS)
        assert_one_line_error(proc, *needles)

    fails(empty, needles=("empty", "no feature files"))
    fails(tmp_path / "missing", needles=("not found",))
    fails(train[0], narrow, needles=("width 256", "expected 512"))
    fails(train[0], nan.parent, needles=("NaN", "row 4"))
    fails(train[0], "--val-scenes", nan.parent, needles=("NaN",))
    fails(train[0], train[1], "--val-scenes", train[1], needles=("both a training and a validation",))
    fails(train[0], train[0] / "language_features", needles=("given twice",))
    fails(train[0], "--loss", "huber", needles=("--loss huber",))
    assert not out.exists()
