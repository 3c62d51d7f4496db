"""The autoencoder model, its checkpoint format and the encode/decode API used by fit-lang and query."""

from __future__ import annotations

import hashlib
import json
import pickle

import numpy as np
import pytest
import torch
from conftest import assert_one_line_error, run_genls

from genls_cli.errors import GenlsError
from genls_cli.models.autoencoder import (
    LanguageAutoencoder,
    autoencoder_sha256,
    decode,
    encode,
    load_autoencoder,
    save_autoencoder,
    weights_sha256,
)

THREADS = {"OMP_NUM_THREADS": "1"}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def unit_rows(n, d=512, seed=0):
    x = np.random.default_rng(seed).standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def trained_model(norm="layer", k=16, seed=0):
    """A model whose weights (and BatchNorm statistics) moved away from their initial values."""
    torch.manual_seed(seed)
    model = LanguageAutoencoder(latent_dim=k, norm=norm)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    x = torch.from_numpy(unit_rows(64, seed=seed))
    for _ in range(3):
        recon, _ = model(x)
        loss = (recon - x).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


# ----------------------------------------------------------------------------- architecture


def _linear_widths(seq):
    return [(m.in_features, m.out_features) for m in seq if isinstance(m, torch.nn.Linear)]


def test_default_architecture_is_the_issue_layout():
    m = LanguageAutoencoder()
    assert _linear_widths(m.encoder) == [(512, 256), (256, 128), (128, 64), (64, 32), (32, 16)]
    assert _linear_widths(m.decoder) == [(16, 32), (32, 64), (64, 128), (128, 256), (256, 256), (256, 512)]
    # a norm + ReLU between encoder layers, not after the latent; decoder: ReLU between layers only
    assert sum(isinstance(x, torch.nn.LayerNorm) for x in m.encoder) == 4
    assert not any(isinstance(x, (torch.nn.LayerNorm, torch.nn.BatchNorm1d)) for x in m.decoder)
    assert isinstance(m.encoder[-1], torch.nn.Linear) and isinstance(m.decoder[-1], torch.nn.Linear)
    b = LanguageAutoencoder(latent_dim=3, norm="batch", encoder_dims=[64], decoder_dims=[8, 8])
    assert _linear_widths(b.encoder) == [(512, 64), (64, 3)]
    assert _linear_widths(b.decoder) == [(3, 8), (8, 8), (8, 512)]
    assert sum(isinstance(x, torch.nn.BatchNorm1d) for x in b.encoder) == 1


def test_latent_and_output_are_unit_vectors():
    m = trained_model()
    x = torch.from_numpy(unit_rows(50))
    recon, z = m(x)
    assert z.shape == (50, 16) and recon.shape == (50, 512)
    torch.testing.assert_close(z.norm(dim=1), torch.ones(50), atol=1e-5, rtol=0)
    torch.testing.assert_close(recon.norm(dim=1), torch.ones(50), atol=1e-5, rtol=0)


def test_bad_architecture_is_a_clear_error():
    with pytest.raises(GenlsError, match="positive integers"):
        LanguageAutoencoder(latent_dim=0)
    with pytest.raises(GenlsError, match="norm"):
        LanguageAutoencoder(norm="group")


# ----------------------------------------------------------------------------- encode / decode


def _numpy_forward(state, arch, x):
    """Independent numpy reference of the documented architecture (Linear, norm, ReLU; L2 norms)."""
    sd = {k: v.detach().double().numpy() for k, v in state.items()}

    def mlp(prefix, widths, h, norm):
        i = 0
        for layer in range(len(widths) - 1):
            h = h @ sd[f"{prefix}.{i}.weight"].T + sd[f"{prefix}.{i}.bias"]
            i += 1
            if layer < len(widths) - 2:
                if norm == "layer":
                    mu, var = h.mean(1, keepdims=True), h.var(1, keepdims=True)
                    h = (h - mu) / np.sqrt(var + 1e-5) * sd[f"{prefix}.{i}.weight"] + sd[f"{prefix}.{i}.bias"]
                    i += 1
                elif norm == "batch":  # eval mode: running statistics
                    h = (h - sd[f"{prefix}.{i}.running_mean"]) / np.sqrt(sd[f"{prefix}.{i}.running_var"] + 1e-5) * sd[
                        f"{prefix}.{i}.weight"
                    ] + sd[f"{prefix}.{i}.bias"]
                    i += 1
                h = np.maximum(h, 0)
                i += 1
        return h

    k = arch["latent_dim"]
    z = mlp("encoder", [arch["in_dim"], *arch["encoder_dims"], k], x.astype(np.float64), arch["norm"])
    z = z / np.linalg.norm(z, axis=1, keepdims=True)
    y = mlp("decoder", [k, *arch["decoder_dims"], arch["in_dim"]], z, "none")
    return z, y / np.linalg.norm(y, axis=1, keepdims=True)


@pytest.mark.parametrize("norm", ["layer", "batch", "none"])
def test_encode_decode_match_a_numpy_reference(norm):
    m = trained_model(norm)
    x = unit_rows(300, seed=3)
    z_ref, y_ref = _numpy_forward(m.state_dict(), m.config(), x)
    z = encode(m, x, batch_size=64)
    y = decode(m, z, batch_size=64)
    assert isinstance(z, np.ndarray) and z.dtype == np.float32 and z.shape == (300, 16)
    np.testing.assert_allclose(z, z_ref, atol=2e-5)
    np.testing.assert_allclose(y, y_ref, atol=2e-5)


def test_encode_batching_types_and_shapes():
    m = trained_model("batch")
    m.train()  # encode must run in eval mode and leave the caller's mode alone
    x = unit_rows(257, seed=4)
    full = encode(m, x, batch_size=1000)
    assert m.training
    np.testing.assert_allclose(encode(m, x, batch_size=7), full, atol=1e-6)
    t = encode(m, torch.from_numpy(x), batch_size=100)
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
    np.testing.assert_allclose(t.numpy(), full, atol=1e-6)
    grid = encode(m, x[:240].reshape(12, 20, 512))  # e.g. a rendered (H, W, 512) map
    assert grid.shape == (12, 20, 16)
    np.testing.assert_allclose(grid.reshape(240, 16), full[:240], atol=1e-6)
    np.testing.assert_allclose(encode(m, x.astype(np.float16)), encode(m, x.astype(np.float16).astype(np.float32)))
    assert encode(m, np.zeros((0, 512), np.float32)).shape == (0, 16)
    assert decode(m, np.zeros((5, 0, 16), np.float32)).shape == (5, 0, 512)


def test_encode_rejects_wrong_width_and_nan():
    m = trained_model()
    with pytest.raises(GenlsError, match="width 512"):
        encode(m, unit_rows(4, d=256))
    with pytest.raises(GenlsError, match="width 16"):
        decode(m, np.zeros((4, 8), np.float32))
    x = unit_rows(10)
    x[6, 3] = np.nan
    with pytest.raises(GenlsError, match="row 6"):
        encode(m, x, batch_size=4)


# ----------------------------------------------------------------------------- checkpoint


def _reference_sha(path):
    """The digest recipe of the module docstring, recomputed with hashlib from the raw file."""
    from safetensors.numpy import load_file

    arrays = load_file(str(path))
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.require(arrays[name], requirements="C")  # (ascontiguousarray would make 0-d arrays 1-d)
        h.update(name.encode() + b"\0" + str(a.dtype).encode() + b"\0" + ",".join(map(str, a.shape)).encode() + b"\0")
        h.update(a.astype(a.dtype.newbyteorder("<")).tobytes())
    return h.hexdigest()


def _raw_meta(path):
    from safetensors import safe_open

    with safe_open(str(path), "np") as f:
        return f.metadata()


@pytest.mark.parametrize("norm", ["layer", "batch"])
def test_save_load_round_trip_gives_identical_outputs(tmp_path, norm):
    m = trained_model(norm)
    if norm == "batch":  # the eval-mode statistics must have moved and must be saved
        assert not torch.allclose(m.encoder[1].running_mean, torch.zeros(256))
    meta_in = {
        "loss": {"reconstruction": "l1", "cos_weight": 0.1},
        "training": {"scenes": [{"name": "a", "features": 64}]},
        "metrics": {"heldout": {"mse": 1e-4, "cosine": 0.95}},
        "architecture": {"bogus": True},
    }  # overridden by the model's own
    path = tmp_path / "ae.safetensors"
    sha = save_autoencoder(path, m, meta_in)
    loaded, meta = load_autoencoder(path)
    assert not loaded.training
    x = unit_rows(100, seed=9)
    np.testing.assert_array_equal(encode(loaded, x), encode(m, x))
    np.testing.assert_array_equal(decode(loaded, encode(m, x)), decode(m, encode(m, x)))
    for k, v in m.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    assert meta["architecture"] == {
        "in_dim": 512,
        "latent_dim": 16,
        "encoder_dims": [256, 128, 64, 32],
        "decoder_dims": [32, 64, 128, 256, 256],
        "norm": norm,
        "activation": "relu",
        "residual": False,
    }
    assert meta["normalisation"] == {"latent": "l2", "output": "l2"}
    assert meta["loss"] == meta_in["loss"] and meta["training"] == meta_in["training"]
    assert meta["metrics"] == meta_in["metrics"]
    from genls_cli import __version__

    assert meta["genls_version"] == __version__
    raw = _raw_meta(path)
    assert raw["format"] == "genls-autoencoder" and json.loads(raw["genls"])["weights_sha256"] == sha
    assert sha == meta["weights_sha256"] == _reference_sha(path) == autoencoder_sha256(path)
    assert sha == weights_sha256(m.state_dict())


def test_sha_depends_on_weights_only(tmp_path):
    m = trained_model()
    a, b = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    assert save_autoencoder(a, m, {"note": "one"}) == save_autoencoder(b, m, {"note": "two", "x": [1, 2]})
    with torch.no_grad():
        m.decoder[0].bias[3] += 1e-3
    assert save_autoencoder(b, m) != autoencoder_sha256(a)


def test_tampered_weights_are_rejected(tmp_path):
    from safetensors.numpy import load_file, save_file

    path = tmp_path / "ae.safetensors"
    save_autoencoder(path, trained_model())
    arrays, header = load_file(str(path)), _raw_meta(path)
    arrays["decoder.0.bias"] = arrays["decoder.0.bias"] + np.float32(0.01)
    save_file(arrays, str(path), metadata=header)
    with pytest.raises(GenlsError, match="sha256"):
        load_autoencoder(path)
    with pytest.raises(GenlsError, match="sha256"):
        autoencoder_sha256(path)
    assert autoencoder_sha256(path, verify=False) == json.loads(header["genls"])["weights_sha256"]
    proc = run_genls("ae-info", path, env=THREADS)
    assert_one_line_error(proc, "does not match the recorded")


def _not_autoencoders(tmp_path):
    from safetensors.numpy import save_file

    plain = tmp_path / "plain.safetensors"
    save_file({"w": np.zeros((2, 2), np.float32)}, str(plain), metadata={"note": "someone else's"})
    rnd = tmp_path / "random.safetensors"
    rnd.write_bytes(np.random.default_rng(0).bytes(4096))
    pkl = tmp_path / "weights.pkl"
    pkl.write_bytes(pickle.dumps({"encoder.0.weight": [0.0] * 8}))
    pt = tmp_path / "ae.pth"
    torch.save(LanguageAutoencoder().state_dict(), pt)
    empty = tmp_path / "empty.safetensors"
    empty.write_bytes(b"")
    missing_arch = tmp_path / "noarch.safetensors"
    save_file(
        {"w": np.zeros(2, np.float32)},
        str(missing_arch),
        metadata={"format": "genls-autoencoder", "format_version": "1", "genls": "{}"},
    )
    wrong = tmp_path / "wrong.safetensors"
    arch = LanguageAutoencoder(latent_dim=8).config()
    save_file(
        {"w": np.zeros(2, np.float32)},
        str(wrong),
        metadata={"format": "genls-autoencoder", "format_version": "1", "genls": json.dumps({"architecture": arch})},
    )
    return [
        (plain, "not a genls autoencoder"),
        (rnd, "not a safetensors file"),
        (pkl, "pickle"),
        (pt, "never unpickles"),
        (empty, "empty file"),
        (missing_arch, "no architecture"),
        (wrong, "do not fit the recorded architecture"),
    ]


def test_files_that_are_not_genls_autoencoders_give_one_line_errors(tmp_path):
    cases = _not_autoencoders(tmp_path)
    for path, needle in cases:
        with pytest.raises(GenlsError, match=needle):
            load_autoencoder(path)
    # and through the CLI, as a user sees it (the pickle is never loaded: no code runs)
    for path, needle in (cases[0], cases[2]):  # a foreign safetensors file, a pickle
        assert_one_line_error(run_genls("ae-info", path, env=THREADS), str(path.name), needle)
    assert_one_line_error(run_genls("ae-info", tmp_path / "nope.safetensors", env=THREADS), "not found")


def test_ae_info_prints_the_metadata(tmp_path):
    path = tmp_path / "ae.safetensors"
    sha = save_autoencoder(
        path,
        trained_model(),
        {
            "training": {
                "scenes": [{"name": "kitchen", "features": 64}],
                "features": 64,
                "best_epoch": 3,
                "epochs_run": 5,
            }
        },
    )
    proc = run_genls("ae-info", path, "--json", env=THREADS)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["weights_sha256"] == sha and doc["architecture"]["latent_dim"] == 16
    assert doc["parameters"] == sum(p.numel() for p in LanguageAutoencoder().parameters())
    assert sha in proc.stderr.replace("\n", "")
    assert "1 scene(s), 64 features" in proc.stderr


@pytest.mark.parametrize("norm", ["layer", "batch", "none"])
def test_the_torch_free_file_checks_know_the_modules_state_dict(norm):
    """ae_file.expected_tensors (what both loaders check a checkpoint's header against, before a
    weight is read) names exactly the module's state dict; the weights digest is the same from
    torch tensors and from numpy arrays."""
    from genls_cli.formats.tensorfile import TensorInfo, dtype_name
    from genls_cli.models.ae_file import architecture_args, expected_tensors

    m = LanguageAutoencoder(in_dim=24, latent_dim=4, encoder_dims=[16, 8], decoder_dims=[8, 16], norm=norm)
    state = m.state_dict()
    got = expected_tensors(architecture_args(m.config()))
    assert got == {k: TensorInfo(dtype_name(t.dtype), tuple(t.shape)) for k, t in state.items()}
    assert weights_sha256({k: t.numpy() for k, t in state.items()}) == weights_sha256(state)
