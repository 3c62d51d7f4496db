"""What an autoencoder was trained on, in a few numbers: the feature mean and the leading
principal directions of the training features with their variances (numpy only).

An autoencoder file may carry them (tensors ``stats.mean`` (D,) float32, ``stats.directions``
(m, D) float16, ``stats.variances`` (m,) float32, plus ``feature_stats`` in its metadata; files
written before genls recorded them load without). They make the domain check of
docs/design.md, "Autoencoder fidelity" cheap: the share of a scene's feature energy about the
training mean that lies outside the span of the m directions (:meth:`FeatureStats.outside_share`),
against the same share of the training features themselves (``train_outside``).

Moments are accumulated in float64 (:class:`Moments`): n, the sum of the rows and the sum of
their outer products, over any number of files, in blocks; the same sums also give the
closed-form principal subspace of ``ae-pretrain --method pca``.

An autoencoder continued from another (``ae-pretrain --init``) has seen the parent's data and the
new corpus: :meth:`FeatureStats.pooled` merges the parent's recorded statistics with the new
corpus's moments by the pooled-moments formula (n = n₁ + n₂, mean = (n₁μ₁ + n₂μ₂)/n,
C = (n₁C₁ + n₂C₂)/n + n₁n₂/n² (μ₁ − μ₂)(μ₁ − μ₂)ᵀ). The parent's covariance is known through its
m directions and variances plus its total variance: the rest of the total is spread evenly over
the complement of the directions, so n, the mean and the total variance are exact, and the
directions are exact wherever the parent's covariance has rank <= m (otherwise they are the best
the record allows).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

STATS_PREFIX = "stats."
STATS_DIRECTIONS = 64  # leading directions kept: 64 x 512 float16 = 64 KiB


class Moments:
    """Running n, Σx and Σxxᵀ of feature rows, in float64 (rows are added in blocks)."""

    def __init__(self, dim: int) -> None:
        self.n = 0
        self.s1 = np.zeros(dim, np.float64)
        self.s2 = np.zeros((dim, dim), np.float64)

    def add(self, x: np.ndarray, block: int = 8192) -> None:
        for s in range(0, len(x), block):
            b = np.asarray(x[s : s + block], np.float64)
            self.n += len(b)
            self.s1 += b.sum(0)
            self.s2 += b.T @ b

    def second_moment(self) -> np.ndarray:
        """E[x xᵀ] (uncentered)."""
        return self.s2 / max(self.n, 1)

    def covariance(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, covariance about it), population normalisation."""
        mean = self.s1 / max(self.n, 1)
        return mean, self.second_moment() - np.outer(mean, mean)


def top_eigen(sym: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """(values (m,) descending, vectors (D, m)) of a symmetric matrix; each vector's sign fixed
    so that its largest-magnitude entry is positive (the same subspace, a reproducible basis)."""
    w, v = np.linalg.eigh((sym + sym.T) / 2)
    w, v = w[::-1][:m], v[:, ::-1][:, :m]
    signs = np.sign(v[np.abs(v).argmax(0), np.arange(v.shape[1])])
    return np.maximum(w, 0.0), v * np.where(signs == 0, 1.0, signs)


def principal_basis(mom: Moments, k: int) -> tuple[np.ndarray, float]:
    """(U (D, k): the orthonormal basis of the k-dim principal subspace of the moments' E[f fᵀ],
    the share of E|f|² that subspace holds): the PCA autoencoder's map, and where a residual
    autoencoder starts (:meth:`genls_cli.models.autoencoder.LanguageAutoencoder.start_at_linear`)."""
    sm = mom.second_moment()
    w, u = top_eigen(sm, min(k, len(mom.s1)))
    return u, float(w.sum() / max(np.trace(sm), 1e-12))


@dataclass
class FeatureStats:
    mean: np.ndarray  # (D,) float32
    directions: np.ndarray  # (m, D) float32, orthonormal rows, by decreasing variance
    variances: np.ndarray  # (m,) float32
    rows: int
    total_variance: float  # trace of the training covariance

    @classmethod
    def from_moments(cls, mom: Moments, m: int = STATS_DIRECTIONS) -> FeatureStats:
        mean, cov = mom.covariance()
        m = min(m, len(mean))
        w, v = top_eigen(cov, m)
        return cls(mean.astype(np.float32), v.T.astype(np.float32), w.astype(np.float32), mom.n, float(np.trace(cov)))

    def covariance(self) -> np.ndarray:
        """The (D, D) covariance this record describes: Σ variances·dᵢdᵢᵀ, plus what the total
        variance holds beyond them spread evenly over the complement of the directions."""
        v = self.directions.astype(np.float64)
        w = self.variances.astype(np.float64)
        d, m = v.shape[1], v.shape[0]
        rest = max(0.0, self.total_variance - float(w.sum())) / (d - m) if d > m else 0.0
        return (v.T * w) @ v + rest * (np.eye(d) - v.T @ v)

    @classmethod
    def pooled(cls, parent: FeatureStats, mom: Moments) -> FeatureStats:
        """The statistics of the parent's rows and the rows of ``mom`` together (module
        docstring), with as many directions as the parent records."""
        n1, n2 = int(parent.rows), int(mom.n)
        if n1 <= 0:
            return cls.from_moments(mom, len(parent.variances))
        mu2, c2 = mom.covariance()
        mu1 = parent.mean.astype(np.float64)
        n = n1 + n2
        gap = mu1 - mu2
        cov = (n1 * parent.covariance() + n2 * c2) / n + (n1 * n2 / n**2) * np.outer(gap, gap)
        total = (n1 * parent.total_variance + n2 * float(np.trace(c2))) / n + (n1 * n2 / n**2) * float(gap @ gap)
        w, v = top_eigen(cov, len(parent.variances))
        mean = (n1 * mu1 + n2 * mu2) / n
        return cls(mean.astype(np.float32), v.T.astype(np.float32), w.astype(np.float32), n, total)

    @property
    def train_outside(self) -> float:
        """The training features' own share of variance outside the m directions."""
        return float(max(0.0, 1.0 - self.variances.astype(np.float64).sum() / max(self.total_variance, 1e-12)))

    def outside_share(self, x: np.ndarray) -> float:
        """Share of Σ|x - mean|² over the rows of ``x`` (unit features) that lies outside the
        span of the directions: about ``train_outside`` for features like the training ones,
        towards 1 for features the autoencoder never saw."""
        c = np.asarray(x, np.float64) - self.mean
        total = float(np.einsum("ij,ij->", c, c))
        inside = c @ self.directions.T.astype(np.float64)
        return float(max(0.0, 1.0 - np.einsum("ij,ij->", inside, inside) / max(total, 1e-12)))

    def tensors(self) -> dict[str, np.ndarray]:
        return {
            STATS_PREFIX + "mean": np.ascontiguousarray(self.mean, np.float32),
            STATS_PREFIX + "directions": np.ascontiguousarray(self.directions, np.float16),
            STATS_PREFIX + "variances": np.ascontiguousarray(self.variances, np.float32),
        }

    def meta(self) -> dict[str, Any]:
        return {
            "rows": int(self.rows),
            "directions": int(len(self.variances)),
            "total_variance": float(self.total_variance),
            "train_outside_share": round(self.train_outside, 6),
        }

    @classmethod
    def from_file(cls, tensors: dict[str, np.ndarray], meta: dict[str, Any]) -> FeatureStats:
        """From the ``stats.*`` arrays and the ``feature_stats`` metadata of an autoencoder
        file (shapes checked by :func:`genls_cli.models.ae_file.check_architecture`)."""
        d = np.asarray(tensors[STATS_PREFIX + "directions"], np.float32)
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)  # float16 rounding
        return cls(
            np.asarray(tensors[STATS_PREFIX + "mean"], np.float32),
            d,
            np.asarray(tensors[STATS_PREFIX + "variances"], np.float32),
            int(meta.get("rows", 0)),
            float(meta["total_variance"]),
        )
