"""Gaussians as torch parameters (the splats that fit-rgb and fit-lang optimise and that query, pca-viz,
eval and the viewer render), their conversion to and from the PLY format, and taking a subset."""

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
        return rasterize(
            self.means,
            self.quats,
            self.scales(),
            self.opacities(),
            features,
            viewmat,
            K,
            cam.width,
            cam.height,
            background=background,
            backend=backend,
        )

    def keep(self, mask: torch.Tensor) -> None:
        """Keep only the rows ``mask`` selects (a bool mask or indices), in place: every parameter and
        latent, detached and contiguous. The numpy twin is :meth:`GaussianCloud.subset`."""
        for name in PARAMS:
            setattr(self, name, getattr(self, name).detach()[mask].contiguous())
        self.lang = {lv: z.detach()[mask].contiguous() for lv, z in self.lang.items()}

    def detached(self) -> Gaussians:
        """The same Gaussians with every tensor detached and contiguous (frozen for rendering)."""
        d = lambda x: x.detach().contiguous()  # noqa: E731
        return Gaussians(
            **{name: d(getattr(self, name)) for name in PARAMS}, lang={lv: d(z) for lv, z in self.lang.items()}
        )

    @classmethod
    def from_cloud(cls, cloud: GaussianCloud, device: str | torch.device = "cpu") -> Gaussians:
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32, device=device)  # noqa: E731
        return cls(
            means=t(cloud.means),
            sh_dc=t(cloud.sh[:, :1]),
            sh_rest=t(cloud.sh[:, 1:]),
            opacity_logits=t(cloud.opacity_logits),
            log_scales=t(cloud.log_scales),
            quats=t(cloud.quats),
            lang={k: t(v) for k, v in cloud.lang.items()},
        )

    def to_cloud(self, meta: dict[str, str] | None = None) -> GaussianCloud:
        n = lambda x: x.detach().float().cpu().numpy()  # noqa: E731
        return GaussianCloud(
            means=n(self.means),
            sh=np.concatenate([n(self.sh_dc), n(self.sh_rest)], 1),
            opacity_logits=n(self.opacity_logits),
            log_scales=n(self.log_scales),
            quats=n(self.quats),
            lang={k: n(v) for k, v in self.lang.items()},
            meta=dict(meta or {}),
        )


def inverse_sigmoid(x: torch.Tensor) -> torch.Tensor:
    return torch.log(x / (1 - x))
