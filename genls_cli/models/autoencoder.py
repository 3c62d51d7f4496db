"""The generalized language autoencoder: 512-d CLIP features <-> k-d latents (Gen-LangSplat).

Architecture (LangSplat's layer style, configurable widths)::

    encoder  in_dim -> 256 -> 128 -> 64 -> 32 -> k       Linear, then norm + ReLU between layers
    decoder  k -> 32 -> 64 -> 128 -> 256 -> 256 -> in_dim  Linear, then ReLU between layers

The latent and the output are L2-normalised, as in LangSplat. A **residual** autoencoder
(``residual=True``, what ``ae-pretrain`` trains by default) adds a linear map beside each MLP::

    encode(x) = normalize(A x + encoder(x))        decode(z) = normalize(B z + decoder(z))

and starts at the PCA autoencoder (A = Uᵀ, B = U of the training features' principal subspace,
the last layer of both MLPs zero: :meth:`LanguageAutoencoder.start_at_linear`), so training
begins at the linear baseline's solution and only keeps what improves on it (docs/design.md,
"The residual autoencoder"). ``norm`` is the layer put between
encoder layers: LangSplat uses BatchNorm; genls defaults to **LayerNorm** because one autoencoder
is shared by every later scene and process: a LayerNorm model gives the same latent for a feature
whatever batch it is encoded in, has no train/eval difference, and needs no statistics
synchronised across data-parallel ranks (SyncBatchNorm does not run on CPU/gloo). ``norm="batch"``
gives LangSplat's layout; its running mean/variance (the eval-mode statistics) are buffers of the
state dict and are saved with the weights. ``norm="none"`` leaves plain Linear + ReLU.

Checkpoint (docs/design.md, "Files"): a safetensors file whose tensors are the state dict (float32;
BatchNorm's counters int64) and whose header metadata holds ``format = genls-autoencoder``,
``format_version`` and ``genls`` = a JSON document (architecture, normalisation, loss, training
data, held-out metrics, genls version, weights sha256). Optional ``stats.*`` tensors beside the
weights hold the training features' statistics (:mod:`genls_cli.models.feature_stats`; not part
of the weights digest; files without them load). Nothing is ever unpickled. Loading reads
the header alone first, checked against the file's size; the architecture it records is built
on the meta device (no memory) and its state-dict shapes compared with the header's before a
weight is read or a real module built, so a header cannot make genls allocate more than the
file holds.

Weights digest (:func:`weights_sha256`): sha256 over the tensors in sorted name order; for each
one the UTF-8 name, NUL, the dtype name (``float32``), NUL, the shape as comma-separated
integers, NUL, then the raw little-endian bytes of the C-contiguous tensor. It depends only on
the weights, not on metadata or file layout, so it identifies the latent space: fit-lang writes it
into a scene PLY and query refuses a different autoencoder.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from genls_cli import __version__
from genls_cli.errors import GenlsError
from genls_cli.jsonable import json_default
from genls_cli.models.ae_file import (
    FORMAT,
    architecture_args,
    check_architecture,  # noqa: F401
    check_weights,
    check_widths,
    checkpoint_header,
    format_version,
    read_weights,
    weights_sha256,
)
from genls_cli.models.autoencoder_spec import DEFAULT_DECODER_DIMS, DEFAULT_ENCODER_DIMS, DEFAULT_LATENT_DIM, IN_DIM
from genls_cli.models.feature_stats import FeatureStats

_EPS = 1e-6


class LanguageAutoencoder(nn.Module):
    """MLP autoencoder with L2-normalised latent and output.

    ``encoder_dims`` and ``decoder_dims`` are the hidden widths only: the input/output width
    (``in_dim``) and the latent width (``latent_dim``) are added at the ends.
    """

    def __init__(
        self,
        in_dim: int = IN_DIM,
        latent_dim: int = DEFAULT_LATENT_DIM,
        encoder_dims: Sequence[int] = DEFAULT_ENCODER_DIMS,
        decoder_dims: Sequence[int] = DEFAULT_DECODER_DIMS,
        norm: str = "layer",
        residual: bool = False,
    ) -> None:
        super().__init__()
        check_widths(in_dim, latent_dim, encoder_dims, decoder_dims, norm, residual)
        self.in_dim = int(in_dim)
        self.latent_dim = int(latent_dim)
        self.encoder_dims = tuple(int(d) for d in encoder_dims)
        self.decoder_dims = tuple(int(d) for d in decoder_dims)
        self.norm = norm
        self.encoder = _mlp([self.in_dim, *self.encoder_dims, self.latent_dim], norm)
        self.decoder = _mlp([self.latent_dim, *self.decoder_dims, self.in_dim], "none")
        self.residual = bool(residual)
        if self.residual:
            self.encoder_linear = nn.Linear(self.in_dim, self.latent_dim, bias=False)
            self.decoder_linear = nn.Linear(self.latent_dim, self.in_dim, bias=False)

    @torch.no_grad()
    def start_at_linear(self, basis: np.ndarray) -> None:
        """Make a residual autoencoder the linear one of ``basis`` (D, k) orthonormal columns:
        A = basisᵀ, B = basis, the last layer of both MLPs zero (their gradients still flow:
        the zero layer's own are not zero)."""
        u = torch.as_tensor(np.asarray(basis, np.float32), device=self.encoder_linear.weight.device)
        self.encoder_linear.weight.copy_(u.T)
        self.decoder_linear.weight.copy_(u)
        for last in (self.encoder[-1], self.decoder[-1]):
            last.weight.zero_()
            last.bias.zero_()

    def config(self) -> dict[str, Any]:
        """The architecture, enough to rebuild the module (stored in the checkpoint)."""
        return {
            "in_dim": self.in_dim,
            "latent_dim": self.latent_dim,
            "encoder_dims": list(self.encoder_dims),
            "decoder_dims": list(self.decoder_dims),
            "norm": self.norm,
            "activation": "relu",
            "residual": self.residual,
        }

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        e = self.encoder(x)
        return F.normalize(e + self.encoder_linear(x) if self.residual else e, dim=-1, eps=_EPS)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        d = self.decoder(z)
        return F.normalize(d + self.decoder_linear(z) if self.residual else d, dim=-1, eps=_EPS)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (reconstruction, latent)."""
        z = self.encode(x)
        return self.decode(z), z

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def _mlp(widths: list[int], norm: str) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(widths) - 1):
        layers.append(nn.Linear(widths[i], widths[i + 1]))
        if i < len(widths) - 2:
            if norm == "batch":
                layers.append(nn.BatchNorm1d(widths[i + 1]))
            elif norm == "layer":
                layers.append(nn.LayerNorm(widths[i + 1]))
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def build_autoencoder(config: Mapping[str, Any], device: str | torch.device | None = None) -> LanguageAutoencoder:
    """Rebuild the module from :meth:`LanguageAutoencoder.config` output. On ``device="meta"``
    it allocates nothing: its state dict gives the shapes the architecture needs."""
    args = architecture_args(config)
    if device is None:
        return LanguageAutoencoder(**args)
    with torch.device(device):
        return LanguageAutoencoder(**args)


# --------------------------------------------------------------------------- weights digest


def _state_tensors(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}


# --------------------------------------------------------------------------- save / load


def save_autoencoder(
    path: str | Path,
    model: LanguageAutoencoder,
    meta: Mapping[str, Any] | None = None,
    stats: FeatureStats | None = None,
) -> str:
    """Write ``model`` and ``meta`` atomically as a genls autoencoder; returns the weights sha256.

    The architecture, normalisation, genls version and digest are filled in from the model and
    override keys of the same name in ``meta``; everything else in ``meta`` (loss, training
    scenes and their feature counts, held-out metrics, ...) is stored as given (JSON).
    ``stats``: the training features' statistics (:mod:`genls_cli.models.feature_stats`), stored
    as ``stats.*`` tensors beside the weights (not part of the weights digest) and
    ``feature_stats`` in the metadata.
    """
    from safetensors.torch import save_file

    from genls_cli.formats.atomic import atomic_path

    model = _unwrap(model)
    tensors = _state_tensors(model)
    sha = weights_sha256(tensors)
    doc = dict(meta or {})
    doc.update(
        {
            "architecture": model.config(),
            "normalisation": {"latent": "l2", "output": "l2"},
            "genls_version": __version__,
            "weights_sha256": sha,
        }
    )
    doc.pop("feature_stats", None)
    if stats is not None:
        doc["feature_stats"] = stats.meta()
        tensors.update({k: torch.from_numpy(v) for k, v in stats.tensors().items()})
    try:
        text = json.dumps(doc, sort_keys=True, allow_nan=False, default=json_default)
    except ValueError as e:
        raise GenlsError(f"autoencoder metadata is not valid JSON ({e})") from None
    header = {"format": FORMAT, "format_version": str(format_version(doc["architecture"])), "genls": text}
    with atomic_path(path, suffix=".safetensors") as tmp:
        save_file(tensors, str(tmp), metadata=header)
    return sha


def _unwrap(model: nn.Module) -> LanguageAutoencoder:
    inner = getattr(model, "module", model)  # DistributedDataParallel
    if not isinstance(inner, LanguageAutoencoder):
        raise TypeError(f"expected a LanguageAutoencoder, got {type(model).__name__}")
    return inner


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read tensors and metadata of a genls autoencoder file without building the model.

    Every way the file can fail to be a genls autoencoder raises a one-line GenlsError.
    """
    p, _, meta = checkpoint_header(path)
    return read_weights(p), meta


def load_autoencoder(
    path: str | Path, device: str | torch.device = "cpu"
) -> tuple[LanguageAutoencoder, dict[str, Any]]:
    """Load a genls autoencoder: returns (model in eval mode on ``device``, metadata).

    Rejects, with a one-line GenlsError, anything that is not a genls autoencoder, weights that
    do not fit the recorded architecture, and weights whose digest differs from the recorded one.
    """
    p, infos, meta = checkpoint_header(path)
    check_architecture(p, infos, meta)  # before a weight is read
    tensors = read_weights(p)
    check_weights(p, tensors, meta)
    model = build_autoencoder(meta["architecture"])
    model.load_state_dict(tensors, strict=True)
    model.eval()
    return model.to(device), meta


def autoencoder_sha256(path: str | Path, verify: bool = True) -> str:
    """The weights sha256 of a checkpoint: recorded in its metadata and, with ``verify``,
    recomputed from the weights (a mismatch is an error). fit-lang writes it into the scene
    PLY; query compares it against the autoencoder it is given."""
    tensors, meta = read_checkpoint(path)
    recorded = meta.get("weights_sha256")
    if not verify:
        if not isinstance(recorded, str):
            raise GenlsError(f"{path}: genls autoencoder metadata records no weights sha256")
        return recorded
    sha = weights_sha256(tensors)
    if recorded != sha:
        raise GenlsError(f"{path}: weights sha256 does not match the recorded one (file modified or corrupt)")
    return sha


# --------------------------------------------------------------------------- encode / decode API


def encode(
    model: LanguageAutoencoder,
    features: np.ndarray | torch.Tensor,
    batch_size: int = 65536,
    device: str | torch.device | None = None,
    half: bool | None = None,
) -> np.ndarray | torch.Tensor:
    """Features (..., in_dim) -> L2-normalised latents (..., k), float32, without gradients.

    Runs in batches of ``batch_size`` rows on ``device`` (default: where the model is; the model
    is moved there if needed), in eval mode, under fp16 autocast when ``half`` (default: on CUDA).
    A numpy input gives a numpy array; a tensor input gives a tensor on the compute device.
    """
    model = _unwrap(model)
    return _apply(model, model.encode, features, model.in_dim, model.latent_dim, batch_size, device, half, "features")


def decode(
    model: LanguageAutoencoder,
    latents: np.ndarray | torch.Tensor,
    batch_size: int = 65536,
    device: str | torch.device | None = None,
    half: bool | None = None,
    normalize: bool = False,
) -> np.ndarray | torch.Tensor:
    """Latents (..., k) -> L2-normalised features (..., in_dim), float32, without gradients.

    Latents are used as given (rendered latents are blends, not unit vectors, as in LangSplat),
    or with ``normalize`` rescaled to unit length first (zero latents stay zero; the query
    package decodes so). Batching, device, fp16 and return type as in :func:`encode`.
    """
    model = _unwrap(model)
    if normalize:
        if isinstance(latents, torch.Tensor):
            latents = latents / latents.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        else:
            from genls_cli.models.numpy_decoder import unit

            latents = unit(latents)
    return _apply(model, model.decode, latents, model.latent_dim, model.in_dim, batch_size, device, half, "latents")


@torch.no_grad()
def _apply(model: LanguageAutoencoder, fn, x, in_dim: int, out_dim: int, batch_size: int, device, half, what: str):
    if batch_size < 1:
        raise GenlsError(f"batch size must be >= 1, got {batch_size}")
    as_numpy = not isinstance(x, torch.Tensor)
    if as_numpy:
        arr = np.asarray(x)
        if arr.dtype.kind not in "fiu":
            raise GenlsError(f"{what} have dtype {arr.dtype}, expected numbers")
        x = torch.from_numpy(np.ascontiguousarray(arr))
    if x.ndim < 1 or x.shape[-1] != in_dim:
        raise GenlsError(f"{what} have shape {tuple(x.shape)}: the autoencoder expects width {in_dim}")
    lead = x.shape[:-1]
    flat = x.reshape(-1, in_dim)
    dev = torch.device(device) if device is not None else next(model.parameters()).device
    if next(model.parameters()).device != dev:
        model.to(dev)
    if half is None:
        half = dev.type == "cuda"
    out_dev = torch.device("cpu") if as_numpy else dev
    out = torch.empty((flat.shape[0], out_dim), dtype=torch.float32, device=out_dev)
    was_training = model.training
    model.eval()
    try:
        for start in range(0, flat.shape[0], batch_size):
            chunk = flat[start : start + batch_size].to(dev, dtype=torch.float32, non_blocking=True)
            if not torch.isfinite(chunk).all():
                bad = start + int((~torch.isfinite(chunk)).any(dim=1).nonzero()[0, 0])
                raise GenlsError(f"{what} row {bad} contains NaN or inf")
            with torch.autocast(device_type=dev.type, dtype=torch.float16, enabled=bool(half)):
                y = fn(chunk)
            out[start : start + batch_size] = y.float().to(out_dev)
    finally:
        model.train(was_training)
    out = out.reshape(*lead, out_dim)
    return out.numpy() if as_numpy else out
