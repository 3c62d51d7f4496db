"""How much of a scene's language an autoencoder keeps (docs/design.md, "Autoencoder fidelity").

:func:`measure_fidelity` is the one measure, used by ``fit-lang`` (recorded in the field PLY) and
``ae-eval``. Per level, on the scene's own per-mask CLIP features (at most ``max_rows`` of them,
a seeded sample; exact duplicates dropped so that no neighbour is a tie):

* ``cosine``: mean cos(f, decode(encode(f)));
* ``neighbours_kept``: the mean share of each feature's ``neighbours`` nearest features (cosine,
  itself excluded) that are still among its nearest ones after compression, every feature
  decoded. Label-free: it asks whether what the scene's features are close to survives, which
  is what a query's ranking needs; chance level is neighbours / rows;
* ``outside_share`` (when the autoencoder records its training statistics,
  :mod:`genls_cli.models.feature_stats`): the share of the features' energy about the training
  mean outside the training subspace, computed before anything is encoded; ``outside_excess``
  is how much of the room above the training features' own share it takes,
  (outside - train) / (1 - train): 0 for features like the training ones, 1 for none alike.

``ok`` is False when any level falls below COSINE_MIN or NEIGHBOURS_MIN or above
OUTSIDE_EXCESS_MAX (thresholds set from real CLIP embeddings, see below); ``message`` is then
the one line that says what it means and what to do.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

NEIGHBOURS = 10
MAX_ROWS = 2000
# Thresholds, from real CLIP ViT-B/32 text embeddings (docs/design.md and README, "Autoencoder
# fidelity"): autoencoders trained on LVIS names measured on held-out LVIS, ImageNet
# and COCO names (their own domain) give cosine >= 0.78, neighbours kept >= 0.20 and an excess
# outside share <= 0.30; on image-like features of the same concepts and on planted features
# cosine <= 0.73 and neighbours kept <= 0.06 (MLP) or an excess outside share >= 0.63 (both).
COSINE_MIN = 0.75
NEIGHBOURS_MIN = 0.15
OUTSIDE_EXCESS_MAX = 0.5  # (outside share - training's) / (1 - training's)
ALL = "all"  # the level name of features without segmentation maps (LangSplat _f.npy files)


def measure_fidelity(
    model,
    features: Mapping[str, np.ndarray],
    stats=None,
    neighbours: int = NEIGHBOURS,
    max_rows: int = MAX_ROWS,
    seed: int = 0,
) -> dict[str, Any]:
    """The fidelity of ``model`` (a :class:`genls_cli.models.autoencoder.LanguageAutoencoder`) on
    ``features`` = {level: (n, D) features} (see the module docstring). ``stats``: the
    autoencoder's :class:`~genls_cli.models.feature_stats.FeatureStats` or None. Returns
    {"ok", "levels": {level: {"features", "measured", "cosine", "neighbours_kept",
    "outside_share", "outside_excess"}}, "cosine", "neighbours_kept" (the worst level's),
    "outside_share", "outside_excess" (the largest), "train_outside_share", "neighbours",
    "thresholds", "low_levels", "message"}."""
    from genls_cli.models.autoencoder import decode, encode

    levels: dict[str, dict[str, Any]] = {}
    for lv, x in features.items():
        x = _sample(np.asarray(x, np.float32), max_rows, seed)
        if len(x) == 0:
            continue
        y = decode(model, encode(model, x))
        y /= np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-12)
        levels[lv] = {
            "features": int(len(np.asarray(features[lv]))),
            "measured": len(x),
            "cosine": float((x * y).sum(1).mean()),
            "neighbours_kept": neighbours_kept(x, y, neighbours),
            "outside_share": None if stats is None else stats.outside_share(x),
        }
    return summarize(levels, stats, neighbours)


def summarize(levels: dict[str, dict[str, Any]], stats, neighbours: int) -> dict[str, Any]:
    """The report of :func:`measure_fidelity` from its per-level measures."""
    vals = list(levels.values())
    cos = min((v["cosine"] for v in vals), default=None)
    kept = min((v["neighbours_kept"] for v in vals if v["neighbours_kept"] is not None), default=None)
    outside = [v["outside_share"] for v in vals if v["outside_share"] is not None]
    train_out = None if stats is None else stats.train_outside
    for v in vals:
        v["outside_excess"] = (
            None if v["outside_share"] is None else (v["outside_share"] - train_out) / max(1e-12, 1 - train_out)
        )
    bad = [
        lv
        for lv, v in levels.items()
        if v["cosine"] < COSINE_MIN
        or (v["neighbours_kept"] is not None and v["neighbours_kept"] < NEIGHBOURS_MIN)
        or (v["outside_excess"] is not None and v["outside_excess"] > OUTSIDE_EXCESS_MAX)
    ]
    doc = {
        "ok": not bad,
        "levels": levels,
        "cosine": cos,
        "neighbours_kept": kept,
        "outside_share": max(outside) if outside else None,
        "outside_excess": max((v["outside_excess"] for v in vals if v["outside_excess"] is not None), default=None),
        "train_outside_share": train_out,
        "neighbours": neighbours,
        "thresholds": {"cosine": COSINE_MIN, "neighbours_kept": NEIGHBOURS_MIN, "outside_excess": OUTSIDE_EXCESS_MAX},
        "low_levels": bad,
    }
    doc["message"] = None if not bad else fidelity_message(doc)
    return doc


def fidelity_meta(doc: Mapping[str, Any]) -> dict[str, str]:
    """The ``comment genls`` entries a field records of a fidelity report (fit-lang, import):
    ``ae_fidelity_ok`` (1 or 0) and the worst level's cosine, neighbours kept and outside share,
    which query, eval, pca-viz and view read (:func:`genls_cli.query.field.low_fidelity_note`)."""
    meta = {"ae_fidelity_ok": "1" if doc["ok"] else "0"}
    for key, name in (("cosine", "cosine"), ("neighbours_kept", "neighbours"), ("outside_share", "outside")):
        if doc.get(key) is not None:
            meta[f"ae_fidelity_{name}"] = f"{doc[key]:.4f}"
    return meta


def fidelity_message(doc: Mapping[str, Any]) -> str:
    """The one warning line for a low fidelity report."""
    worst = min(doc["low_levels"], key=lambda lv: doc["levels"][lv]["cosine"])
    v = doc["levels"][worst]
    where = f"level {worst}" if worst != ALL else "its features"
    outside = (
        f", {100 * v['outside_share']:.0f}% of their energy outside its training subspace "
        f"(training: {100 * doc['train_outside_share']:.0f}%)"
        if v.get("outside_share") is not None and doc.get("train_outside_share") is not None
        else ""
    )
    kept = f", {100 * v['neighbours_kept']:.0f}% of nearest neighbours kept" if v["neighbours_kept"] is not None else ""
    return (
        f"the autoencoder loses this scene's language ({where}: reconstruction cosine {v['cosine']:.3f}{kept}"
        f"{outside}; thresholds cosine {COSINE_MIN}, neighbours {NEIGHBOURS_MIN:.0%}): queries will rank the "
        "wrong things; train it on scenes like this one (ae-pretrain --init AE.safetensors THESE_SCENES) or fit "
        "a linear one on them in seconds (ae-pretrain --method pca)"
    )


def neighbours_kept(x: np.ndarray, y: np.ndarray, k: int) -> float | None:
    """Mean share of each row's k nearest rows of x (cosine, itself excluded) that are among its
    k nearest rows of y (rows of x and y unit length, row i of y the image of row i of x)."""
    n = len(x)
    if n < 2:
        return None
    k = min(k, n - 1)
    a, b = _nearest(x, k), _nearest(y, k)
    hits = sum(np.intersect1d(a[i], b[i], assume_unique=True).size for i in range(n))
    return hits / (n * k)


def _nearest(x: np.ndarray, k: int) -> np.ndarray:
    s = x @ x.T
    np.fill_diagonal(s, -np.inf)
    return np.argpartition(-s, k - 1, axis=1)[:, :k]


def _sample(x: np.ndarray, max_rows: int, seed: int) -> np.ndarray:
    """Unit rows of x without exact duplicates, at most ``max_rows`` of them (a seeded sample)."""
    x = np.unique(x, axis=0) if len(x) else x
    if len(x) > max_rows:
        x = x[np.sort(np.random.default_rng(seed).choice(len(x), max_rows, replace=False))]
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def level_features(paths: Sequence[str | Path], levels: Sequence[str]) -> dict[str, np.ndarray]:
    """{level: the features of the masks that level's segmentation maps use} over the genls
    feature files ``paths`` (docs/design.md, "Files"); LangSplat ``_f.npy`` files, which carry
    no levels, give their rows under ``"all"``."""
    from genls_cli.formats.arrays import load_npy
    from genls_cli.formats.features import FEATURE_LEVELS, FILE_ARRAYS, read_features

    out: dict[str, list[np.ndarray]] = {}
    for p in paths:
        p = Path(p)
        if p.suffix == ".npy":
            out.setdefault(ALL, []).append(load_npy(p, FILE_ARRAYS["features"], "features").astype(np.float32))
            continue
        f = read_features(p)
        for lv in levels:
            ids = np.unique(f.seg_maps[FEATURE_LEVELS.index(lv)])
            out.setdefault(lv, []).append(f.features[ids[ids >= 0]].astype(np.float32))
    return {lv: np.concatenate(parts) for lv, parts in out.items()}


def scenes_fidelity(model, scenes, stats=None, levels: Sequence[str] = ("s", "m", "l")) -> dict[str, Any]:
    """:func:`measure_fidelity` of each of ``scenes`` (:class:`genls_cli.ae.data.Scene`): {"ok"
    (every scene's), "scenes": {name: report}, "message": the first low scene's line or None}."""
    per = {s.name: measure_fidelity(model, level_features([f.path for f in s.files], levels), stats) for s in scenes}
    low = [name for name, doc in per.items() if not doc["ok"]]
    return {"ok": not low, "scenes": per, "message": f"{low[0]}: {per[low[0]]['message']}" if low else None}
