"""Real CLIP text embeddings (``<repo>/../shared/data/clip_text``, README there) for the tests and
benchmarks of the autoencoder: unit float32 rows, one model family per set (ViT-B/32 here; the
ViT-B/16 sets are never mixed with these)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _clip_text_dir() -> Path:
    """``shared/data/clip_text`` beside the clone; for a git worktree (``.git`` is a file naming
    ``<main>/.git/worktrees/<name>``), beside its main checkout when not beside the worktree."""
    here = ROOT.parent / "shared" / "data" / "clip_text"
    git = ROOT / ".git"
    if here.is_dir() or not git.is_file():
        return here
    text = git.read_text().strip()
    if not text.startswith("gitdir:"):
        return here
    main = Path(text.split(":", 1)[1].strip()).resolve().parents[2]
    return main.parent / "shared" / "data" / "clip_text"


CLIP_TEXT = _clip_text_dir()
FILES = {
    "lvis": "detic_lvis_vitb32_a+cname.npy",  # 1203 LVIS names, "a {name}"
    "coco": "detic_coco_vitb32_a+cname.npy",  # 80 COCO names, "a {name}"
    "imagenet": "heroku_imagenet_vitb32_zeroshot_head.npy",  # (512, 1000): 80-template means
}


def available() -> bool:
    return all((CLIP_TEXT / f).is_file() for f in FILES.values())


def missing_reason() -> str:
    return f"real CLIP text embeddings not found at {CLIP_TEXT} (shared/ beside the clone)"


def unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def load(name: str) -> np.ndarray:
    """(n, 512) unit float32 ViT-B/32 text embeddings of the set ``name`` (lvis, coco, imagenet)."""
    x = np.load(CLIP_TEXT / FILES[name]).astype(np.float32)
    return unit(x.T if name == "imagenet" else x)


def imagenet_names() -> list[str]:
    return json.loads((CLIP_TEXT / "heroku_imagenet_classes.json").read_text())


def lvis_split(seed: int = 0, heldout: int = 203) -> tuple[np.ndarray, np.ndarray]:
    """(training rows, held-out rows) of the LVIS names, a seeded split by name."""
    x = load("lvis")
    perm = np.random.default_rng(seed).permutation(len(x))
    return x[perm[heldout:]], x[perm[:heldout]]


def labels_kept(x: np.ndarray, y: np.ndarray, bank: np.ndarray) -> float:
    """Share of rows whose nearest class of ``bank`` (argmax of the dot product) is the same for
    the original ``x`` and its reconstruction ``y``."""
    return float((np.argmax(x @ bank.T, 1) == np.argmax(y @ bank.T, 1)).mean())


def image_like(x: np.ndarray, seed: int = 0, gap: float = 1.0, center: np.ndarray | None = None) -> np.ndarray:
    """A model of CLIP image features of the same concepts: the text rows moved across a modality
    gap (a fixed random direction orthogonal to ``center``, ``gap`` times its length; default
    center: the rows' mean) and their spread about the center rotated into random directions,
    re-normalised. Real image features lie in another cone of the space than text ones (README
    of clip_text); this puts them there without image weights. One seed and center give one map,
    so a class bank moved with it stays the bank of the moved features."""
    rng = np.random.default_rng(seed)
    mu = x.mean(0) if center is None else np.asarray(center, np.float64)
    d = x.shape[1]
    q, _ = np.linalg.qr(rng.standard_normal((d, d)))
    g = rng.standard_normal(d)
    g -= g @ mu / (mu @ mu) * mu
    g *= gap * np.linalg.norm(mu) / np.linalg.norm(g)
    return unit(mu + g + (x - mu) @ q)
