"""Text queries against CLIP-space features: LERF's relevancy, with optional extra negatives.

relevancy(φ, q) = min over negatives n of softmax(τ·[φ·q, φ·n])[0] = sigmoid(τ·(φ·q − max_n φ·n)),
τ = 10, negatives = the canonical phrases "object", "things", "stuff", "texture" (LERF,
LangSplat). Two genls extensions, both off by default:

* ``negatives``: more phrases to compare against (LERF's viewer lets users edit the list);
* ``compete``: every other query of the same call is a negative too, so a pixel is relevant to
  q only if q describes it better than the other queries do (the closed-vocabulary reading a
  3D-OVS class list asks for).

Why they exist: a pixel of "teapot lid" is far more similar to the text "teapot body" than to
"object" or "stuff", so its canonical relevancy for "teapot body" is near 1 — with real CLIP as
with the random test encoder (measured there: 0.99 with perfect features). Only a competing
phrase can tell such siblings apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from genls_cli.lang_options import clean_queries


CANONICAL_PHRASES = ("object", "things", "stuff", "texture")
RELEVANCY_TEMPERATURE = 10.0


@dataclass
class Queries:
    """Encoded queries and negatives (rows L2-normalised, float32, on one device)."""

    texts: list[str]
    positives: torch.Tensor  # (Q, D)
    negatives: torch.Tensor  # (M, D): canonical phrases, then extra negatives
    negative_texts: list[str] = field(default_factory=list)
    compete: bool = False
    temperature: float = RELEVANCY_TEMPERATURE

    @property
    def num(self) -> int:
        return len(self.texts)

    def to(self, device) -> "Queries":
        return Queries(self.texts, self.positives.to(device), self.negatives.to(device), self.negative_texts,
                       self.compete, self.temperature)

    def margins_from_dots(self, pos: torch.Tensor, neg: torch.Tensor) -> torch.Tensor:
        """φ·q − max over q's negatives of φ·n, from dot products: pos (..., Q) with the queries,
        neg (..., M) with the negatives. Relevancy is sigmoid(τ · margin)."""
        worst = neg.max(dim=-1, keepdim=True).values  # (..., 1)
        if self.compete:
            # the best competing query, per query; a text given twice does not compete with itself
            first_of = {t: i for i, t in reversed(list(enumerate(self.texts)))}
            group = torch.tensor([first_of[t] for t in self.texts], device=pos.device)
            uniq = torch.tensor(sorted(set(first_of.values())), device=pos.device)
            if len(uniq) > 1:
                pu = pos[..., uniq]
                top2 = pu.topk(2, dim=-1)
                first, second = top2.values[..., :1], top2.values[..., 1:2]
                is_first = uniq[top2.indices[..., :1]] == group  # (..., Q)
                worst = torch.maximum(worst, torch.where(is_first, second, first))
        return pos - worst

    def scores_from_dots(self, pos: torch.Tensor, neg: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.temperature * self.margins_from_dots(pos, neg))

    def texts_matrix(self) -> torch.Tensor:
        """(Q + M, D): the queries, then the negatives."""
        return torch.cat([self.positives, self.negatives])

    def scores(self, features: torch.Tensor) -> torch.Tensor:
        """(..., D) features -> (..., Q) relevancy in (0, 1)."""
        f = features.to(self.positives.dtype)
        return self.scores_from_dots(f @ self.positives.T, f @ self.negatives.T)


def encode_queries(clip, texts: Sequence[str], negatives: Sequence[str] = (), compete: bool = False,
                   device: str | torch.device = "cpu") -> Queries:
    """Encode the queries and negatives with ``clip`` (a :class:`genls_cli.models.clip.ClipEncoder`)
    in one text-tower call."""
    texts = clean_queries(texts)
    extra = [" ".join(str(n).split()) for n in negatives]
    extra = [n for n in extra if n]
    neg_texts = list(CANONICAL_PHRASES) + [n for n in extra if n not in CANONICAL_PHRASES]
    emb = np.asarray(clip.encode_text(texts + neg_texts), np.float32)
    emb = torch.from_numpy(emb).to(device)
    emb = emb / emb.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return Queries(texts, emb[:len(texts)], emb[len(texts):], neg_texts, compete)


def queries_from_embeddings(texts: Sequence[str], positives, negatives, compete: bool = False) -> Queries:
    """Queries from precomputed embeddings (tests, or callers with their own text encoder)."""
    p = torch.as_tensor(np.asarray(positives, np.float32))
    n = torch.as_tensor(np.asarray(negatives, np.float32))
    p = p / p.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return Queries(list(texts), p, n, [], compete)
