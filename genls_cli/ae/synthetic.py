"""Synthetic CLIP-like features on a known low-dimensional manifold, written as genls scenes.

A feature is a smooth nonlinear function of a ``d*``-dimensional code ``z``::

    f(z) = normalise(offset * c + A @ tanh(W @ z + b))

with ``A`` (512 x hidden) random directions, ``W`` (hidden x d*) and ``b`` a random smooth map
shared by every scene (the "CLIP encoder"), and ``c`` one common direction that makes the features
anisotropic (mean pairwise cosine well above 0) like real CLIP features. The features therefore lie
on a ``d*``-dimensional manifold of the unit sphere that is curved (not a linear subspace: PCA
needs many more than ``d*`` components). Scenes differ in their codes: each scene is a mixture of
broad clusters ("objects") with scene-specific centres in ``[-1, 1]^d*``, so an autoencoder has to
learn the manifold, not one scene's clusters, to generalise to a new scene.

Written as ``<root>/<scene>/language_features/<image>.npz`` in the genls feature format (trivial
segmentation maps: one mask per row, each pixel of a 1 x M strip), so the CLI runs on real files.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from genls_cli.formats.features import FEATURE_DIR, make_features, write_features


@dataclass
class Manifold:
    """The shared smooth map from codes to unit features."""

    A: np.ndarray  # (D, hidden)
    W: np.ndarray  # (hidden, d)
    b: np.ndarray  # (hidden,)
    c: np.ndarray  # (D,) unit
    offset: float

    @property
    def intrinsic_dim(self) -> int:
        return int(self.W.shape[1])

    @property
    def feature_dim(self) -> int:
        return int(self.A.shape[0])

    def features(self, codes: np.ndarray) -> np.ndarray:
        """(N, d) codes -> (N, D) float32 unit features."""
        h = np.tanh(codes @ self.W.T + self.b)
        f = self.offset * self.c + h @ self.A.T
        return (f / np.linalg.norm(f, axis=1, keepdims=True)).astype(np.float32)


def make_manifold(
    intrinsic_dim: int, feature_dim: int = 512, hidden: int = 64, gain: float = 1.5, offset: float = 1.0, seed: int = 0
) -> Manifold:
    rng = np.random.default_rng([seed, 7001])
    A = rng.standard_normal((feature_dim, hidden)) / np.sqrt(hidden)
    W = rng.standard_normal((hidden, intrinsic_dim)) * gain / np.sqrt(intrinsic_dim)
    b = rng.uniform(-0.5, 0.5, hidden)
    c = rng.standard_normal(feature_dim)
    return Manifold(A, W, b, c / np.linalg.norm(c), offset)


def scene_codes(
    num: int, intrinsic_dim: int, rng: np.random.Generator, objects: int = 24, spread: float = 0.35
) -> np.ndarray:
    """Codes of one scene: a mixture of ``objects`` broad clusters with random centres."""
    centres = rng.uniform(-1.0, 1.0, (objects, intrinsic_dim))
    which = rng.integers(0, objects, num)
    return np.clip(centres[which] + spread * rng.standard_normal((num, intrinsic_dim)), -1.5, 1.5)


def write_synthetic_scenes(
    root: str | Path,
    num_scenes: int,
    intrinsic_dim: int = 8,
    images: int = 4,
    masks_per_image: int = 250,
    seed: int = 0,
    manifold_seed: int = 0,
    prefix: str = "scene",
    manifold: Manifold | None = None,
) -> list[Path]:
    """Write ``num_scenes`` scenes of ``images`` feature files each; returns the scene roots.

    Scenes are named ``{prefix}{i:03d}``; scene ``i`` draws its codes with seed ``[seed, i]``, so
    two calls with the same seeds write the same files.
    """
    manifold = manifold or make_manifold(intrinsic_dim, seed=manifold_seed)
    root = Path(root)
    scenes = []
    for s in range(num_scenes):
        rng = np.random.default_rng([seed, s])
        codes = scene_codes(images * masks_per_image, manifold.intrinsic_dim, rng)
        feats = manifold.features(codes)
        scenes.append(write_feature_scene(root / f"{prefix}{s:03d}", feats, images))
    return scenes


def write_feature_scene(scene: str | Path, features: np.ndarray, images: int = 1) -> Path:
    """Write the rows of ``features`` (n, D) as a scene of ``images`` genls feature files (nearly
    equal shares, each a 1 x M strip whose pixels are its masks at every level); returns it."""
    scene = Path(scene)
    for i, rows in enumerate(np.array_split(np.asarray(features, np.float32), images)):
        seg = np.broadcast_to(np.arange(len(rows), dtype=np.int32), (4, 1, len(rows)))
        write_features(scene / FEATURE_DIR / f"frame_{i:05d}.npz", make_features(rows, seg))
    return scene
