"""Gaussians as torch parameters, and their conversion to and from the PLY format."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from genls_cli.formats.ply import GaussianCloud

PARAMS = ("means", "sh_dc", "sh_rest", "opacity_logits", "log_scales", "quats")


@dataclass
class Gaussians:
    """Stored (pre-activation) parameters, 3DGS layout: sh_dc (N, 1, 3), sh_rest (N, K-1, 3)."""

    means: torch.Tensor
    sh_dc: torch.Tensor
    sh_rest: torch.Tensor
    opacity_logits: torch.Tensor
    log_scales: torch.Tensor
    quats: torch.Tensor
    lang: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def num(self) -> int:
        return int(self.means.shape[0])

    @property
    def max_sh_degree(self) -> int:
        return int(round((self.sh_rest.shape[1] + 1) ** 0.5)) - 1

    @property
    def device(self) -> torch.device:
        return self.means.device

    def params(self) -> dict[str, torch.Tensor]:
        return {name: getattr(self, name) for name in PARAMS}

    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    def scales(self) -> torch.Tensor:
        return torch.exp(self.log_scales)

    def sh(self) -> torch.Tensor:
        return torch.cat([self.sh_dc, self.sh_rest], 1)

    def colors(self, camera_center: torch.Tensor, degree: int) -> torch.Tensor:
        """View-dependent RGB as 3DGS computes it: SH of the direction from the camera, + 0.5, >= 0."""
        from genls_cli.ops import eval_sh

        degree = min(degree, self.max_sh_degree)
        k = (degree + 1) ** 2
        sh = self.sh()[:, :k]
        if degree == 0:
            return torch.clamp_min(eval_sh(0, sh, self.means) + 0.5, 0.0)
        dirs = self.means - camera_center[None, :]
        return torch.clamp_min(eval_sh(degree, sh, dirs) + 0.5, 0.0)

    def render(self, cam, features: torch.Tensor, background: torch.Tensor | None = None, backend: str = "auto"):
        """Rasterize (N, C) ``features`` of these Gaussians from camera ``cam`` (a scenes.Camera)."""
        from genls_cli.ops import rasterize

        viewmat, K = cam.tensors(self.device)
        return rasterize(self.means, self.quats, self.scales(), self.opacities(), features, viewmat, K,
                         cam.width, cam.height, background=background, backend=backend)

    @classmethod
    def from_cloud(cls, cloud: GaussianCloud, device: str | torch.device = "cpu") -> "Gaussians":
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32, device=device)  # noqa: E731
        return cls(
            means=t(cloud.means), sh_dc=t(cloud.sh[:, :1]), sh_rest=t(cloud.sh[:, 1:]),
            opacity_logits=t(cloud.opacity_logits), log_scales=t(cloud.log_scales), quats=t(cloud.quats),
            lang={k: t(v) for k, v in cloud.lang.items()},
        )

    def to_cloud(self, meta: dict[str, str] | None = None) -> GaussianCloud:
        n = lambda x: x.detach().float().cpu().numpy()  # noqa: E731
        return GaussianCloud(
            means=n(self.means), sh=np.concatenate([n(self.sh_dc), n(self.sh_rest)], 1),
            opacity_logits=n(self.opacity_logits), log_scales=n(self.log_scales), quats=n(self.quats),
            lang={k: n(v) for k, v in self.lang.items()}, meta=dict(meta or {}),
        )


def inverse_sigmoid(x: torch.Tensor) -> torch.Tensor:
    return torch.log(x / (1 - x))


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


def init_from_points(points: np.ndarray, colors: np.ndarray, sh_degree: int, device="cpu",
                     opacity: float = 0.1) -> Gaussians:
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
