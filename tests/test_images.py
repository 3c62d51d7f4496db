"""The one PNG writer (genls_cli/formats/images.py) and the one check of a language PLY against an
autoencoder (genls_cli/query/field.py check_autoencoder, shared by load_field and pca-viz)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from genls_cli.errors import GenlsError
from genls_cli.formats.images import write_png


def _read(path):
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def test_write_png_round_trips_every_kind_of_image(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    write_png(tmp_path / "rgb.png", rgb)
    np.testing.assert_array_equal(_read(tmp_path / "rgb.png"), rgb[..., ::-1])  # cv2 reads BGR
    write_png(tmp_path / "bgr.png", rgb, bgr=True)
    np.testing.assert_array_equal(_read(tmp_path / "bgr.png"), rgb)
    rgba = rng.integers(0, 256, (4, 3, 4), dtype=np.uint8)
    write_png(tmp_path / "rgba.png", rgba)
    np.testing.assert_array_equal(_read(tmp_path / "rgba.png"), rgba[..., [2, 1, 0, 3]])
    grey = rng.integers(0, 256, (6, 2), dtype=np.uint8)
    write_png(tmp_path / "grey.png", grey)
    np.testing.assert_array_equal(_read(tmp_path / "grey.png"), grey)
    mask = rng.random((3, 3)) > 0.5
    write_png(tmp_path / "mask.png", mask)
    np.testing.assert_array_equal(_read(tmp_path / "mask.png"), np.where(mask, 255, 0))
    x = np.array([[-0.5, 0.0, 0.5 / 255, 0.2, 1.0, 3.0]])
    write_png(tmp_path / "float.png", x)
    np.testing.assert_array_equal(_read(tmp_path / "float.png"), [[0, 0, 0, 51, 255, 255]])  # round-half-even, clipped
    write_png(tmp_path / "deep" / "er" / "x.png", grey)  # missing folders are made
    assert (tmp_path / "deep" / "er" / "x.png").is_file()


def test_write_png_failures_are_one_line_errors_that_leave_nothing(tmp_path):
    with pytest.raises(GenlsError, match="bad.png.*2x3x2"):
        write_png(tmp_path / "bad.png", np.zeros((2, 3, 2), np.uint8))
    (tmp_path / "file").write_text("x")
    with pytest.raises(GenlsError, match="not a directory"):
        write_png(tmp_path / "file" / "x.png", np.zeros((2, 2), np.uint8))
    target = tmp_path / "keep.png"
    target.write_bytes(b"old")
    with pytest.raises(GenlsError):
        write_png(target, np.zeros((0, 4), np.uint8))
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "keep.png"]  # no temp file anywhere


def _cloud(sha=None, lang=True):
    from genls_cli.formats.ply import GaussianCloud

    n = 4
    return GaussianCloud(
        means=np.zeros((n, 3), np.float32),
        sh=np.zeros((n, 1, 3), np.float32),
        opacity_logits=np.zeros(n, np.float32),
        log_scales=np.zeros((n, 3), np.float32),
        quats=np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
        lang={"m": np.ones((n, 3), np.float32)} if lang else {},
        meta={"ae_sha256": sha} if sha else {},
    )


def test_check_autoencoder_is_the_one_check_of_load_field_and_pca_viz(tmp_path):
    import torch

    from genls_cli.models.autoencoder import LanguageAutoencoder, load_autoencoder, save_autoencoder
    from genls_cli.query.field import check_autoencoder

    torch.manual_seed(0)
    path = tmp_path / "ae.safetensors"
    save_autoencoder(path, LanguageAutoencoder(16, 3, [8], [8]), {})
    model, meta = load_autoencoder(path)  # it verifies the recorded digest against the weights
    ply = tmp_path / "f.ply"

    sha, same = check_autoencoder(ply, _cloud(), path, model, warn=(told := []).append)
    assert same is None and sha == meta["weights_sha256"] and "records no autoencoder sha256" in told[0]
    assert check_autoencoder(ply, _cloud(sha), path, model, warn=(told := []).append) == (sha, True) and not told
    other = hashlib.sha256(b"another autoencoder").hexdigest()
    with pytest.raises(GenlsError, match="--force"):
        check_autoencoder(ply, _cloud(other), path, model)
    assert check_autoencoder(ply, _cloud(other), path, model, force=True, warn=(told := []).append)[1] is False
    assert "continuing because of --force" in told[0]
    with pytest.raises(GenlsError, match="no language latents"):
        check_autoencoder(ply, _cloud(lang=False), path, model)
    wide = LanguageAutoencoder(16, 5, [8], [8])
    with pytest.raises(GenlsError, match="3-d but the autoencoder's latent is 5-d"):
        check_autoencoder(ply, _cloud(sha), path, wide)
    # without an autoencoder (pca-viz --space latent) only the latents are checked
    assert check_autoencoder(ply, _cloud(), None, None) == (None, None)
    with pytest.raises(GenlsError, match="no language latents"):
        check_autoencoder(ply, _cloud(lang=False), None, None)
