"""Per-view relevancy maps for evaluation, computed exactly as `genls query` computes its 2D maps
(:func:`genls_cli.query.relevancy_maps`): all levels' latents rendered in one pass, decoded in
bounded batches, LERF relevancy against the canonical phrases (optionally also against the
frame's other labels, ``--compete``). ``--maps`` picks the :class:`MapRules` (genls's, or
LangSplat's evaluation to the letter)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from genls_cli.query.field import LangField
from genls_cli.query.maps import DECODE_BATCH, relevancy_maps
from genls_cli.query.relevancy import CANONICAL_PHRASES, MAP_RULES, MapRules, Maps, Queries, embed_texts
from genls_cli.scenes import Camera


class TextBank:
    """CLIP text embeddings of label texts (cached by string) and of the canonical phrases,
    normalised in ``text_dtype`` (see :class:`MapRules`)."""

    def __init__(self, clip, text_dtype: str = "float32") -> None:
        self.clip = clip
        self.text_dtype = text_dtype
        self._cache: dict[str, np.ndarray] = {}
        self.canonical = self.embed(CANONICAL_PHRASES)

    def embed(self, texts: Sequence[str]) -> np.ndarray:
        todo = [t for t in dict.fromkeys(texts) if t not in self._cache]
        if todo:
            for t, e in zip(todo, embed_texts(self.clip, todo, self.text_dtype)):
                self._cache[t] = e
        if not texts:
            return np.zeros((0, self.clip.dim), np.float32)
        return np.stack([self._cache[t] for t in texts])


class FieldScorer:
    """Relevancy maps of one scene's language field for any camera and list of texts."""

    def __init__(
        self,
        field: LangField,
        clip,
        levels: Sequence[str],
        backend: str = "auto",
        compete: bool = False,
        batch_size: int = DECODE_BATCH,
        rules: MapRules = MAP_RULES[Maps.genls],
    ) -> None:
        self.field = field
        self.texts = TextBank(clip, rules.text_dtype)
        self.levels = tuple(levels)
        self.backend = backend
        self.compete = compete
        self.batch_size = batch_size
        self.rules = rules

    @torch.no_grad()
    def relevancy(self, cam: Camera, queries: Sequence[str]) -> torch.Tensor:
        """(L, Q, H, W) relevancy of ``queries`` in the view of ``cam``, levels in ``self.levels``."""
        q = Queries(
            list(queries), self.texts.embed(list(queries)), self.texts.canonical, list(CANONICAL_PHRASES), self.compete
        )
        r = self.rules
        maps = relevancy_maps(
            self.field,
            cam,
            q,
            self.levels,
            self.backend,
            min_support=r.min_support,
            batch_size=self.batch_size,
            normalize=r.normalize_latents,
            half=r.decode_half,
        )
        return torch.stack([maps[lv].permute(2, 0, 1) for lv in self.levels])
