"""Per-view relevancy maps of a language field: render all levels' latents in one pass, decode
with the autoencoder in chunks, score every text query against LERF's canonical phrases.

The decoded 512-d maps are never held whole (at 1080p, three levels and 512 floats a pixel they
would take 12 GB): each chunk of latents is decoded and immediately reduced to its Q relevancy
values.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from genls_cli.fitting.gaussians import Gaussians
from genls_cli.langfield import CANONICAL_PHRASES, relevancy, render_language
from genls_cli.models.autoencoder import LanguageAutoencoder, decode
from genls_cli.scenes import Camera

DEFAULT_CHUNK = 1 << 18  # latents decoded per step


def relevancy_maps(ae: LanguageAutoencoder, latents: torch.Tensor, positives: torch.Tensor,
                   canonical: torch.Tensor, chunk: int = DEFAULT_CHUNK) -> torch.Tensor:
    """(L, H, W, k) rendered latents -> (L, Q, H, W) float32 relevancy of the Q ``positives``."""
    L, H, W, k = latents.shape
    flat = latents.reshape(-1, k)
    out = torch.empty((flat.shape[0], positives.shape[0]), dtype=torch.float32, device=latents.device)
    for start in range(0, flat.shape[0], chunk):
        feats = decode(ae, flat[start:start + chunk], batch_size=chunk)
        out[start:start + chunk] = relevancy(feats.float(), positives, canonical).to(out.device)
    return out.reshape(L, H, W, -1).permute(0, 3, 1, 2).contiguous()


class TextBank:
    """CLIP text embeddings of queries (cached by string) and of the canonical phrases."""

    def __init__(self, clip, device) -> None:
        self.clip = clip
        self.device = device
        self._cache: dict[str, torch.Tensor] = {}
        self.canonical = self.embed(CANONICAL_PHRASES)

    def embed(self, texts: Sequence[str]) -> torch.Tensor:
        todo = [t for t in dict.fromkeys(texts) if t not in self._cache]
        if todo:
            emb = np.asarray(self.clip.encode_text(todo), np.float32)
            for t, e in zip(todo, emb):
                self._cache[t] = torch.from_numpy(e).to(self.device)
        if not texts:
            return torch.zeros((0, 512), device=self.device)
        return torch.stack([self._cache[t] for t in texts])


class FieldScorer:
    """Relevancy maps of one scene's language field for any camera and list of texts."""

    def __init__(self, gaussians: Gaussians, ae: LanguageAutoencoder, texts: TextBank, levels: Sequence[str],
                 backend: str = "auto", chunk: int = DEFAULT_CHUNK) -> None:
        self.g = gaussians
        self.ae = ae
        self.texts = texts
        self.levels = tuple(levels)
        self.backend = backend
        self.chunk = chunk

    @torch.no_grad()
    def relevancy(self, cam: Camera, queries: Sequence[str]) -> torch.Tensor:
        """(L, Q, H, W) relevancy of ``queries`` in the view of ``cam``, levels in ``self.levels``."""
        maps, _, _ = render_language(self.g, cam, self.levels, backend=self.backend)
        latents = torch.stack([maps[level] for level in self.levels])
        return relevancy_maps(self.ae, latents, self.texts.embed(list(queries)), self.texts.canonical, self.chunk)
