"""The language field shared by fit-lang, query, eval and pca-viz: rendering the per-Gaussian
latents of all levels in one pass, and LERF's relevancy score."""

from __future__ import annotations

import torch

from genls_cli.fitting.gaussians import Gaussians
from genls_cli.formats.ply import LEVELS
from genls_cli.scenes import Camera

CANONICAL_PHRASES = ("object", "things", "stuff", "texture")
RELEVANCY_TEMPERATURE = 10.0


def camera_tensors(cam: Camera, device) -> tuple[torch.Tensor, torch.Tensor]:
    viewmat = torch.as_tensor(cam.viewmat, dtype=torch.float32, device=device)
    K = torch.as_tensor(cam.K, dtype=torch.float32, device=device)
    return viewmat, K


def stacked_latents(g: Gaussians, levels: tuple[str, ...] = LEVELS, normalize: bool = True) -> torch.Tensor:
    """(N, L*k): the levels' latents side by side, each L2-normalised per Gaussian (as LangSplat
    normalises a Gaussian's feature before blending)."""
    parts = []
    for level in levels:
        z = g.lang[level]
        parts.append(z / z.norm(dim=-1, keepdim=True).clamp_min(1e-9) if normalize else z)
    return torch.cat(parts, dim=1)


def render_language(g: Gaussians, cam: Camera, levels: tuple[str, ...] = LEVELS, backend: str = "auto",
                    features: torch.Tensor | None = None):
    """Render every level's latent map in ONE rasterization pass (one sort, one alpha walk).

    Returns ({level: (H, W, k)}, alpha (H, W, 1), the RasterOutput). ``features`` overrides the
    stacked latents (e.g. trainable ones during fitting)."""
    from genls_cli.ops import rasterize

    feats = stacked_latents(g, levels) if features is None else features
    viewmat, K = camera_tensors(cam, g.device)
    out = rasterize(g.means, g.quats, g.scales(), g.opacities(), feats, viewmat, K, cam.width, cam.height,
                    backend=backend)
    k = feats.shape[1] // len(levels)
    maps = {level: out.image[..., i * k:(i + 1) * k] for i, level in enumerate(levels)}
    return maps, out.alpha, out


def relevancy(features: torch.Tensor, positives: torch.Tensor, canonical: torch.Tensor,
              temperature: float = RELEVANCY_TEMPERATURE) -> torch.Tensor:
    """LERF relevancy of (..., D) features for (Q, D) queries against (M, D) canonical phrases:
    min over phrases of softmax(τ [φ·q, φ·c])[0] — which equals sigmoid(τ (φ·q − max_c φ·c)).
    Returns (..., Q) in (0, 1)."""
    pos = features @ positives.T  # (..., Q)
    neg = (features @ canonical.T).max(dim=-1, keepdim=True).values  # (..., 1)
    return torch.sigmoid(temperature * (pos - neg))
