"""What the browser gets: a fixed-seed subsample of the Gaussians as viser splats.

viser draws a Gaussian from its centre, its 3x3 covariance Σ = R diag(s²) Rᵀ (R from the
normalised wxyz quaternion, s = exp(log-scale)), one RGB colour and an opacity. The colour is the
SH DC term (``GaussianCloud.colors``): viser has no view-dependent colour, so higher SH bands are
dropped for display (they stay in the PLY and in anything exported).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from genls_cli.formats.ply import GaussianCloud

DEFAULT_MAX_SPLATS = 200_000


def display_index(n: int, max_splats: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of the Gaussians to display: all when ``n <= max_splats``, else
    ``max_splats`` drawn without replacement with ``seed`` (same file, same subsample)."""
    if max_splats < 1:
        raise ValueError("max_splats must be >= 1")
    if n <= max_splats:
        return np.arange(n, dtype=np.int64)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=max_splats, replace=False)).astype(np.int64)


def covariances(log_scales: np.ndarray, quats: np.ndarray) -> np.ndarray:
    """(n, 3, 3) float32 Σ = R diag(exp(2 log s)) Rᵀ, R of the (normalised) wxyz quaternions,
    the rasterizer's convention (genls_cli.ops.torch_backend.quat_to_rotmat)."""
    import torch

    from genls_cli.ops.torch_backend import quat_to_rotmat

    R = quat_to_rotmat(torch.from_numpy(np.asarray(quats, np.float32)))
    s2 = torch.from_numpy(np.exp(2.0 * np.asarray(log_scales, np.float64)).astype(np.float32))
    return ((R * s2[:, None, :]) @ R.transpose(1, 2)).numpy()


@dataclass
class Splats:
    index: np.ndarray  # (n,) rows of the cloud shown
    centers: np.ndarray  # (n, 3) float32
    covariances: np.ndarray  # (n, 3, 3) float32
    rgbs: np.ndarray  # (n, 3) float32 in [0, 1]: the SH DC colour
    opacities: np.ndarray  # (n, 1) float32 in [0, 1]

    @property
    def num(self) -> int:
        return int(len(self.index))


def splats(cloud: GaussianCloud, max_splats: int = DEFAULT_MAX_SPLATS, seed: int = 0) -> Splats:
    idx = display_index(cloud.num, max_splats, seed)
    return Splats(
        idx,
        np.ascontiguousarray(cloud.means[idx], np.float32),
        covariances(cloud.log_scales[idx], cloud.quats[idx]),
        cloud.colors()[idx].astype(np.float32),
        cloud.opacities()[idx, None].astype(np.float32),
    )
