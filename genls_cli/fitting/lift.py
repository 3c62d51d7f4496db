"""The training-free lift (after Occam's LGS) and the coverage sums every method's language
support comes from: per Gaussian, the rendering-weight sums over the training views, from one
forward + backward per view (see genls_cli/fitting/lang.py)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from genls_cli.errors import GenlsError
from genls_cli.fitting.lang_targets import EPS, FrozenGeometry, Progress, ViewTargets


@dataclass
class LiftSums:
    """Per-Gaussian sums over the training views (L levels, k latent channels)."""

    weighted: torch.Tensor  # (N, L, k): Σ_p w_ip · target_p over covered pixels
    covered: torch.Tensor  # (N, L): Σ_p w_ip over covered pixels
    total: torch.Tensor  # (N,): Σ_p w_ip over all pixels

    @property
    def seen(self) -> torch.Tensor:
        return self.total > 0

    def support(self, min_coverage: float) -> torch.Tensor:
        """(N, L) bool: the Gaussian carries language at the level (see the module docstring)."""
        return (self.covered > 0) & (self.covered >= min_coverage * self.total[:, None])

    def latents(self, min_coverage: float) -> torch.Tensor:
        """(N, L, k): the normalised weighted means, zero where there is no support."""
        z = self.weighted / self.weighted.norm(dim=-1, keepdim=True).clamp_min(EPS)
        return z * self.support(min_coverage)[..., None]


def lift_sums(geom: FrozenGeometry, views: Sequence[ViewTargets], progress: Progress | None = None) -> LiftSums:
    """One forward + backward per view; see the module docstring."""
    if not views:
        raise GenlsError("no training views to lift from")
    L, k = views[0].seg.shape[0], views[0].k
    channels = L * k + L + 1
    feats = torch.zeros(geom.num, channels, device=geom.device, requires_grad=True)
    acc = torch.zeros(geom.num, channels, device=geom.device, dtype=torch.float64)
    for i, view in enumerate(views):
        out = geom.render(feats, view.camera)
        targets, mask = view.dense()
        ones = torch.ones_like(mask[..., :1])
        (grad,) = torch.autograd.grad(out.image, feats, torch.cat([targets, mask, ones], -1))
        acc += grad.double()
        if progress:
            progress("lift", i + 1, len(views))
    acc = acc.float()
    return LiftSums(acc[:, : L * k].reshape(-1, L, k), acc[:, L * k : L * k + L], acc[:, -1])
