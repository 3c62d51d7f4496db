"""LangSplat's gradient fit of the latents (see genls_cli/fitting/lang.py): per-level normalisation
before blending, the masked L1 + cosine loss, Adam over one random training view per iteration."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch

from genls_cli.fitting.adam import Adam
from genls_cli.fitting.lang_targets import EPS, FrozenGeometry, ViewTargets

if TYPE_CHECKING:
    from genls_cli.fitting.lang_config import LangConfig


def normalize_levels(z: torch.Tensor, num_levels: int) -> torch.Tensor:
    """(N, L·k) -> each level's k-block L2-normalised per Gaussian (zero blocks stay zero)."""
    n = z.shape[0]
    blocks = z.reshape(n, num_levels, -1)
    return (blocks / blocks.norm(dim=-1, keepdim=True).clamp_min(EPS)).reshape(n, -1)


def masked_losses(rendered: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor, k: int):
    """Per level (L1 over covered pixels and channels, mean 1 − cos over covered pixels, pixel count).

    rendered, targets (H, W, L·k); mask (H, W, L)."""
    H, W, L = mask.shape
    r = rendered.reshape(H, W, L, k)
    t = targets.reshape(H, W, L, k)
    count = mask.sum((0, 1))  # (L,)
    denom = count.clamp_min(1.0)
    l1 = ((r - t).abs().mean(-1) * mask).sum((0, 1)) / denom
    cos = torch.nn.functional.cosine_similarity(r, t, dim=-1, eps=1e-8)
    one_minus_cos = ((1.0 - cos) * mask).sum((0, 1)) / denom
    return l1, one_minus_cos, count


class GradientFitter:
    """LangSplat's optimisation of the latents of all levels at once (one L·k-channel pass).

    Initial latents: LangSplat starts from zeros, but zero is the singular point of the
    normalisation before blending (z / max(|z|, ε) has gradient 1/ε there): the first gradient
    is ~1e9 times too large and fills Adam's second moment, which then shrinks every step for
    thousands of iterations (measured: no progress at all between 250 and 500 iterations).
    genls starts from random directions of length ``cfg.init_norm`` (0.1: short enough that the
    early steps of size lr turn the directions fast). With ``init`` (lift+gradient) the lifted
    latents are the start; zero (unsupported) rows there get the same random start.
    """

    def __init__(
        self, geom: FrozenGeometry, views: Sequence[ViewTargets], cfg: LangConfig, init: torch.Tensor | None = None
    ):
        self.geom, self.views, self.cfg = geom, list(views), cfg
        self.L, self.k = views[0].seg.shape[0], views[0].k
        self.generator = torch.Generator().manual_seed(cfg.seed)
        rand = torch.randn(geom.num, self.L, self.k, generator=self.generator)
        z0 = cfg.init_norm * rand / rand.norm(dim=-1, keepdim=True)  # init_norm 0: LangSplat's zeros
        if init is not None:
            init = init.reshape(geom.num, self.L, self.k).to(z0)
            z0 = torch.where(init.norm(dim=-1, keepdim=True) > 0, init, z0)
        z0 = z0.reshape(geom.num, -1)
        self.z = z0.to(geom.device).requires_grad_(True)
        self.opt = Adam({"lang": self.z}, {"lang": cfg.lr})
        self.order: list[int] = []
        self.iteration = 0

    def _next_view(self) -> ViewTargets:
        if not self.order:
            self.order = torch.randperm(len(self.views), generator=self.generator).tolist()
        return self.views[self.order.pop()]

    def step(self) -> dict[str, float]:
        view = self._next_view()
        out = self.geom.render(normalize_levels(self.z, self.L), view.camera)
        targets, mask = view.dense()
        l1, omc, count = masked_losses(out.image, targets, mask, self.k)
        present = (count > 0).to(l1.dtype)
        loss = ((l1 + self.cfg.cos_weight * omc) * present).sum()
        self.z.grad = None
        if loss.requires_grad:
            loss.backward()
            self.opt.step({"lang": self.z})
        self.iteration += 1
        return {"loss": float(loss.detach())}

    def latents(self) -> torch.Tensor:
        """(N, L, k) normalised."""
        with torch.no_grad():
            return normalize_levels(self.z.detach(), self.L).reshape(self.geom.num, self.L, self.k)


def fit_gradient(
    geom: FrozenGeometry,
    views: Sequence[ViewTargets],
    cfg: LangConfig,
    iterations: int,
    init: torch.Tensor | None = None,
    progress=None,
) -> tuple[torch.Tensor, float | None]:
    """``iterations`` GradientFitter steps from ``init`` (or the random start): the (N, L, k)
    normalised latents and the mean loss of the last 100 steps (None without steps)."""
    fitter = GradientFitter(geom, views, cfg, init=init)
    recent: list[float] = []
    for it in range(iterations):
        info = fitter.step()
        recent.append(info["loss"])
        del recent[:-100]
        if progress and ((it + 1) % 10 == 0 or it + 1 == iterations):
            progress("gradient", it + 1, iterations)
    return fitter.latents(), (sum(recent) / len(recent) if recent else None)
