"""The autoencoder's decoder as numpy arrays: what a 3D query decodes latents with.

A 3D query only decodes latents: no rendering, no gradients, no GPU needed. The decoder is
Linear, ReLU, ..., Linear, then L2 normalisation (:class:`genls_cli.models.autoencoder.
LanguageAutoencoder` builds it so for every norm setting; a residual decoder is folded into such
a chain exactly: :func:`genls_cli.models.ae_file.decoder_chain`), which numpy's BLAS runs as fast as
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

from genls_cli.models.ae_file import check_architecture, check_weights, checkpoint_header, decoder_chain, read_weights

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
        ae = getattr(ae, "module", ae)
        arrays = {k: v.detach().float().cpu().numpy() for k, v in ae.state_dict().items() if k.startswith("decoder")}
        return cls(decoder_chain(arrays, ae.config()))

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

    def exact_dots(self, z: np.ndarray, texts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((n, T) float64 dot products of the unit features of the latents z with the rows of
        ``texts``, (n,) a proven bound on their distance from the real-arithmetic values): what
        every 3D decision is made on (docs/design.md, "Exactness under rounding"). The latent is
        rescaled to unit length in float32 (:func:`unit`, a function of the row alone: that
        rounding is part of the definition); the decoder then runs in float64 in span
        coordinates, and :func:`forward_constants` bounds the error: about 1e-10 for the
        default decoder, where float32 rounding differs between batches and CPUs by 1e-7."""
        T = np.asarray(texts, np.float32).astype(np.float64)
        phi, err = self.exact_span_features(z)
        tmax = float(np.sqrt((T * T).sum(-1)).max(initial=0.0))
        return phi @ (T @ self._span64[0]).T, err * tmax * (1 + 1e-9)

    def exact_span_features(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((n, k) float64 unit features of the latents z in the coordinates of the float64 span
        (:attr:`_span64`), (n,) a bound on |φ̂·Uᵀt − φ·t| for every unit text t): the float64
        decode of :meth:`exact_dots` (the dot products with the texts add γ_{D+k} of |t|, in the
        bound)."""
        z = np.asarray(z, np.float32)
        A = self._span64[1]
        out = np.empty((len(z), A.shape[1]))
        gn = np.empty(len(z))
        for s in range(0, len(z), BATCH):
            g = self.hidden(unit(z[s : s + BATCH]), float64=True) @ A[:-1]
            g += A[-1]
            gn[s : s + BATCH] = np.sqrt(np.einsum("ij,ij->i", g, g))
            out[s : s + BATCH] = g / gn[s : s + BATCH, None]
        return out, norm_error(self.rounding64, gn, 1.0)

    @cached_property
    def spectral_norms(self) -> list[float]:
        """‖W_l‖₂ of every layer (float64 SVD, rounded up): what the grouped bound needs."""
        return [_spec(W) for W, _ in self._layers64]

    @cached_property
    def _layers64(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return [(W.astype(np.float64), b.astype(np.float64)) for W, b in self.layers]

    @cached_property
    def _wt64(self) -> list[np.ndarray]:
        return [np.ascontiguousarray(W.T) for W, _ in self._layers64]

    @cached_property
    def _span64(self) -> tuple[np.ndarray, np.ndarray]:
        """:attr:`span` in float64 (U, A = Rᵀ of the QR of [W, b], not rounded to float32)."""
        W, b = self._layers64[-1]
        D, H = W.shape
        if H + 1 >= D:
            return np.eye(D), np.concatenate([W.T, b[None]])
        U, R = np.linalg.qr(np.concatenate([W, b[:, None]], 1))
        return U, np.ascontiguousarray(R.T)

    @cached_property
    def rounding64(self) -> dict:
        """The constants of :func:`norm_error` for :meth:`exact_dots`."""
        return forward_constants(self._layers64, U64, self._span64)

    def exact_ints(self, z: np.ndarray, texts: np.ndarray) -> tuple[list[int], int, int]:
        """One latent's dot products in exact arithmetic, for the rare decision that
        :meth:`exact_dots`'s bound cannot settle: (N_t for every text, S, e) with φ·t = N_t /
        √S · 2^e... precisely φ·t = N_t / √S, N_t and S integers scaled by a common power of two
        that cancels: every float32 or float64 input is an integer times a power of two, so the
        ReLU decoder on the float32 unit latent (:func:`unit`) is computed without any rounding
        (Python integers; about 0.1 s a latent for the default decoder)."""
        u = unit(np.asarray(z, np.float32)[None])[0]
        h, e = _ints(u.astype(np.float64), 0)  # value = h · 2^-e
        for i, (W, b) in enumerate(self._layers64):
            Wi, ew = _ints(W, 0)
            acc = Wi.dot(h)  # scale 2^-(e + ew)
            bi, _ = _ints(b, e + ew)
            h, e = acc + bi, e + ew
            if i < len(self.layers) - 1:
                h = np.array([max(v, 0) for v in h], dtype=object)
        Ti, et = _ints(np.asarray(texts, np.float32).astype(np.float64), 0)
        return [int(v) for v in Ti.dot(h)], int(h.dot(h)), et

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

    def hidden(self, z: np.ndarray, float64: bool = False) -> np.ndarray:
        """The input of the last layer: the last ReLU's output (z itself for a one-layer decoder);
        with ``float64`` in float64 throughout (z cast first)."""
        h = z.astype(np.float64) if float64 else z
        layers = self._layers64 if float64 else self.layers
        wts = self._wt64 if float64 else self._wt
        for (_, b), wt in zip(layers[:-1], wts[:-1]):
            h = h @ wt
            h += b
            np.maximum(h, 0.0, out=h)
        return h


U64 = 2.0**-53  # float64's unit roundoff


def gamma(n: int, u: float = U64) -> float:
    """γ_n = n·u/(1 − n·u): a sum of n products computed in floating point, in any order (any
    BLAS blocking, FMA or not), is within γ_n·Σ|a_i||b_i| of the real one (Higham, Accuracy and
    Stability of Numerical Algorithms, 3.1)."""
    return n * u / (1.0 - n * u)


def _spec(x: np.ndarray) -> float:
    """Spectral norm, √λ_max of the smaller Gram matrix (an SVD of the same matrix took 0.5 s in a
    query process whose BLAS threads wait on busy cores), rounded up past float64's rounding of
    the Gram matrix and the eigenvalue (relative 1e-12, plus 1e-300)."""
    if not x.size:
        return 0.0
    x = np.asarray(x, np.float64)
    g = x.T @ x if x.shape[1] <= x.shape[0] else x @ x.T
    return float(np.sqrt(max(float(np.linalg.eigvalsh(g)[-1]), 0.0))) * (1 + 1e-12) + 1e-300


def _spec_bound(x: np.ndarray) -> float:
    """A cheap upper bound on the spectral norm of x and of |x|: √(‖x‖₁‖x‖∞) (no SVD; for the
    float64 error terms, where a looser bound costs nothing)."""
    if not x.size:
        return 0.0
    a = np.abs(x)
    return float(np.sqrt(a.sum(0).max() * a.sum(1).max())) * (1 + 1e-12)


def forward_constants(layers, u: float, span) -> dict:
    """Norm-wise bounds on the decoder's forward error from an exactly given unit input, in
    arithmetic of unit roundoff ``u``. With ‖·‖ spectral norms: a layer computed as fl(W x̂ + b)
    is within γ_{K+1}(|W||x̂| + |b|) of W x̂ + b (K inputs) and ReLU is 1-Lipschitz, so
    e_l = ‖W_l‖ e_{l−1} + γ_{K+1}(‖|W_l|‖ ĥ_{l−1} + ‖b_l‖) bounds the hidden state's error and
    ĥ_l = (‖|W_l|‖ ĥ_{l−1} + ‖b_l‖)(1 + γ_{K+1}) its computed norm, from e_0 = 0, ĥ_0 = 1 + k·u.
    The last layer in span coordinates (``span`` = (U, A)): ĝ = fl([ĥ, 1] A), and U ĝ is within
    E = σ_max γ_{H+2} ‖|A|‖ ĥ' + Δ ĥ' + ‖W_L‖ e of the real f = W_L h + b_L (ĥ' = |[ĥ, 1]|,
    Δ = ‖U Aᵀ − [W_L, b_L]‖, σ the singular values of U, ω ≥ |σ − 1|)."""
    k = layers[0][0].shape[1]
    e, hb = 0.0, 1.0 + k * u
    for W, b in layers[:-1]:
        g = gamma(W.shape[1] + 1, u)
        sa, nb = _spec_bound(W), float(np.linalg.norm(b))
        e = sa * e + g * (sa * hb + nb)
        hb = (sa * hb + nb) * (1 + g)
    WL, bL = layers[-1]
    hh = float(np.hypot(hb, 1.0)) * (1 + u)
    U, A = span
    ev = np.linalg.eigvalsh(U.T @ U)  # σ(U)² (U is D x k, D ≥ k)
    smin, smax = float(np.sqrt(max(ev[0], 0.0))) * (1 - 1e-12), float(np.sqrt(ev[-1])) * (1 + 1e-12)
    delta = _spec(U @ A.T - np.concatenate([WL, bL[:, None]], 1))
    E = smax * gamma(A.shape[0] + 1, u) * _spec_bound(A) * hh + delta * hh + _spec_bound(WL) * e
    omega = max(abs(smax - 1.0), abs(1.0 - smin))
    return {"u": u, "E": E, "omega": omega, "smin": smin, "smax": smax, "k": U.shape[1], "D": U.shape[0]}


def norm_error(c: dict, norms: np.ndarray, tmax: float) -> np.ndarray:
    """(n,) bound on |d − φ·t| for :meth:`NumpyDecoder.exact_dots`' d, from each row's computed
    |ĝ| (``norms``), the constants ``c`` of :func:`forward_constants` and |t| ≤ ``tmax``: the
    direction of U ĝ is within 2E/|f| of f's, |f| ≥ σ_min |ĝ|(1 − γ) − E; dividing by |ĝ|
    instead of |U ĝ| costs 2ω; Uᵀt, the norm, the division and the dot product add γ_{D+k+4}.
    Infinite where |f| is not bounded away from 0."""
    g = gamma(c["D"] + c["k"] + 4, c["u"])
    f_lo = c["smin"] * np.asarray(norms, np.float64) * (1 - g) - c["E"]
    with np.errstate(divide="ignore"):
        direction = np.where(f_lo > 0, 2.0 * c["E"] / np.maximum(f_lo, 1e-300), np.inf)
    return tmax * (direction + 2 * c["omega"] / (1 - c["omega"]) + 4 * g * (c["smax"] + 1)) * (1 + 1e-6)


def _ints(x: np.ndarray, scale: int) -> tuple[np.ndarray, int]:
    """(object array of Python ints I, e) with x = I · 2^-e exactly, e ≥ ``scale`` (float64 x)."""
    flat = np.asarray(x, np.float64).ravel()
    m, ex = np.frexp(flat)  # x = m · 2^ex, m a 53-bit fraction
    mi = (m * 2.0**53).astype(np.int64)
    e = max(scale, int(53 - ex.min()) if flat.size else scale)
    out = np.array([int(a) << int(e - 53 + b) for a, b in zip(mi, ex)], dtype=object)
    return out.reshape(np.shape(x)), e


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
    arrays = read_weights(p, framework="np")
    check_weights(p, arrays, meta)
    return NumpyDecoder(decoder_chain(arrays, arch)), meta
