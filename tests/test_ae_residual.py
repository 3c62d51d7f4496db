"""The residual autoencoder (ae-pretrain's default): the PCA map plus MLPs, starting at PCA's
solution; its file read by both runtimes (the numpy decoder folds it into a plain chain); the
validation share; and, on real CLIP text embeddings, the default model against PCA-16."""

from __future__ import annotations

import json

import numpy as np
import pytest
import real_clip as rc
import torch
from conftest import run_genls

from genls_cli.ae.config import TrainConfig
from genls_cli.ae.data import RowSource, Share, scan_scenes
from genls_cli.ae.synthetic import write_feature_scene
from genls_cli.ae.train import train_autoencoder
from genls_cli.errors import GenlsError
from genls_cli.formats.tensorfile import read_header
from genls_cli.models.autoencoder import LanguageAutoencoder, decode, encode, load_autoencoder, save_autoencoder
from genls_cli.models.feature_stats import Moments, principal_basis
from genls_cli.models.numpy_decoder import NumpyDecoder, load_numpy_decoder
from genls_cli.models.numpy_decoder import unit as numpy_unit


def unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def random_residual(k=8, dec=(48, 64), seed=0):
    torch.manual_seed(seed)
    return LanguageAutoencoder(512, k, (64,), dec, residual=True).eval()  # random weights, last layers not zero


def reference_decode(m: LanguageAutoencoder, z: np.ndarray) -> np.ndarray:
    """f(z) = B z + MLP(z), normalised, in float64, from the module's weights (no folding); the
    latent made unit length in float32 first, as the query path defines it."""
    h = numpy_unit(z.astype(np.float32)).astype(np.float64)
    lin = [(mod.weight.double().detach().numpy(), mod.bias.double().detach().numpy()) for mod in m.decoder[0::2]]
    a = h
    for i, (W, b) in enumerate(lin):
        a = a @ W.T + b
        if i < len(lin) - 1:
            a = np.maximum(a, 0)
    return unit(a + h @ m.decoder_linear.weight.double().detach().numpy().T)


@pytest.mark.parametrize("dec", [(48,), (48, 64, 32)])
def test_both_runtimes_read_a_residual_file_and_decode_it_alike(tmp_path, dec):
    m = random_residual(dec=dec)
    p = tmp_path / "r.safetensors"
    save_autoencoder(p, m, {})
    assert read_header(p)[1]["format_version"] == "2"  # a version-1 reader refuses it, not misreads it
    loaded, meta = load_autoencoder(p)
    assert meta["architecture"]["residual"] is True and loaded.residual
    numpy_dec, _ = load_numpy_decoder(p)
    z = np.random.default_rng(1).standard_normal((64, 8)).astype(np.float32)
    ref = reference_decode(m, z)
    assert np.abs(decode(loaded, z, normalize=True) - ref).max() < 1e-5
    assert np.abs(numpy_dec(z) - ref).max() < 1e-5
    assert np.abs(NumpyDecoder.from_module(m)(z) - ref).max() < 1e-5
    # each folded hidden layer is 2k wider: the [z; -z] pass-through
    assert [W.shape for W, _ in numpy_dec.layers][:-1] == [
        (w + 16, prev) for w, prev in zip(dec, (8, *[d + 16 for d in dec]))
    ]
    # the query path's float64 decisions: within their proven bound of the real values (here the
    # float64 reference, whose own rounding is ~1e-15)
    t = unit(np.random.default_rng(2).standard_normal((5, 512))).astype(np.float32)
    d, err = numpy_dec.exact_dots(z, t)
    assert np.all(np.abs(d - ref @ t.T.astype(np.float64)) <= err[:, None] + 1e-12)
    # a plain file stays format version 1
    plain = tmp_path / "plain.safetensors"
    save_autoencoder(plain, LanguageAutoencoder(512, 8, (32,), (32,)), {})
    assert read_header(plain)[1]["format_version"] == "1" and load_numpy_decoder(plain)[0].layers[0][0].shape == (32, 8)


def test_a_residual_autoencoder_needs_hidden_layers():
    with pytest.raises(GenlsError, match="residual autoencoder needs hidden layers"):
        LanguageAutoencoder(512, 8, (), (32,), residual=True)


def test_it_starts_as_the_pca_autoencoder():
    x = unit(np.random.default_rng(3).standard_normal((300, 512)) + 4 * np.eye(512)[0]).astype(np.float32)
    mom = Moments(512)
    mom.add(x)
    u, _ = principal_basis(mom, 8)
    m = random_residual()
    m.start_at_linear(u)
    ref = unit(x.astype(np.float64) @ u @ u.T)  # P f / |P f|
    assert np.abs(decode(m, encode(m, x)) - ref).max() < 1e-5


def test_the_validation_share_splits_every_file_the_same_way(tmp_path):
    x = unit(np.random.default_rng(4).standard_normal((703, 512))).astype(np.float32)
    files = scan_scenes([write_feature_scene(tmp_path / "s", x, 3)])[0].files
    train = RowSource(files, 512, 10**6, Share(0.1, 0))
    held = train.other_part()
    assert held.held and train.rows + held.rows == 703 and 40 <= held.rows <= 100
    for i in range(len(files)):
        a, b = train.load(i), held.load(i)
        assert len(a) == train.file_rows(i) and len(b) == held.file_rows(i)
        rows = {r.tobytes() for r in a}
        assert not rows & {r.tobytes() for r in b} and len(rows) + len(b) == files[i].rows  # disjoint, complete
    again = RowSource(files, 512, 0, Share(0.1, 0)).other_part()  # not cached: read again, the same split
    assert all(np.array_equal(again.load(i), held.load(i)) for i in range(len(files)))


def test_training_never_ends_worse_than_its_start(tmp_path):
    """Noise a residual MLP cannot generalise on: on its validation share the result is never
    worse than the PCA start it was measured at (epoch 0)."""
    x = unit(np.random.default_rng(5).standard_normal((640, 512))).astype(np.float32)
    scenes = scan_scenes([write_feature_scene(tmp_path / "noise", x, 2)])
    events = []
    cfg = TrainConfig(latent_dim=4, encoder_dims=(32,), decoder_dims=(32,), epochs=4, batch_size=32, lr=3e-2)
    res = train_autoencoder(scenes, [], cfg, tmp_path / "ae.safetensors", on_event=lambda e, **k: events.append((e, k)))
    start = [k for e, k in events if e == "start_point"][0]
    epochs = [k["validation"]["loss"] for e, k in events if e == "epoch"]
    assert res.validation["loss"] == min([start["loss"], *epochs]) <= start["loss"]
    _, meta = load_autoencoder(tmp_path / "ae.safetensors")
    assert meta["training"]["best_epoch"] == res.best_epoch and meta["training"]["validation_features"] > 0
    assert json.loads(json.dumps(res.to_json()))["validation"]["features"] == meta["training"]["validation_features"]
    info = run_genls("ae-info", tmp_path / "ae.safetensors")
    assert info.returncode == 0 and "residual on a linear map" in info.stdout + info.stderr
    assert "validation metrics" in info.stdout + info.stderr


@pytest.mark.numeric
@pytest.mark.skipif(not rc.available(), reason=rc.missing_reason())
def test_the_default_autoencoder_beats_pca_on_real_clip_text(tmp_path):
    """ae-pretrain's defaults on 1000 LVIS names, scored on the 203 held out (README, "Autoencoder
    fidelity"; measured: cosine 0.905 vs 0.900, labels kept 57% vs 45%)."""
    train, held = rc.lvis_split()
    coco = rc.load("coco")
    scenes = scan_scenes([write_feature_scene(tmp_path / "lvis", train, 4)])
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train_autoencoder(scenes, [], TrainConfig(), tmp_path / "ae.safetensors")  # the defaults
    finally:
        torch.set_num_threads(old)
    model, _ = load_autoencoder(tmp_path / "ae.safetensors")
    y = unit(decode(model, encode(model, held)))
    mom = Moments(512)
    mom.add(train)
    u, _ = principal_basis(mom, 16)
    p = unit(held @ u @ u.T)
    cos, pca_cos = (held * y).sum(1).mean(), (held * p).sum(1).mean()
    assert cos > pca_cos + 0.002, (cos, pca_cos)
    assert rc.labels_kept(held, y, coco) > rc.labels_kept(held, p, coco) + 0.04


@pytest.mark.skipif(not rc.available(), reason=rc.missing_reason())
def test_patience_waits_for_the_first_epoch_that_beats_the_start(tmp_path):
    """From its PCA start a residual model first beats it after 7-9 epochs of 16 steps on 1000
    LVIS names (README, "Autoencoder fidelity"): an explicit patience of 3 must not end the run
    as PCA before that (the patience counts from the start point's grace, start_patience). 40
    epochs, not 20: one suite run (pytest-xdist, AVX2) had no epoch beat the start in 20."""
    train, _ = rc.lvis_split()
    scene = write_feature_scene(tmp_path / "lvis", train, 4)
    r = run_genls(
        "ae-pretrain", scene, "-o", tmp_path / "ae.safetensors", "--epochs", "40", "--patience", "3", "--json"
    )
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["best_epoch"] > 0 and not doc["start_kept"], doc["history"]
    assert "no epoch beat" not in r.stderr
    # too few epochs to beat it: the result is the PCA start, and stderr and the file say so
    r = run_genls("ae-pretrain", scene, "-o", tmp_path / "short.safetensors", "--epochs", "2", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["start_kept"] and json.loads(r.stdout)["best_epoch"] == 0
    assert "no epoch beat the PCA autoencoder on the validation share in 2 epochs" in r.stderr
    assert load_autoencoder(tmp_path / "short.safetensors")[1]["training"]["start_kept"] is True
