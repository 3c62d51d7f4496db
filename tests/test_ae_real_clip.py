"""The autoencoder on real CLIP statistics: ViT-B/32 text embeddings of LVIS, COCO and ImageNet
class names (tests/real_clip.py; skipped with the reason when shared/ is absent).

An autoencoder trained on LVIS names must keep the COCO label (nearest COCO class name) of
held-out LVIS names, the PCA baseline likewise, and the fidelity check must stay quiet on text
like its training data and warn on image-like and planted features. Models are tiny (small
widths, few epochs, one torch thread) so that the file runs in well under a minute.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import real_clip as rc
from conftest import run_genls

pytestmark = pytest.mark.skipif(not rc.available(), reason=rc.missing_reason())

ENV = {"OMP_NUM_THREADS": "1"}
TINY = dict(latent_dim=16, encoder_dims=(128,), decoder_dims=(128,), batch_size=64, lr=2e-3)


@pytest.fixture(scope="module")
def world(tmp_path_factory):

    from genls_cli.ae.config import TrainConfig
    from genls_cli.ae.data import scan_scenes
    from genls_cli.ae.synthetic import make_manifold, scene_codes, write_feature_scene
    from genls_cli.ae.train import train_autoencoder

    root = tmp_path_factory.mktemp("real_clip")
    train, held = rc.lvis_split()
    image = rc.image_like(rc.load("imagenet"))
    planted = make_manifold(8, seed=0).features(scene_codes(300, 8, np.random.default_rng(3)))
    dirs = {
        "lvis": write_feature_scene(root / "train" / "lvis", train, 2),
        "lvis_val": write_feature_scene(root / "val" / "lvis_val", held, 1),
        "imagenet": write_feature_scene(root / "other" / "imagenet", rc.load("imagenet"), 1),
        "image": write_feature_scene(root / "image" / "train" / "image", image[:800], 2),
        "image_val": write_feature_scene(root / "image" / "val" / "image_val", image[800:], 1),
        "planted": write_feature_scene(root / "other" / "planted", planted, 1),
    }
    mlp = root / "mlp.safetensors"
    with torch_threads(1):
        cfg = TrainConfig(**TINY, epochs=12, seed=0)
        res = train_autoencoder(scan_scenes([dirs["lvis"]]), scan_scenes([dirs["lvis_val"]]), cfg, mlp)
    return {"root": root, "dirs": dirs, "mlp": mlp, "mlp_result": res, "held": held, "image": image}


class torch_threads:
    def __init__(self, n):
        self.n = n

    def __enter__(self):
        import torch

        self.old = torch.get_num_threads()
        torch.set_num_threads(self.n)

    def __exit__(self, *exc):
        import torch

        torch.set_num_threads(self.old)


def roundtrip(model, x):
    from genls_cli.models.autoencoder import decode, encode

    return rc.unit(decode(model, encode(model, x)))


def test_autoencoders_trained_on_lvis_keep_the_coco_labels_of_heldout_names(world):
    from genls_cli.ae.linear import pca_autoencoder
    from genls_cli.models.autoencoder import LanguageAutoencoder, load_autoencoder
    from genls_cli.models.feature_stats import Moments

    train, held, coco = rc.lvis_split()[0], world["held"], rc.load("coco")
    mom = Moments(512)
    mom.add(train.astype(np.float16).astype(np.float32))  # as the feature files store them
    kept, cos = {}, {}
    for k in (4, 16, 64):
        pca, _ = pca_autoencoder(mom, k)
        y = roundtrip(pca, held)
        # the reference: the projection onto the top-k eigenvectors of the second moment, by numpy
        w, v = np.linalg.eigh(mom.second_moment())
        u = v[:, ::-1][:, :k]
        assert np.abs(y - rc.unit(held @ u @ u.T)).max() < 1e-4
        kept[k], cos[k] = rc.labels_kept(held, y, coco), float((held * y).sum(1).mean())
    assert kept[4] < kept[16] < kept[64] and cos[4] < cos[16] < cos[64]
    assert kept[16] > 0.3 and kept[64] > 0.6  # chance: one of 80 classes (measured 0.45 and 0.77)
    mlp, _ = load_autoencoder(world["mlp"])
    y = roundtrip(mlp, held)
    assert rc.labels_kept(held, y, coco) > 0.3 and (held * y).sum(1).mean() > 0.85
    untrained = LanguageAutoencoder(**{k: v for k, v in TINY.items() if k.endswith("dim") or k.endswith("dims")})
    assert rc.labels_kept(held, roundtrip(untrained, held), coco) < 0.1  # what training bought


def fidelity_of(proc):
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)["fidelity"]


def test_fidelity_warns_out_of_domain_and_stays_quiet_in_domain(world, tmp_path):
    from genls_cli.ae.data import scan_scenes
    from genls_cli.ae.fidelity import scenes_fidelity
    from genls_cli.models.ae_file import read_feature_stats
    from genls_cli.models.autoencoder import load_autoencoder

    d = world["dirs"]
    pca = tmp_path / "pca.safetensors"
    proc = run_genls("ae-pretrain", d["lvis"], "--method", "pca", "-o", pca, "--json", env=ENV)
    assert proc.returncode == 0 and "principal subspace of 1000 features" in proc.stderr, proc.stderr
    scenes = [d["lvis_val"], d["imagenet"], d["image_val"], d["planted"]]
    verdicts = {}
    for ae in (pca, world["mlp"]):
        proc = run_genls("ae-eval", ae, *scenes, "--json", env=ENV)
        fid = fidelity_of(proc)
        verdicts[ae.name] = {name: doc["ok"] for name, doc in fid["scenes"].items()}
        warnings = [line for line in proc.stderr.splitlines() if line.startswith("warning:")]
        assert len(warnings) == 1 and "--method pca" in warnings[0] and "--init" in warnings[0], proc.stderr
        assert not fid["ok"] and fid["message"] in warnings[0]
        # the same numbers through the library, and the domain check agrees before anything is encoded
        model, _ = load_autoencoder(ae)
        lib = scenes_fidelity(model, scan_scenes(scenes), read_feature_stats(ae))
        for name, doc in fid["scenes"].items():
            assert doc["cosine"] == pytest.approx(lib["scenes"][name]["cosine"], abs=1e-6)
        assert lib["scenes"]["lvis_val"]["outside_excess"] < 0.3 < 0.6 < lib["scenes"]["image_val"]["outside_excess"]
    expected = {"lvis_val": True, "imagenet": True, "image_val": False, "planted": False}
    assert verdicts == {"pca.safetensors": expected, "mlp.safetensors": expected}


def test_init_continues_from_a_pretrained_autoencoder_and_records_its_lineage(world, tmp_path):
    from genls_cli.ae.config import TrainConfig
    from genls_cli.ae.data import scan_scenes
    from genls_cli.ae.fidelity import measure_fidelity
    from genls_cli.ae.train import train_autoencoder
    from genls_cli.models.ae_file import read_feature_stats
    from genls_cli.models.autoencoder import autoencoder_sha256, load_autoencoder

    d = world["dirs"]
    out = tmp_path / "init.safetensors"
    proc = run_genls(
        "ae-pretrain", d["image"], "--init", world["mlp"], "--epochs", "3", "--batch-size", "64",
        "--latent-dim", "32", "--val-scenes", d["image_val"], "-o", out, "--json", env=ENV,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["latent_dim"] == 16
    model, meta = load_autoencoder(out)
    parent, pmeta = load_autoencoder(world["mlp"])
    assert meta["lineage"]["parent_sha256"] == autoencoder_sha256(world["mlp"]) == pmeta["weights_sha256"]
    assert meta["architecture"] == pmeta["architecture"] and model.latent_dim == 16  # the file's, not the flag's
    # the statistics of all the data it has seen: the parent's 1000 LVIS names and the 800 new rows
    assert read_feature_stats(out).rows == 1800 == meta["training"]["features_seen"]
    image_val = world["image"][800:]
    before = measure_fidelity(parent, {"s": image_val}, read_feature_stats(world["mlp"]))
    after = measure_fidelity(model, {"s": image_val}, read_feature_stats(out))
    assert not before["ok"] and after["ok"]
    with torch_threads(1):  # the same 3 epochs from a random start keep fewer neighbours
        # (a residual model from scratch starts at the new data's own PCA: the benchmark compares
        # it with --init, README "Autoencoder fidelity")
        cfg = TrainConfig(**TINY, epochs=3, seed=0, residual=False)
        train_autoencoder(scan_scenes([d["image"]]), scan_scenes([d["image_val"]]), cfg, tmp_path / "s.safetensors")
    scratch, _ = load_autoencoder(tmp_path / "s.safetensors")
    assert after["neighbours_kept"] > measure_fidelity(scratch, {"s": image_val})["neighbours_kept"] + 0.05


def test_ae_pretrain_trains_on_500_features_with_the_default_batch(world, tmp_path):
    from genls_cli.ae.config import TrainConfig
    from genls_cli.ae.synthetic import write_feature_scene
    from genls_cli.ae.train import MIN_STEPS_PER_EPOCH, auto_epochs

    scene = write_feature_scene(tmp_path / "small", world["held"].repeat(3, 0)[:500], 2)
    out = tmp_path / "ae.safetensors"
    proc = run_genls("ae-pretrain", scene, "-o", out, "--epochs", "2", "--json", env=ENV)  # the default batch 4096
    assert proc.returncode == 0, proc.stderr
    tr = json.loads(run_genls("ae-info", out, "--json", env=ENV).stdout)["training"]
    kept = 500 - tr["validation_features"]  # the default validation share holds out about 10%
    assert 30 <= tr["validation_features"] <= 70 and tr["validation_share"] == 0.1
    batch = kept // MIN_STEPS_PER_EPOCH
    assert f"batch 4096 is more than the training features allow; using {batch} (16 steps per epoch)" in proc.stderr
    assert tr["batch_size"] == batch and tr["batch_size_requested"] == 4096
    assert tr["steps_per_epoch"] == 16 and tr["epochs_run"] == 2
    # the default (auto) epochs: a step budget for a small corpus, the old 100 for a large one
    default = TrainConfig()
    assert auto_epochs(default, 16) == (500, 50)
    assert auto_epochs(default, 244) == (100, 10)  # a million features at batch 4096
    assert auto_epochs(replace(default, epochs=7), 16) == (7, 10)
    # --init: the same epochs (its fixed 100 left the memorising regime 6.5 points short), the
    # patience as given (the parent is a solution: start_patience covers beating it)
    assert auto_epochs(replace(default, init="parent.safetensors"), 16) == (500, 10)
    assert auto_epochs(replace(default, init="parent.safetensors"), 244) == (100, 10)
