"""The 3DGS initialisation of Gaussians from points: SH DC colours, neighbour scales, opacity 0.1."""

from __future__ import annotations

import numpy as np
import torch

from genls_cli.splats import Gaussians, inverse_sigmoid


def knn_mean_sq_dist(points: torch.Tensor, k: int = 3) -> torch.Tensor:
    """Mean squared distance of each point to its k nearest other points (exact).

    A k-d tree (scipy's cKDTree, in float64) finds the k + 1 nearest points of each point; the
    first is the point itself (or a duplicate of it, at the same distance 0), so the other k are
    its k nearest others. O(N log N) time and O(N k) memory: a million points take seconds.
    """
    from scipy.spatial import cKDTree

    n = points.shape[0]
    if n <= 1:
        return torch.ones(n, device=points.device)
    k = min(k, n - 1)
    xyz = points.detach().cpu().double().numpy()
    bad = int((~np.isfinite(xyz).all(1)).sum())
    if bad:
        from genls_cli.errors import GenlsError

        raise GenlsError(f"initial points: {bad} of {n} are not finite (NaN or infinite coordinates)")
    dist, _ = cKDTree(xyz, balanced_tree=False).query(xyz, k=k + 1, workers=max(torch.get_num_threads(), 1))
    mean_sq = (dist[:, 1:] ** 2).mean(1)
    return torch.as_tensor(mean_sq, dtype=torch.float32, device=points.device)


def init_from_points(
    points: np.ndarray, colors: np.ndarray, sh_degree: int, device="cpu", opacity: float = 0.1
) -> Gaussians:
    """3DGS initialisation: colour to SH DC, isotropic scale from the 3 nearest neighbours
    (sqrt of the mean squared distance), identity rotation, opacity 0.1."""
    from genls_cli.formats.ply import rgb_to_sh_dc

    pts = torch.as_tensor(points, dtype=torch.float32, device=device)
    n = pts.shape[0]
    dist2 = knn_mean_sq_dist(pts).clamp_min(1e-7)
    k = (sh_degree + 1) ** 2
    dc = torch.as_tensor(rgb_to_sh_dc(np.asarray(colors, np.float32)), dtype=torch.float32, device=device)
    quats = torch.zeros(n, 4, device=device)
    quats[:, 0] = 1.0
    return Gaussians(
        means=pts.clone(),
        sh_dc=dc[:, None, :].clone(),
        sh_rest=torch.zeros(n, k - 1, 3, device=device),
        opacity_logits=inverse_sigmoid(torch.full((n,), opacity, device=device)),
        log_scales=torch.log(torch.sqrt(dist2))[:, None].repeat(1, 3),
        quats=quats,
    )
