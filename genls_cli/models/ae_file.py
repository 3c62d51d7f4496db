"""The genls autoencoder file, read without torch: its header, its metadata and its weights
digest (the module docstring of :mod:`genls_cli.models.autoencoder` defines the format).

Both runtimes of an autoencoder start here: :func:`genls_cli.models.autoencoder.load_autoencoder`
(the torch module: training, 2D maps, evaluation) and
:func:`genls_cli.models.numpy_decoder.load_numpy_decoder` (the decoder as numpy arrays: 3D
queries, which then never import torch).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from genls_cli import __version__
from genls_cli.errors import GenlsError, require_file
from genls_cli.formats.tensorfile import TensorInfo, load_tensors, read_header
from genls_cli.models.autoencoder_spec import MAX_WIDTH, NORMS
from genls_cli.models.feature_stats import STATS_PREFIX, FeatureStats

FORMAT = "genls-autoencoder"
FORMAT_VERSION = 2  # 2: the architecture may be residual (version 1 files, all plain, still read)


def format_version(arch: Mapping[str, Any]) -> int:
    """The file format version an architecture needs: 1 for a plain MLP (what every genls reads),
    2 for a residual one (its two linear maps are tensors a version-1 reader does not know)."""
    return 2 if arch.get("residual") else 1


def checkpoint_header(path: str | Path) -> tuple[Path, dict[str, TensorInfo], dict[str, Any]]:
    """(path, tensor shapes, metadata) of a genls autoencoder, from its header alone (checked
    against the file's size: :mod:`genls_cli.formats.tensorfile`)."""
    p = require_file(path, "autoencoder")
    try:
        infos, header = read_header(p)
    except (ValueError, OSError) as e:
        raise GenlsError(f"{p}: {what_is_it(p)}, not a genls autoencoder (.safetensors): {e}") from None
    if header.get("format") != FORMAT or "genls" not in header:
        raise GenlsError(f"{p}: a safetensors file but not a genls autoencoder (no '{FORMAT}' metadata)")
    try:
        version = int(header.get("format_version", "0"))
    except ValueError:
        version = -1
    if not 1 <= version <= FORMAT_VERSION:
        raise GenlsError(
            f"{p}: genls autoencoder format version {header.get('format_version')!r} "
            f"is not supported by genls {__version__} (reads 1..{FORMAT_VERSION})"
        )
    try:
        meta = json.loads(header["genls"])
    except json.JSONDecodeError as e:
        raise GenlsError(f"{p}: genls autoencoder metadata is not valid JSON ({e})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("architecture"), dict):
        raise GenlsError(f"{p}: genls autoencoder metadata has no architecture")
    return p, infos, meta


def read_weights(p: Path, framework: str = "pt") -> dict:
    """The weights of the checkpoint ``p`` (torch tensors, or numpy arrays with ``"np"``): every
    tensor but the training statistics (``stats.*``, :func:`read_feature_stats`)."""
    try:
        tensors = load_tensors(p, framework=framework)
    except ValueError as e:
        raise GenlsError(f"{p}: unreadable autoencoder weights ({e})") from None
    return {k: v for k, v in tensors.items() if not k.startswith(STATS_PREFIX)}


def read_feature_stats(path: str | Path) -> FeatureStats | None:
    """The statistics of the features the autoencoder at ``path`` was trained on
    (:mod:`genls_cli.models.feature_stats`), or None for a file that records none (written
    before genls recorded them, or by another tool)."""
    p, infos, meta = checkpoint_header(path)
    check_architecture(p, infos, meta)
    names = [n for n in infos if n.startswith(STATS_PREFIX)]
    if not names:
        return None
    try:
        arrays = load_tensors(p, names=names, framework="np")
    except ValueError as e:
        raise GenlsError(f"{p}: unreadable autoencoder statistics ({e})") from None
    if not all(np.isfinite(np.asarray(a, np.float32)).all() for a in arrays.values()):
        raise GenlsError(f"{p}: the recorded training statistics hold NaN or inf")
    return FeatureStats.from_file(arrays, meta["feature_stats"])


def what_is_it(p: Path) -> str:
    with open(p, "rb") as f:
        head = f.read(8)
    if head[:2] == b"PK":
        return "a zip archive (a PyTorch .pt/.pth checkpoint?); genls never unpickles"
    if head[:1] == b"\x80" and len(head) > 1 and 2 <= head[1] <= 5:
        return "a Python pickle; genls never unpickles"
    if not head:
        return "an empty file"
    return "not a safetensors file"


def weights_sha256(state: Mapping[str, Any]) -> str:
    """sha256 of a state dict (torch tensors or numpy arrays: the same digest for the same
    weights), as the module docstring of :mod:`genls_cli.models.autoencoder` defines it."""
    h = hashlib.sha256()
    for name in sorted(state):
        t = state[name]
        if hasattr(t, "detach"):  # a torch tensor: its bytes through a uint8 view (bfloat16 too)
            import torch

            t = t.detach().to("cpu").contiguous()
            dtype, shape, raw = str(t.dtype).removeprefix("torch."), t.shape, t.reshape(-1).view(torch.uint8).numpy()
        else:
            t = np.array(t, copy=None, order="C")  # (np.ascontiguousarray would make a 0-d array 1-d)
            dtype, shape, raw = str(t.dtype), t.shape, t.reshape(-1).view(np.uint8)
        h.update(name.encode("utf-8") + b"\0")
        h.update(dtype.encode() + b"\0")
        h.update(",".join(str(s) for s in shape).encode() + b"\0")
        h.update(raw.tobytes())
    return h.hexdigest()


def check_weights(p: Path, tensors: Mapping[str, Any], meta: Mapping[str, Any]) -> str:
    """Refuse NaN/inf weights and weights whose digest is not the recorded one; returns it."""
    for name, t in tensors.items():
        a = t.detach().cpu().float().numpy() if hasattr(t, "detach") and t.is_floating_point() else np.asarray(t)
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise GenlsError(f"{p}: tensor {name} holds NaN or inf weights")
    sha = weights_sha256(tensors)
    if meta.get("weights_sha256") != sha:
        raise GenlsError(
            f"{p}: weights sha256 {sha[:12]}… does not match the recorded "
            f"{str(meta.get('weights_sha256'))[:12]}… (file modified or corrupt)"
        )
    return sha


def architecture_args(config: Mapping[str, Any]) -> dict[str, Any]:
    """The keyword arguments of :class:`genls_cli.models.autoencoder.LanguageAutoencoder` that
    ``config`` (the checkpoint's "architecture") names, as ints and a norm name, checked by
    :func:`check_widths`."""
    try:
        args = dict(
            in_dim=int(config["in_dim"]),
            latent_dim=int(config["latent_dim"]),
            encoder_dims=[int(d) for d in config["encoder_dims"]],
            decoder_dims=[int(d) for d in config["decoder_dims"]],
            norm=str(config.get("norm", "layer")),
            residual=config.get("residual", False),
        )
    except (KeyError, TypeError, ValueError, OverflowError) as e:
        raise GenlsError(f"autoencoder architecture is incomplete or malformed ({e!r})") from None
    check_widths(**args)
    return args


def check_widths(in_dim, latent_dim, encoder_dims, decoder_dims, norm, residual=False) -> None:
    """Every width a positive integer up to MAX_WIDTH and a known norm, and a residual
    autoencoder with hidden layers on both sides (without, it is its linear map twice over),
    else a GenlsError."""
    dims = [in_dim, latent_dim, *encoder_dims, *decoder_dims]
    if any(not isinstance(d, (int, np.integer)) or isinstance(d, bool) or not 1 <= d <= MAX_WIDTH for d in dims):
        raise GenlsError(
            f"autoencoder widths must be positive integers up to {MAX_WIDTH}, got in {in_dim}, "
            f"latent {latent_dim}, encoder {list(encoder_dims)}, decoder {list(decoder_dims)}"
        )
    if norm not in NORMS:
        raise GenlsError(f"autoencoder norm {norm!r}: expected one of {', '.join(NORMS)}")
    if not isinstance(residual, bool):
        raise GenlsError(f"autoencoder residual {residual!r}: expected true or false")
    if residual and (not encoder_dims or not decoder_dims):
        raise GenlsError(
            "a residual autoencoder needs hidden layers in the encoder and the decoder "
            "(without them it is a linear one: --no-residual, or --method pca)"
        )


def expected_tensors(arch: Mapping[str, Any]) -> dict[str, TensorInfo]:
    """The state dict (names, dtypes, shapes) of a LanguageAutoencoder with the architecture
    ``arch`` (:func:`architecture_args`): Linear, then norm (encoder only) and ReLU between layers
    (tests/test_autoencoder.py compares it with the module's own state dict for every norm)."""
    out: dict[str, TensorInfo] = {}

    def mlp(prefix: str, widths: list[int], norm: str) -> None:
        i = 0
        for j in range(len(widths) - 1):
            w_in, w_out = widths[j], widths[j + 1]
            out[f"{prefix}.{i}.weight"], out[f"{prefix}.{i}.bias"] = (
                TensorInfo("F32", (w_out, w_in)),
                TensorInfo("F32", (w_out,)),
            )
            i += 1
            if j == len(widths) - 2:
                break
            if norm in ("layer", "batch"):
                for name in ("weight", "bias") + (("running_mean", "running_var") if norm == "batch" else ()):
                    out[f"{prefix}.{i}.{name}"] = TensorInfo("F32", (w_out,))
                if norm == "batch":
                    out[f"{prefix}.{i}.num_batches_tracked"] = TensorInfo("I64", ())
                i += 1
            i += 1  # the ReLU

    mlp("encoder", [arch["in_dim"], *arch["encoder_dims"], arch["latent_dim"]], arch["norm"])
    mlp("decoder", [arch["latent_dim"], *arch["decoder_dims"], arch["in_dim"]], "none")
    if arch.get("residual"):
        out["encoder_linear.weight"] = TensorInfo("F32", (arch["latent_dim"], arch["in_dim"]))
        out["decoder_linear.weight"] = TensorInfo("F32", (arch["in_dim"], arch["latent_dim"]))
    return out


def decoder_chain(arrays: Mapping[str, np.ndarray], arch: Mapping[str, Any]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The decoder as a chain [(W, b)] of Linear layers with a ReLU between consecutive ones
    (what :class:`genls_cli.models.numpy_decoder.NumpyDecoder` runs), from the weights
    ``arrays`` of an autoencoder of architecture ``arch``.

    A plain decoder is that chain already. A residual one, f(z) = B z + MLP(z), is folded into one
    exactly: z = relu(z) − relu(−z), so the first layer also outputs [z; −z] (rows of the
    identity, bias 0), every later hidden layer passes those 2k values on (an identity block: a
    ReLU leaves them as they are, being >= 0), and the last layer adds [B, −B] times them. In real
    arithmetic the chain is the residual decoder (every float dot product with one identity row
    is exact too), so the exactness guarantees of the query path hold for it unchanged
    (docs/design.md, "The residual autoencoder"); each hidden layer is 2k wider."""
    widths = [arch["latent_dim"], *arch["decoder_dims"], arch["in_dim"]]
    layers = [
        (
            np.asarray(arrays[f"decoder.{2 * i}.weight"], np.float32),
            np.asarray(arrays[f"decoder.{2 * i}.bias"], np.float32),
        )
        for i in range(len(widths) - 1)
    ]
    if not arch.get("residual"):
        return layers
    k = arch["latent_dim"]
    B = np.asarray(arrays["decoder_linear.weight"], np.float32)
    eye = np.eye(k, dtype=np.float32)
    pass_on = np.concatenate([eye, -eye])  # (2k, k): z -> [z; -z]
    folded = []
    for j, (W, b) in enumerate(layers):
        if j == 0:
            W2, b2 = np.concatenate([W, pass_on]), np.concatenate([b, np.zeros(2 * k, np.float32)])
        else:
            W2 = np.zeros((W.shape[0] + (2 * k if j < len(layers) - 1 else 0), W.shape[1] + 2 * k), np.float32)
            W2[: W.shape[0], : W.shape[1]] = W
            if j < len(layers) - 1:
                W2[W.shape[0] :, W.shape[1] :] = np.eye(2 * k, dtype=np.float32)
                b2 = np.concatenate([b, np.zeros(2 * k, np.float32)])
            else:
                W2[:, W.shape[1] :] = np.concatenate([B, -B], 1)
                b2 = b
        folded.append((W2, b2))
    return folded


def check_architecture(p: Path, infos: Mapping[str, TensorInfo], meta: Mapping[str, Any]) -> dict[str, Any]:
    """The checkpoint's architecture (:func:`architecture_args`) when its tensors, as the header
    lists them, are exactly the ones it needs; else a one-line GenlsError. Nothing is allocated:
    this runs before a weight is read."""
    try:
        arch = architecture_args(meta["architecture"])
    except GenlsError as e:
        raise GenlsError(f"{p}: {e}") from None
    _check_stats(p, {n: i for n, i in infos.items() if n.startswith(STATS_PREFIX)}, arch["in_dim"], meta)
    infos = {n: i for n, i in infos.items() if not n.startswith(STATS_PREFIX)}
    expected = expected_tensors(arch)
    if set(infos) != set(expected):
        missing, extra = sorted(set(expected) - set(infos)), sorted(set(infos) - set(expected))
        raise GenlsError(
            f"{p}: weights do not fit the recorded architecture (missing {missing[:3]}, unexpected {extra[:3]})"
        )
    for name, need in expected.items():
        if infos[name] != need:
            raise GenlsError(
                f"{p}: tensor {name} is {infos[name].describe()}, the recorded architecture needs {need.describe()}"
            )
    return arch


def _check_stats(p: Path, infos: Mapping[str, TensorInfo], in_dim: int, meta: Mapping[str, Any]) -> None:
    """The training statistics are absent, or all three tensors with the shapes of one set of
    m <= in_dim directions and a ``feature_stats`` metadata entry with a total variance."""
    if not infos:
        return
    m = infos.get(STATS_PREFIX + "variances", TensorInfo("", (-1,))).shape[0]
    need = {
        STATS_PREFIX + "mean": (("F32",), (in_dim,)),
        STATS_PREFIX + "directions": (("F16", "F32"), (m, in_dim)),
        STATS_PREFIX + "variances": (("F32",), (m,)),
    }
    ok = set(infos) == set(need) and 1 <= m <= in_dim
    ok = ok and all(infos[n].dtype in d and infos[n].shape == s for n, (d, s) in need.items())
    fs = meta.get("feature_stats")
    if not ok or not isinstance(fs, dict) or not isinstance(fs.get("total_variance"), (int, float)):
        got = ", ".join(f"{n} {i.describe()}" for n, i in sorted(infos.items()))
        raise GenlsError(f"{p}: malformed training statistics ({got}; metadata feature_stats {fs!r:.60})")
