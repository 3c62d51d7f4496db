"""Adaptive density control of 3DGS (Kerbl et al. 2023, §5): clone, split, prune, opacity reset.

Statistics per Gaussian: the accumulated norm of its 2D-mean gradient (in 3DGS's NDC units, i.e.
the pixel gradient times W/2 and H/2), the number of views it was visible in, and the largest
screen radius it had.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from genls_cli.fitting.adam import Adam
from genls_cli.fitting.rgb_config import DensifyConfig
from genls_cli.ops.torch_backend import quat_to_rotmat
from genls_cli.splats import PARAMS, Gaussians, inverse_sigmoid


@dataclass
class DensifyStats:
    grad_accum: torch.Tensor  # (N,)
    denom: torch.Tensor  # (N,)
    max_radii: torch.Tensor  # (N,)

    @classmethod
    def zeros(cls, n: int, device) -> DensifyStats:
        z = lambda: torch.zeros(n, device=device)  # noqa: E731
        return cls(z(), z(), z())

    @torch.no_grad()
    def add(self, means2d_grad: torch.Tensor, radii: torch.Tensor, width: int, height: int) -> None:
        visible = (radii[:, 0] > 0) & (radii[:, 1] > 0)
        g = means2d_grad * means2d_grad.new_tensor([width / 2.0, height / 2.0])
        self.grad_accum[visible] += g[visible].norm(dim=-1)
        self.denom[visible] += 1
        r = radii.max(dim=1).values.to(self.max_radii.dtype)
        self.max_radii[visible] = torch.maximum(self.max_radii[visible], r[visible])

    def mean_grads(self) -> torch.Tensor:
        g = self.grad_accum / self.denom
        g[~torch.isfinite(g)] = 0.0
        return g

    def append(self, n_new: int) -> None:
        for name in ("grad_accum", "denom", "max_radii"):
            t = getattr(self, name)
            setattr(self, name, torch.cat([t, t.new_zeros(n_new)]))

    def keep(self, mask: torch.Tensor) -> None:
        for name in ("grad_accum", "denom", "max_radii"):
            setattr(self, name, getattr(self, name)[mask])


def _append(g: Gaussians, new: dict[str, torch.Tensor]) -> None:
    for name in PARAMS:
        setattr(g, name, torch.cat([getattr(g, name).detach(), new[name]]).contiguous())


@torch.no_grad()
def clone(g: Gaussians, opt: Adam, stats: DensifyStats, grads: torch.Tensor, cfg: DensifyConfig, extent: float) -> int:
    """Copy small Gaussians with large view-space gradients (under-reconstruction)."""
    mask = (grads >= cfg.grad_threshold) & (g.scales().max(dim=1).values <= cfg.percent_dense * extent)
    n = int(mask.sum())
    if n:
        _append(g, {name: getattr(g, name)[mask] for name in PARAMS})
        opt.append(n)
        stats.append(n)
    return n


@torch.no_grad()
def split(
    g: Gaussians,
    opt: Adam,
    stats: DensifyStats,
    grads: torch.Tensor,
    cfg: DensifyConfig,
    extent: float,
    generator: torch.Generator,
) -> int:
    """Replace large Gaussians with large gradients by ``split_copies`` smaller ones sampled from them."""
    n_before = g.num
    padded = torch.zeros(n_before, device=g.device)
    padded[: grads.shape[0]] = grads
    mask = (padded >= cfg.grad_threshold) & (g.scales().max(dim=1).values > cfg.percent_dense * extent)
    n = int(mask.sum())
    if n == 0:
        return 0
    k = cfg.split_copies
    stds = g.scales()[mask].repeat(k, 1)
    noise = torch.randn(stds.shape, generator=generator, device="cpu").to(g.device)
    samples = noise * stds
    rots = quat_to_rotmat(g.quats[mask]).repeat(k, 1, 1)
    new = {
        "means": torch.bmm(rots, samples[..., None])[..., 0] + g.means[mask].repeat(k, 1),
        "log_scales": torch.log(g.scales()[mask].repeat(k, 1) / (0.8 * k)),
        "quats": g.quats[mask].repeat(k, 1),
        "sh_dc": g.sh_dc[mask].repeat(k, 1, 1),
        "sh_rest": g.sh_rest[mask].repeat(k, 1, 1),
        "opacity_logits": g.opacity_logits[mask].repeat(k),
    }
    _append(g, new)
    opt.append(n * k)
    stats.append(n * k)
    keep = torch.cat([~mask, torch.ones(n * k, dtype=torch.bool, device=g.device)])
    prune_mask(g, opt, stats, keep)
    return n


@torch.no_grad()
def prune_mask(g: Gaussians, opt: Adam, stats: DensifyStats, keep: torch.Tensor) -> int:
    removed = int((~keep).sum())
    if removed:
        g.keep(keep)
        opt.keep(keep)
        stats.keep(keep)
    return removed


@torch.no_grad()
def prune(
    g: Gaussians, opt: Adam, stats: DensifyStats, cfg: DensifyConfig, extent: float, screen_size: float | None
) -> int:
    """Remove nearly transparent Gaussians and, after the first opacity reset, oversized ones."""
    drop = g.opacities() < cfg.min_opacity
    if screen_size is not None:
        drop |= stats.max_radii > screen_size
        drop |= g.scales().max(dim=1).values > cfg.max_world_fraction * extent
    return prune_mask(g, opt, stats, ~drop)


@torch.no_grad()
def densify_and_prune(
    g: Gaussians,
    opt: Adam,
    stats: DensifyStats,
    cfg: DensifyConfig,
    extent: float,
    screen_size: float | None,
    generator: torch.Generator,
) -> dict[str, int]:
    grads = stats.mean_grads()
    cloned = clone(g, opt, stats, grads, cfg, extent)
    splitted = split(g, opt, stats, grads, cfg, extent, generator)
    pruned = prune(g, opt, stats, cfg, extent, screen_size)
    stats.grad_accum.zero_()
    stats.denom.zero_()
    stats.max_radii.zero_()
    return {"cloned": cloned, "split": splitted, "pruned": pruned}


@torch.no_grad()
def inside_near_plane(g: Gaussians, viewmats: torch.Tensor) -> torch.Tensor:
    """True for the Gaussians that some camera of ``viewmats`` (T, 4, 4) culls at its near plane
    (centre depth <= NEAR_PLANE) while their 3σ sphere holds that camera: genls never draws them
    from there, so that view never supervises them, yet a renderer with a closer near plane (or
    one that clips per pixel) draws them over the whole picture (docs/design.md, "Densification
    schedule")."""
    from genls_cli.ops.constants import NEAR_PLANE

    hit = torch.zeros(g.num, dtype=torch.bool, device=g.device)
    reach = 3.0 * g.scales().max(dim=1).values
    for vm in viewmats.to(g.device, torch.float32):
        depth = g.means @ vm[2, :3] + vm[2, 3]
        center = -vm[:3, :3].T @ vm[:3, 3]
        hit |= (depth <= NEAR_PLANE) & ((g.means - center).norm(dim=1) < reach)
    return hit


@torch.no_grad()
def prune_inside_near_plane(g: Gaussians, opt: Adam, stats: DensifyStats, viewmats: torch.Tensor) -> int:
    return prune_mask(g, opt, stats, ~inside_near_plane(g, viewmats))


@torch.no_grad()
def reset_opacity(g: Gaussians, opt: Adam, value: float = 0.01) -> None:
    """Clamp every opacity to at most ``value`` (3DGS's periodic reset) and restart its moments."""
    g.opacity_logits = torch.minimum(
        g.opacity_logits, inverse_sigmoid(torch.tensor(value, device=g.device))
    ).contiguous()
    opt.reset_rows("opacity_logits")
