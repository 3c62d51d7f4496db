"""One image through LangSplat's preprocessing: SAM levels -> mask filter -> crops -> CLIP.

:class:`Preprocessor` turns an RGB image into :class:`ImageFeatures`: for each level (default, s,
m, l) SAM's masks are filtered by LangSplat's rule (:func:`mask_filter`), each survivor is cropped
(:func:`mask_crop`) and encoded by CLIP, and the level's segmentation map points at the global
feature rows (default rows first, then s, m, l; a later mask overwrites an earlier one; -1 where
no mask). Masks with no pixel at all are dropped before the filter, where they could only remove
each other, and before the crop, where LangSplat would fail on them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from genls_cli.formats.features import ImageFeatures, make_features
from genls_cli.preprocess.crops import crops_to_tensor, level_map, mask_crop
from genls_cli.preprocess.mask_filter import mask_filter
from genls_cli.preprocess.run_config import FilterSettings, GeneratorSettings
from genls_cli.preprocess.sam_levels import LEVELS, HierarchicalMaskGenerator

STAGES = ("sam", "filter", "clip", "write")


@dataclass
class ImageResult:
    features: ImageFeatures
    masks_per_level: dict[str, int]  # feature rows of each level
    sam_masks_per_level: dict[str, int]  # SAM's masks before the filter
    seconds: dict[str, float]  # sam, filter, clip
    kept_masks: dict[str, np.ndarray] = field(default_factory=dict)  # only with keep_masks=True


def to_uint8(image: np.ndarray) -> np.ndarray:
    """float RGB in [0, 1] (as Camera.load_image gives it) -> uint8 RGB, exact for 8-bit files."""
    if image.dtype == np.uint8:
        return image
    return np.clip(np.rint(np.asarray(image, np.float32) * 255.0), 0, 255).astype(np.uint8)


class Preprocessor:
    def __init__(
        self,
        sam,
        clip,
        generator: GeneratorSettings | None = None,
        filter: FilterSettings | None = None,
        device: str = "cpu",
        clip_batch_size: int = 64,
    ):
        if clip_batch_size < 1:
            raise ValueError("clip_batch_size must be positive")
        self.generator = HierarchicalMaskGenerator(sam, generator or GeneratorSettings())
        self.filter = filter or FilterSettings()
        self.clip = clip
        self.device = device
        self.clip_batch_size = clip_batch_size

    def process(self, image: np.ndarray, keep_masks: bool = False) -> ImageResult:
        import torch

        img = to_uint8(image)
        h, w = img.shape[:2]
        seconds = dict.fromkeys(STAGES[:3], 0.0)

        t = time.perf_counter()
        levels = self.generator.generate(img)
        self._sync()
        seconds["sam"] = time.perf_counter() - t

        rows, maps, counts, sam_counts, kept_all = [], [], {}, {}, {}
        offset = 0
        for level in LEVELS:
            t = time.perf_counter()
            lm = levels[level]
            sam_counts[level] = len(lm)
            masks = lm.masks()
            scores = lm.scores()
            nonempty = masks.reshape(len(masks), h * w).any(axis=1)
            masks, scores = masks[nonempty], scores[nonempty]
            masks_t = torch.from_numpy(masks).to(self.device)
            keep = mask_filter(masks_t, torch.from_numpy(scores), **self.filter.as_dict())
            maps.append(level_map(masks_t[keep], offset).cpu().numpy())
            kept = masks[keep.cpu().numpy()]
            self._sync()
            seconds["filter"] += time.perf_counter() - t

            t = time.perf_counter()
            rows.append(self.encode_masks(img, kept))
            seconds["clip"] += time.perf_counter() - t
            counts[level] = len(kept)
            offset += len(kept)
            if keep_masks:
                kept_all[level] = kept

        features = np.concatenate(rows) if rows else np.zeros((0, self.clip.dim), np.float32)
        feats = make_features(features, np.stack(maps).reshape(len(LEVELS), h, w))
        return ImageResult(feats, counts, sam_counts, seconds, kept_all)

    def encode_masks(self, image: np.ndarray, masks: np.ndarray) -> np.ndarray:
        """(n, D) float32 unit CLIP features of the masks' LangSplat crops, encoded in batches."""
        out = []
        for start in range(0, len(masks), self.clip_batch_size):
            crops = [mask_crop(image, m) for m in masks[start : start + self.clip_batch_size]]
            batch = self.clip.normalize(crops_to_tensor(crops).to(self.device))
            out.append(self.clip.encode_images(batch).cpu().numpy())
        return np.concatenate(out) if out else np.zeros((0, self.clip.dim), np.float32)

    def _sync(self) -> None:
        if str(self.device).startswith("cuda"):
            import torch

            torch.cuda.synchronize()
