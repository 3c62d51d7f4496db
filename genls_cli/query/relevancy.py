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

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from genls_cli.choices import Maps
from genls_cli.lang_options import clean_queries, clean_text, utf8_text

CANONICAL_PHRASES = ("object", "things", "stuff", "texture")
RELEVANCY_TEMPERATURE = 10.0
MIN_SUPPORT = 0.5  # genls: a level's pixels with less language support than this score 0


@dataclass(frozen=True)
class MapRules:
    """The choices between a rendered latent map and its relevancy map where genls and LangSplat's
    evaluation (eval/evaluate_iou_loc.py, eval/openclip_encoder.py) differ.

    * ``min_support``: relevancy is set to 0 where the level's language support (the rendering
      weight of Gaussians that carry a latent there) is below it; 0 scores every pixel.
      LangSplat scores every pixel, however little of it is covered.
    * ``normalize_latents``: each rendered latent is L2-normalised before decoding. LangSplat
      decodes the blended latent as rendered (``model.decode(sem_feat)``).
    * ``text_dtype``: the dtype CLIP text embeddings are L2-normalised in before relevancy (in
      float32). LangSplat normalises the fp16 embeddings in fp16 and casts them to float32.
    * ``clip_precision``: the text tower's weights (None: fp16 on CUDA, fp32 elsewhere).
      LangSplat loads OpenCLIP with ``precision="fp16"``.
    * ``decode_half``: the decoder under fp16 autocast (None: on CUDA). LangSplat decodes in
      float32.
    """

    name: str
    min_support: float
    normalize_latents: bool
    text_dtype: str  # "float32" or "float16"
    clip_precision: str | None
    decode_half: bool | None

    @classmethod
    def of(cls, maps: Maps | str) -> MapRules:
        return MAP_RULES[Maps(maps)]

    def describe(self) -> dict:
        return asdict(self)


MAP_RULES = {
    Maps.genls: MapRules("genls", MIN_SUPPORT, True, "float32", None, None),
    Maps.langsplat: MapRules("langsplat", 0.0, False, "float16", "fp16", False),
}


@dataclass
class Queries:
    """Encoded queries and negatives: rows L2-normalised, float32 numpy arrays (the 3D engine is
    numpy; :meth:`tensors` gives them to the 2D maps' torch code)."""

    texts: list[str]
    positives: np.ndarray  # (Q, D)
    negatives: np.ndarray  # (M, D): canonical phrases, then extra negatives
    negative_texts: list[str] = field(default_factory=list)
    compete: bool = False
    temperature: float = RELEVANCY_TEMPERATURE

    @classmethod
    def encode(
        cls,
        clip,
        texts: Sequence[str],
        negatives: Sequence[str] = (),
        compete: bool = False,
        text_dtype: str = "float32",
    ) -> Queries:
        """Encode the queries and negatives with ``clip`` (a :class:`genls_cli.models.clip.ClipEncoder`,
        or the store of :func:`text_encoder`) in one text-tower call."""
        return cls.encode_cleaned(clip, *query_texts(texts, negatives), compete, text_dtype)

    @classmethod
    def encode_cleaned(
        cls, clip, texts: list[str], neg_texts: list[str], compete: bool = False, text_dtype: str = "float32"
    ) -> Queries:
        """:meth:`encode` of texts already through :func:`query_texts` (a caller that needs the
        cleaned texts before encoding cleans them once)."""
        emb = embed_texts(clip, texts + neg_texts, text_dtype)
        return cls(texts, emb[: len(texts)], emb[len(texts) :], neg_texts, compete)

    @property
    def num(self) -> int:
        return len(self.texts)

    def margins_from_dots(self, pos: np.ndarray, neg: np.ndarray) -> np.ndarray:
        """φ·q − max over q's negatives of φ·n, from dot products: pos (..., Q) with the queries,
        neg (..., M) with the negatives. Relevancy is sigmoid(τ · margin)."""
        worst = neg.max(axis=-1, keepdims=True)  # (..., 1)
        if self.compete:
            # the best competing query, per query; a text given twice does not compete with itself
            first_of = {t: i for i, t in reversed(list(enumerate(self.texts)))}
            group = np.array([first_of[t] for t in self.texts])
            uniq = np.array(sorted(set(first_of.values())))
            if len(uniq) > 1:
                pu = pos[..., uniq]
                top = pu.argmax(axis=-1)[..., None]
                first = np.take_along_axis(pu, top, axis=-1)
                rest = pu.copy()
                np.put_along_axis(rest, top, -np.inf, axis=-1)
                second = rest.max(axis=-1, keepdims=True)
                is_first = uniq[top] == group  # (..., Q)
                worst = np.maximum(worst, np.where(is_first, second, first))
        return pos - worst

    def relevancy(self, margins: np.ndarray) -> np.ndarray:
        """sigmoid(τ · margin), float32 (as tanh: no overflow for any margin)."""
        x = np.asarray(margins, np.float32) * np.float32(0.5 * self.temperature)
        return (np.tanh(x) * np.float32(0.5) + np.float32(0.5)).astype(np.float32, copy=False)

    def scores_from_dots(self, pos: np.ndarray, neg: np.ndarray) -> np.ndarray:
        return self.relevancy(self.margins_from_dots(pos, neg))

    def negative_mask(self) -> np.ndarray:
        """(Q, Q+M) bool: which texts (the queries, then the negatives) are query i's negatives, the
        set :meth:`Queries.margins_from_dots` takes its max over."""
        Q, M = self.num, self.negatives.shape[0]
        mask = np.zeros((Q, Q + M), bool)
        mask[:, Q:] = True
        if self.compete:
            first_of = {t: i for i, t in reversed(list(enumerate(self.texts)))}
            heads = set(first_of.values())
            for i, t in enumerate(self.texts):
                for j in heads:
                    if j != first_of[t]:
                        mask[i, j] = True
        return mask

    def texts_matrix(self) -> np.ndarray:
        """(Q + M, D): the queries, then the negatives."""
        return np.concatenate([self.positives, self.negatives])

    def scores(self, features: np.ndarray) -> np.ndarray:
        """(..., D) features -> (..., Q) relevancy in (0, 1)."""
        f = np.asarray(features, np.float32)
        return self.scores_from_dots(f @ self.positives.T, f @ self.negatives.T)

    def tensors(self, device) -> tuple:
        """(positives, negatives) as float32 torch tensors on ``device``."""
        import torch

        return torch.from_numpy(self.positives).to(device), torch.from_numpy(self.negatives).to(device)


def embed_texts(clip, texts: Sequence[str], text_dtype: str = "float32") -> np.ndarray:
    """(n, D) float32 unit text embeddings, normalised in ``text_dtype`` (see :class:`MapRules`)."""
    emb = np.asarray(clip.encode_text(list(texts), text_dtype), np.float32)
    if text_dtype == "float32":
        emb = emb / np.maximum(np.linalg.norm(emb, axis=-1, keepdims=True), 1e-12)
    return emb


def query_texts(texts: Sequence[str], negatives: Sequence[str] = ()) -> tuple[list[str], list[str]]:
    """(the cleaned queries, the negatives: canonical phrases, then the extra ones cleaned the same
    way, empty and repeated ones dropped): the one cleaning of a query's texts."""
    extra = [clean_text(utf8_text(str(n), f"--negative {i + 1}")) for i, n in enumerate(negatives)]
    return clean_queries(texts), list(CANONICAL_PHRASES) + [n for n in extra if n and n not in CANONICAL_PHRASES]


def encode_queries(
    clip, texts: Sequence[str], negatives: Sequence[str] = (), compete: bool = False, text_dtype: str = "float32"
) -> Queries:
    """:meth:`Queries.encode`, as a function."""
    return Queries.encode(clip, texts, negatives, compete, text_dtype)


def text_encoder(clip_model: str, clip_pretrained: str | None, device: str, rules: MapRules, folder, clip=None):
    """The text-embedding store ``folder`` (:mod:`genls_cli.query.textcache`) in front of CLIP on
    ``device`` ("auto" resolved): texts seen before do not load CLIP at all. ``clip``: that CLIP
    already loaded (the viewer's), used on a miss instead of loading it."""
    from genls_cli.device import resolve_device
    from genls_cli.models.clip import load_clip
    from genls_cli.query.textcache import CachedTextEncoder

    device = resolve_device(device)

    return CachedTextEncoder(
        (lambda: clip)
        if clip is not None
        else (lambda: load_clip(clip_model, clip_pretrained, device=device, precision=rules.clip_precision)),
        clip_model,
        clip_pretrained,
        device,
        folder,
        precision=rules.clip_precision,
    )


def queries_from_embeddings(texts: Sequence[str], positives, negatives, compete: bool = False) -> Queries:
    """Queries from precomputed embeddings (tests, or callers with their own text encoder)."""
    p, n = np.asarray(positives, np.float32), np.asarray(negatives, np.float32)
    p = p / np.maximum(np.linalg.norm(p, axis=-1, keepdims=True), 1e-12)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return Queries(list(texts), p, n, [], compete)
