"""The autoencoder file's training statistics and the closed-form PCA autoencoder, against numpy
references (eigendecompositions computed here)."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import torch
from conftest import run_genls

from genls_cli.ae.config import TrainConfig
from genls_cli.ae.data import scan_scenes
from genls_cli.ae.linear import fit_pca
from genls_cli.ae.synthetic import write_feature_scene
from genls_cli.errors import GenlsError
from genls_cli.models.ae_file import read_feature_stats
from genls_cli.models.autoencoder import (
    LanguageAutoencoder,
    autoencoder_sha256,
    decode,
    encode,
    load_autoencoder,
    save_autoencoder,
)
from genls_cli.models.feature_stats import FeatureStats, Moments
from genls_cli.models.numpy_decoder import load_numpy_decoder


def unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def cone_rows(n, d=512, seed=0, spread=0.5):
    """Unit rows around a common direction, as CLIP features lie (long mean)."""
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.standard_normal((d, 24)))[0]
    return unit(3 * basis[:, 0] + spread * rng.standard_normal((n, 24)) * np.linspace(2, 0.2, 24) @ basis.T).astype(
        np.float32
    )


def test_stats_from_moments_match_numpy_and_are_streamed():
    x = cone_rows(700)
    mom = Moments(512)
    for part in np.array_split(x, 5):  # blocks of any size give the same sums
        mom.add(part, block=37)
    st = FeatureStats.from_moments(mom, 8)
    mu = x.astype(np.float64).mean(0)
    w, v = np.linalg.eigh(np.cov(x.T, bias=True))
    assert st.rows == 700 and np.allclose(st.mean, mu, atol=1e-6)
    assert np.allclose(st.variances, w[::-1][:8], rtol=1e-4, atol=1e-9)
    assert np.allclose(np.abs(st.directions @ v[:, ::-1][:, :8]), np.eye(8), atol=1e-4)
    # outside share: the residual energy about the mean outside the 8 directions, by hand
    c = x - mu
    res = c - c @ v[:, ::-1][:, :8] @ v[:, ::-1][:, :8].T
    assert st.outside_share(x) == pytest.approx((res**2).sum() / (c**2).sum(), rel=1e-4)
    assert st.train_outside == pytest.approx(1 - w[::-1][:8].sum() / w.sum(), rel=1e-4)


def test_stats_round_trip_and_files_without_them_load(tmp_path):
    m = LanguageAutoencoder(latent_dim=4, encoder_dims=[32], decoder_dims=[32])
    x = cone_rows(300)
    mom = Moments(512)
    mom.add(x)
    st = FeatureStats.from_moments(mom, 16)
    with_stats, without = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    sha = save_autoencoder(with_stats, m, {"loss": {}}, st)
    assert save_autoencoder(without, m, {"loss": {}}) == sha  # the digest covers the weights only
    back = read_feature_stats(with_stats)
    assert back.rows == 300 and back.directions.shape == (16, 512)
    assert np.allclose(back.mean, st.mean) and np.allclose(back.variances, st.variances)
    assert np.allclose(back.directions, st.directions, atol=2e-3)  # float16 on disk
    assert back.outside_share(x) == pytest.approx(st.outside_share(x), abs=2e-3)
    assert read_feature_stats(without) is None
    for p in (with_stats, without):  # both runtimes load both files
        model, meta = load_autoencoder(p)
        dec, _ = load_numpy_decoder(p)
        assert meta["weights_sha256"] == sha == autoencoder_sha256(p)
        z = encode(model, x[:5])
        assert np.allclose(dec(z), decode(model, z), atol=1e-5)
    assert json.loads(run_genls("ae-info", with_stats, "--json").stdout)["feature_stats"]["rows"] == 300


def test_malformed_stats_are_one_line_errors(tmp_path):
    from safetensors.numpy import save_file

    m = LanguageAutoencoder(latent_dim=4, encoder_dims=[32], decoder_dims=[32])
    mom = Moments(512)
    mom.add(cone_rows(100))
    good = tmp_path / "good.safetensors"
    save_autoencoder(good, m, {}, FeatureStats.from_moments(mom, 8))
    from safetensors import safe_open

    with safe_open(str(good), "np") as f:
        tensors, header = {k: f.get_tensor(k) for k in f.keys()}, f.metadata()
    bad = tmp_path / "bad.safetensors"
    save_file({**tensors, "stats.variances": np.ones(9, np.float32)}, str(bad), metadata=header)
    for fn in (read_feature_stats, load_autoencoder, load_numpy_decoder):
        with pytest.raises(GenlsError, match="malformed training statistics"):
            fn(bad)
    assert struct.unpack("<Q", good.read_bytes()[:8])[0] > 0


def test_pca_autoencoder_is_the_principal_subspace(tmp_path):
    x, held = np.split(cone_rows(1100, seed=1), [900])
    train = scan_scenes(
        [
            write_feature_scene(tmp_path / "train" / "a", x[:500], 3),
            write_feature_scene(tmp_path / "train" / "b", x[500:], 2),
        ]
    )
    val = scan_scenes([write_feature_scene(tmp_path / "val" / "c", held, 1)])
    out = tmp_path / "pca.safetensors"
    res = fit_pca(train, val, TrainConfig(latent_dim=6), out)
    xs = np.concatenate([x[:500], x[500:]]).astype(np.float16).astype(np.float64)  # as stored
    xs = unit(xs)
    w, v = np.linalg.eigh(xs.T @ xs / len(xs))
    u = v[:, ::-1][:, :6]
    model, meta = load_autoencoder(out)
    assert meta["method"] == "pca" and meta["architecture"]["encoder_dims"] == []
    h = unit(held.astype(np.float16).astype(np.float64))
    ref = unit(h @ u @ u.T)  # P f / |P f|
    y = decode(model, encode(model, h.astype(np.float32)))
    assert np.abs(y - ref).max() < 1e-4
    assert res.heldout["cosine"] == pytest.approx((ref * h).sum(1).mean(), abs=1e-4)
    assert meta["training"]["explained_energy"] == pytest.approx(w[::-1][:6].sum() / w.sum(), abs=1e-6)
    dec, _ = load_numpy_decoder(out)  # the numpy runtime decodes a PCA file as the torch one does
    z = encode(model, h.astype(np.float32))
    assert np.abs(dec(z) - ref).max() < 1e-4
    st = read_feature_stats(out)
    assert st.rows == 900 and abs(st.outside_share(h) - st.train_outside) < 0.05  # its own domain
    assert st.outside_share(cone_rows(200, seed=3)) > 0.5  # another cone: mostly outside the training subspace
    torch.testing.assert_close(model.decoder[0].bias, torch.zeros(512))


def _direct(x):
    mom = Moments(512)
    mom.add(x)
    return FeatureStats.from_moments(mom)


def test_pooled_stats_are_those_of_the_concatenated_rows():
    a, b = cone_rows(400, seed=4), cone_rows(300, seed=5)  # two cones: each of rank <= 24 about its mean
    mb = Moments(512)
    mb.add(b)
    pooled, direct = FeatureStats.pooled(_direct(a), mb), _direct(np.concatenate([a, b]))
    assert pooled.rows == direct.rows == 700
    assert np.abs(pooled.mean - direct.mean).max() < 1e-6
    assert pooled.total_variance == pytest.approx(direct.total_variance, rel=1e-9)
    # the parent's 64 directions hold its whole covariance here: the pooled covariance is exact
    assert np.abs(pooled.covariance() - direct.covariance()).max() < 1e-6
    assert np.allclose(pooled.variances[:40], direct.variances[:40], rtol=1e-5, atol=1e-9)
    # not the new rows' statistics alone (the parent is not dropped)
    assert np.abs(FeatureStats.from_moments(mb).mean - direct.mean).max() > 0.05
    # a full-rank parent: n, the mean and the total variance stay exact
    r = unit(np.random.default_rng(6).standard_normal((300, 512))).astype(np.float32)
    p2, d2 = FeatureStats.pooled(_direct(r), mb), _direct(np.concatenate([r, b]))
    assert p2.rows == 600 and np.abs(p2.mean - d2.mean).max() < 1e-6
    assert p2.total_variance == pytest.approx(d2.total_variance, rel=1e-9)


def test_init_records_the_statistics_of_everything_it_has_seen(tmp_path):
    from genls_cli.ae.data import read_rows
    from genls_cli.ae.train import train_autoencoder

    a, b = cone_rows(320, seed=7), cone_rows(320, seed=8)
    sa = scan_scenes([write_feature_scene(tmp_path / "a" / "a", a, 2)])
    sb = scan_scenes([write_feature_scene(tmp_path / "b" / "b", b, 2)])
    parent, child = tmp_path / "parent.safetensors", tmp_path / "child.safetensors"
    fit_pca(sa, [], TrainConfig(latent_dim=4), parent)
    train_autoencoder(sb, [], TrainConfig(init=str(parent), epochs=1, batch_size=16), child)
    rows = np.concatenate([read_rows(f).astype(np.float32) for s in (sa, sb) for f in s[0].files])  # as stored
    direct, got = _direct(rows), read_feature_stats(child)
    _, meta = load_autoencoder(child)
    assert got.rows == 640 == meta["training"]["features_seen"] and meta["training"]["features"] == 320
    assert meta["lineage"]["parent_features"] == 320 and meta["lineage"]["parent_sha256"] == autoencoder_sha256(parent)
    assert np.abs(got.mean - direct.mean).max() < 1e-5
    assert got.total_variance == pytest.approx(direct.total_variance, rel=1e-4)
    # float16 directions on disk (the parent's and the child's): the covariance to that rounding
    assert np.abs(got.covariance() - direct.covariance()).max() < 2e-3 * direct.variances[0]
    assert got.outside_share(a) == pytest.approx(direct.outside_share(a), abs=5e-3)
    assert got.outside_share(b) == pytest.approx(direct.outside_share(b), abs=5e-3)
