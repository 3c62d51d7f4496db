"""The autoencoder's decoder as numpy arrays: what a 3D query decodes latents with.

A 3D query only decodes latents: no rendering, no gradients, no GPU needed. The decoder is
Linear, ReLU, ..., Linear, then L2 normalisation (:class:`genls_cli.models.autoencoder.
LanguageAutoencoder` builds it so for every norm setting), which numpy's BLAS runs as fast as
torch does on a CPU. Loading it from the checkpoint with numpy alone spares a query the torch
import (1.5 s of a 2-core machine, more than a warm 3D query of a million Gaussians takes;
docs/design.md, "Relevancy and queries"). It gives the torch module's features to float32
rounding (tests/test_query_speed.py compares them).
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from genls_cli.errors import GenlsError
from genls_cli.models.ae_file import check_architecture, check_weights, checkpoint_header, read_weights

BATCH = 4096  # rows per pass: the activations stay in cache (65536 rows run 1.8x slower)
_EPS = 1e-6  # the torch module's F.normalize eps


class NumpyDecoder:
    """``layers`` = [(W (out, in) float32, b (out,) float32)], a ReLU between consecutive layers."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]]) -> None:
        self.layers = [(np.ascontiguousarray(W, np.float32), np.ascontiguousarray(b, np.float32)) for W, b in layers]
        self.latent_dim = self.layers[0][0].shape[1]
        self.feature_dim = self.layers[-1][0].shape[0]
        self._wt = [np.ascontiguousarray(W.T) for W, _ in self.layers]  # h @ Wᵀ as a plain GEMM

    @classmethod
    def from_module(cls, ae) -> NumpyDecoder:
        """The decoder of a torch :class:`~genls_cli.models.autoencoder.LanguageAutoencoder`
        (tests and in-process callers that hold the module)."""
        import torch

        mods = list(getattr(getattr(ae, "module", ae), "decoder", ()))
        lin, acts = mods[0::2], mods[1::2]
        if (
            not mods
            or len(lin) != len(acts) + 1
            or not all(isinstance(m, torch.nn.Linear) for m in lin)
            or not all(isinstance(m, torch.nn.ReLU) for m in acts)
        ):
            raise GenlsError("the autoencoder's decoder is not a chain of Linear and ReLU layers")
        return cls([(m.weight.detach().float().cpu().numpy(), m.bias.detach().float().cpu().numpy()) for m in lin])

    def __call__(self, z: np.ndarray, normalize: bool = True) -> np.ndarray:
        """(n, k) latents -> (n, D) unit features, float32; with ``normalize`` each latent is
        rescaled to unit length first (as :func:`genls_cli.models.autoencoder.decode` does)."""
        z = np.asarray(z, np.float32)
        out = np.empty((len(z), self.feature_dim), np.float32)
        for s in range(0, len(z), BATCH):
            out[s : s + BATCH] = self.raw(unit(z[s : s + BATCH]) if normalize else z[s : s + BATCH])
        return np.divide(out, np.maximum(row_norms(out), _EPS)[:, None], out=out)

    def dots(self, z: np.ndarray, texts: np.ndarray) -> np.ndarray:
        """(n, T) dot products of the unit features of the latents z (n, k), each rescaled to unit
        length first, with the rows of ``texts`` (T, D), a batch at a time, in the coordinates of
        :attr:`span` (the same numbers to float32 rounding, at 0.18 of 0.24 MMAC a latent for the
        default decoder): the (n, D) features are never held (a million would take 2 GB)."""
        z = np.asarray(z, np.float32)
        tt = np.ascontiguousarray((np.asarray(texts, np.float32) @ self.span[0]).T)  # (k, T)
        out = np.empty((len(z), tt.shape[1]), np.float32)
        for s in range(0, len(z), BATCH):
            out[s : s + BATCH] = self.span_features(z[s : s + BATCH]) @ tt
        return out

    @cached_property
    def span(self) -> tuple[np.ndarray, np.ndarray]:
        """(U (D, k), A (H + 1, k)): the last layer's outputs f = W h + b all lie in the span of U's
        k = min(D, H + 1) orthonormal columns, f = U g with coordinates g = [h, 1] A (A = Rᵀ of
        the QR factorisation [W, b] = U R). So |f| = |g| and f·t = g·(Uᵀt): a unit feature and
        its dot products need k, not D, numbers (257 of 512 for the default decoder)."""
        W, b = self.layers[-1]
        D, H = W.shape
        if H + 1 >= D:  # no smaller span: the coordinates are the features themselves
            return np.eye(D, dtype=np.float32), np.ascontiguousarray(np.concatenate([W.T, b[None]]))
        U, R = np.linalg.qr(np.concatenate([W, b[:, None]], 1).astype(np.float64))
        return np.ascontiguousarray(U, np.float32), np.ascontiguousarray(R.T, np.float32)

    def span_features(self, z: np.ndarray) -> np.ndarray:
        """(n, k) unit features of the latents z (each rescaled to unit length first) in the
        coordinates of :attr:`span`: ``span_features(z) @ span[0].T`` is ``self(z)`` to float32
        rounding. Not batched: pass at most a few thousand rows."""
        A = self.span[1]
        g = self.hidden(unit(np.asarray(z, np.float32))) @ A[:-1]
        g += A[-1]
        return np.divide(g, np.maximum(row_norms(g), _EPS)[:, None], out=g)

    def raw(self, z: np.ndarray) -> np.ndarray:
        """The last layer's output f(z), before the final L2 normalisation."""
        h = self.hidden(z)
        h = h @ self._wt[-1]
        h += self.layers[-1][1]
        return h

    def hidden(self, z: np.ndarray) -> np.ndarray:
        """The input of the last layer: the last ReLU's output (z itself for a one-layer decoder)."""
        h = z
        for (_, b), wt in zip(self.layers[:-1], self._wt[:-1]):
            h = h @ wt
            h += b
            np.maximum(h, 0.0, out=h)
        return h


def row_norms(x: np.ndarray) -> np.ndarray:
    """(n,) Euclidean norms of the rows of x (n, d) (np.linalg.norm's temporary of x² costs 4x)."""
    return np.sqrt(np.einsum("ij,ij->i", x, x))


def unit(z: np.ndarray) -> np.ndarray:
    """Rows rescaled to unit length; zero rows stay zero."""
    return z / np.maximum(np.linalg.norm(z, axis=-1, keepdims=True), 1e-9)


def load_numpy_decoder(path: str | Path) -> tuple[NumpyDecoder, dict[str, Any]]:
    """(the decoder of the genls autoencoder at ``path``, its metadata), read with numpy alone.
    The same one-line GenlsErrors as :func:`genls_cli.models.autoencoder.load_autoencoder` for a
    file that is not a genls autoencoder, weights that do not fit the recorded decoder, NaN
    weights, and weights whose sha256 is not the recorded one."""
    p, infos, meta = checkpoint_header(path)
    arch = check_architecture(p, infos, meta)  # before a weight is read
    widths = [arch["latent_dim"], *arch["decoder_dims"], arch["in_dim"]]
    arrays = read_weights(p, framework="np")
    check_weights(p, arrays, meta)
    return NumpyDecoder(
        [(arrays[f"decoder.{2 * i}.weight"], arrays[f"decoder.{2 * i}.bias"]) for i in range(len(widths) - 1)]
    ), meta
