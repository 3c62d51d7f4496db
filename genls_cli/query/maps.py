"""2D: render a language field from a camera, decode the latent maps, score them against queries.

One rasterization pass renders, for every level, the k latent channels (each Gaussian's latent
L2-normalised before blending, as LangSplat does) and one *support* channel: the rendering
weight of Gaussians that carry a latent at that level. Pixels whose support is below
``MIN_SUPPORT`` show no language (mostly unsegmented surfaces) and score 0 for every query.
Rendered latents are blends, shorter than the unit latents the autoencoder was trained on; they
are normalised per pixel before decoding, which puts them back on the latent sphere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from genls_cli.query.field import LangField
from genls_cli.query.relevancy import MIN_SUPPORT, Queries
from genls_cli.scenes import Camera

DECODE_BATCH = 65536


@dataclass
class RenderedField:
    latents: dict[str, torch.Tensor]  # level -> (H, W, k), as blended (not normalised)
    support: dict[str, torch.Tensor]  # level -> (H, W) in [0, 1]
    alpha: torch.Tensor  # (H, W)

    def language_mask(self, level: str, min_support: float = MIN_SUPPORT) -> torch.Tensor:
        return self.support[level] >= min_support


@torch.no_grad()
def render_field(
    field: LangField, cam: Camera, levels: tuple[str, ...] | None = None, backend: str = "auto"
) -> RenderedField:
    """All ``levels``' latent maps and support maps in ONE pass (L·(k+1) channels)."""
    levels = field.check_levels(levels)
    g = field.gaussians
    k = field.latent_dim
    parts, flags = [], []
    for lv in levels:
        z = g.lang[lv]
        norm = z.norm(dim=-1, keepdim=True)
        parts.append(z / norm.clamp_min(1e-9))
        flags.append((norm > 0).to(z.dtype))
    feats = torch.cat(parts + flags, dim=1).contiguous()
    out = g.render(cam, feats, backend=backend)
    img = out.image
    L = len(levels)
    lat = {lv: img[..., i * k : (i + 1) * k] for i, lv in enumerate(levels)}
    sup = {lv: img[..., L * k + i] for i, lv in enumerate(levels)}
    return RenderedField(lat, sup, out.alpha[..., 0])


@torch.no_grad()
def decode_map(
    ae, latent_map: torch.Tensor, batch_size: int = DECODE_BATCH, normalize: bool = True, half: bool | None = None
) -> torch.Tensor:
    """(..., k) rendered latents -> (..., D) unit CLIP-space features, decoded in batches.

    ``normalize`` rescales each latent to unit length first (see the module docstring); zero
    latents stay zero and decode to whatever the decoder gives for 0 (mask them out). ``half``:
    fp16 autocast (None: on CUDA)."""
    from genls_cli.models.autoencoder import decode

    return decode(ae, latent_map, batch_size=batch_size, half=half, normalize=normalize)


@torch.no_grad()
def relevancy_maps(
    field: LangField,
    cam: Camera,
    queries: Queries,
    levels: tuple[str, ...] | None = None,
    backend: str = "auto",
    rendered: RenderedField | None = None,
    min_support: float = MIN_SUPPORT,
    batch_size: int = DECODE_BATCH,
    normalize: bool = True,
    half: bool | None = None,
) -> dict[str, torch.Tensor]:
    """{level: (H, W, Q) relevancy}, 0 where the level has no language (support < min_support;
    ``min_support`` 0 scores every pixel). ``normalize``, ``half``: as in :func:`decode_map`
    (:class:`genls_cli.query.relevancy.MapRules` holds the genls and LangSplat settings).

    Decoding is exact (the autoencoder's decoder on every pixel whose support passes), a batch of
    pixels at a time, each batch reduced to its Q scores at once: the decoded 512-d maps are never
    held whole (at 1080p they would take 3 GB a level)."""
    levels = field.check_levels(levels)
    r = rendered if rendered is not None else render_field(field, cam, levels, backend)
    out = {}
    for lv in levels:
        lat = r.latents[lv]
        H, W, _ = lat.shape
        keep = (
            r.language_mask(lv, min_support)
            if min_support > 0
            else torch.ones(H, W, dtype=torch.bool, device=lat.device)
        )
        rel = torch.zeros(H, W, queries.num, dtype=torch.float32, device=lat.device)
        if bool(keep.any()):
            kept = lat[keep]
            scores = np.empty((kept.shape[0], queries.num), np.float32)
            pos, neg = queries.tensors(lat.device)
            for s in range(0, kept.shape[0], batch_size):
                f = decode_map(field.ae, kept[s : s + batch_size], batch_size, normalize, half)
                # the dot products on the device, the relevancy rule (numpy) on the few columns
                scores[s : s + batch_size] = queries.scores_from_dots(
                    (f @ pos.T).cpu().numpy(), (f @ neg.T).cpu().numpy()
                )
            rel[keep] = torch.from_numpy(scores).to(lat.device)
        out[lv] = rel
    return out
