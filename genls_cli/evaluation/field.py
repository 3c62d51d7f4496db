"""Per-view relevancy maps for evaluation, computed exactly as `genls query` computes its 2D maps
(:func:`genls_cli.query.relevancy_maps`): all levels' latents rendered in one pass, each pixel's
latent normalised and decoded in bounded batches, LERF relevancy against the canonical phrases
(optionally also against the frame's other labels, ``--compete``)."""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from genls_cli.query.field import LangField
from genls_cli.query.maps import DECODE_BATCH, relevancy_maps
from genls_cli.query.relevancy import CANONICAL_PHRASES, Queries
from genls_cli.scenes import Camera


class TextBank:
    """CLIP text embeddings of label texts (cached by string) and of the canonical phrases."""

    def __init__(self, clip, device) -> None:
        self.clip = clip
        self.device = device
        self._cache: dict[str, torch.Tensor] = {}
        self.canonical = self.embed(CANONICAL_PHRASES)

    def embed(self, texts: Sequence[str]) -> torch.Tensor:
        todo = [t for t in dict.fromkeys(texts) if t not in self._cache]
        if todo:
            emb = torch.from_numpy(np.asarray(self.clip.encode_text(todo), np.float32)).to(self.device)
            emb = emb / emb.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            for t, e in zip(todo, emb):
                self._cache[t] = e
        if not texts:
            return torch.zeros((0, self.canonical.shape[1] if hasattr(self, "canonical") else 512), device=self.device)
        return torch.stack([self._cache[t] for t in texts])


class FieldScorer:
    """Relevancy maps of one scene's language field for any camera and list of texts."""

    def __init__(self, field: LangField, texts: TextBank, levels: Sequence[str], backend: str = "auto",
                 compete: bool = False, batch_size: int = DECODE_BATCH) -> None:
        self.field = field
        self.texts = texts
        self.levels = tuple(levels)
        self.backend = backend
        self.compete = compete
        self.batch_size = batch_size

    @torch.no_grad()
    def relevancy(self, cam: Camera, queries: Sequence[str]) -> torch.Tensor:
        """(L, Q, H, W) relevancy of ``queries`` in the view of ``cam``, levels in ``self.levels``."""
        q = Queries(list(queries), self.texts.embed(list(queries)), self.texts.canonical, list(CANONICAL_PHRASES),
                    self.compete)
        maps = relevancy_maps(self.field, cam, q, self.levels, self.backend, batch_size=self.batch_size)
        return torch.stack([maps[lv].permute(2, 0, 1) for lv in self.levels])
