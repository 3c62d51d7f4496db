"""A picture of the language field: the per-Gaussian features projected on their first three
principal components, shown as RGB.

Features (one level at a time): ``latent`` = the Gaussian's k-d latent, L2-normalised as it is
before blending; ``decoded`` = the autoencoder's 512-d decoding of that latent.

* Fit: ONE PCA for the whole scene (so a colour means the same feature in every view): the mean
  and the top three eigenvectors of the covariance (float32 products, float64 eigendecomposition)
  of a random subset of at most ``sample`` Gaussians
  (all of them when fewer; drawn with ``seed``). A component's sign is fixed so that its largest
  loading (in absolute value) is positive, so reruns give the same colours.
* Colours: every Gaussian is projected (decoded in batches of ``batch`` when ``decoded``); each
  component is mapped to [0, 1] linearly between its ``lo`` and ``hi`` percentiles (1 and 99) over
  the subset and clipped, component 1 -> red, 2 -> green, 3 -> blue. Percentiles rather than min
  and max keep a few outliers from washing the picture out.

Cost: decoding is the only heavy step, one MLP pass per Gaussian, whatever the subset; the fit
itself runs on the subset only (an SVD of at most ``sample`` x 512).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from genls_cli.errors import GenlsError
from genls_cli.choices import Space
from genls_cli.formats.ply import GaussianCloud, rgb_to_sh_dc

SPACES = tuple(s.value for s in Space)
DEFAULT_SAMPLE = 200_000
DEFAULT_BATCH = 65_536


@dataclass
class PCA:
    mean: torch.Tensor  # (D,)
    components: torch.Tensor  # (3, D), rows unit and orthogonal
    explained: list[float]  # fraction of the subset's variance per component
    lo: torch.Tensor  # (3,) lower percentile of each component over the subset
    hi: torch.Tensor  # (3,) upper percentile

    def project(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) @ self.components.T

    def colors(self, x: torch.Tensor) -> torch.Tensor:
        span = (self.hi - self.lo).clamp_min(1e-12)
        return ((self.project(x) - self.lo) / span).clamp(0.0, 1.0)


def unit_latents(z: torch.Tensor) -> torch.Tensor:
    return z / z.norm(dim=-1, keepdim=True).clamp_min(1e-9)


def features(latents: torch.Tensor, space: str, ae=None, batch: int = DEFAULT_BATCH) -> torch.Tensor:
    """Per-Gaussian features of ``space`` for (n, k) latents."""
    from genls_cli.models.autoencoder import decode

    if space not in SPACES:
        raise GenlsError(f"--space {space}: expected decoded or latent")
    z = unit_latents(latents.float())
    if space == "latent":
        return z
    if ae is None:
        raise GenlsError("--space decoded needs --ae (the autoencoder the latents were fitted with)")
    return decode(ae, z, batch_size=batch).float()


def fit_pca(x: torch.Tensor, lo: float = 1.0, hi: float = 99.0, n: int = 3) -> PCA:
    """PCA of the rows of ``x`` (the subset) with sign convention and percentile ranges."""
    if x.shape[0] < 2:
        raise GenlsError(f"PCA needs at least 2 Gaussians, got {x.shape[0]}")
    mean = x.double().mean(0)
    xc = x.float() - mean.float()
    cov = (xc.T @ xc).double() / (x.shape[0] - 1)  # D x D: cheap next to an SVD of the n x D subset
    evals, evecs = torch.linalg.eigh(cov)  # ascending
    order = torch.argsort(evals, descending=True)
    evals, comps = evals[order].clamp_min(0.0), evecs[:, order].T[:n]
    big = comps.abs().argmax(dim=1)
    signs = torch.sign(comps[torch.arange(comps.shape[0]), big])
    comps = comps * torch.where(signs == 0, torch.ones_like(signs), signs)[:, None]
    total = float(evals.sum())
    explained = [float(v) / total if total > 0 else 0.0 for v in evals[:n]]
    if comps.shape[0] < n:  # fewer dims than components: zero rows give a constant colour
        comps = torch.cat([comps, torch.zeros(n - comps.shape[0], x.shape[1], dtype=comps.dtype, device=x.device)])
        explained += [0.0] * (n - len(explained))
    xc = xc.double()
    proj = xc @ comps.T
    q = torch.tensor([lo / 100.0, hi / 100.0], dtype=proj.dtype, device=x.device)
    lo_v, hi_v = torch.quantile(proj, q, dim=0)
    return PCA(mean.float(), comps.float(), explained[:n], lo_v.float(), hi_v.float())


def pca_colors(latents: torch.Tensor, space: str, ae=None, sample: int = DEFAULT_SAMPLE, seed: int = 0,
               batch: int = DEFAULT_BATCH, lo: float = 1.0, hi: float = 99.0,
               progress: Callable[[int, int], None] | None = None) -> tuple[torch.Tensor, PCA, int]:
    """(N, 3) colours in [0, 1] of every Gaussian, the PCA, and the subset size."""
    n = latents.shape[0]
    if not 0.0 <= lo < hi <= 100.0:
        raise GenlsError(f"--percentiles {lo},{hi}: expected 0 <= low < high <= 100")
    gen = torch.Generator().manual_seed(seed)
    subset = torch.randperm(n, generator=gen)[:sample].sort().values if n > sample else torch.arange(n)
    subset = subset.to(latents.device)
    pca = fit_pca(features(latents[subset], space, ae, batch), lo, hi)
    out = torch.empty((n, 3), dtype=torch.float32, device=latents.device)
    for start in range(0, n, batch):
        out[start:start + batch] = pca.colors(features(latents[start:start + batch], space, ae, batch))
        if progress:
            progress(min(start + batch, n), n)
    return out, pca, int(subset.numel())


def colored_cloud(cloud: GaussianCloud, colors: np.ndarray) -> GaussianCloud:
    """The same Gaussians (geometry, opacity, SH degree kept), SH DC = the colour, the other SH
    coefficients zero, no latents and no metadata: loads in any 3DGS viewer."""
    sh = np.zeros_like(cloud.sh)
    sh[:, 0, :] = rgb_to_sh_dc(np.asarray(colors, np.float32))
    return GaussianCloud(means=cloud.means, sh=sh, opacity_logits=cloud.opacity_logits, log_scales=cloud.log_scales,
                         quats=cloud.quats)


def render_colors(g, colors: torch.Tensor, cam, background=(0.0, 0.0, 0.0), backend: str = "auto") -> np.ndarray:
    """(H, W, 3) float image in [0, 1] of the Gaussians ``g`` painted with ``colors``."""
    bg = torch.tensor(background, dtype=torch.float32, device=g.device)
    out = g.render(cam, colors.to(g.device).float().contiguous(), bg, backend)
    return out.image.clamp(0.0, 1.0).detach().cpu().numpy()
