"""genls preprocess's settings at LangSplat's values (no torch, no numpy: they are the defaults and
help of the command's flags, read when ``genls --help`` runs; genls_cli/settings.py)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from genls_cli.models.clip import DEFAULT_CLIP_MODEL, DEFAULT_CLIP_PRETRAINED
from genls_cli.settings import setting


@dataclass
class GeneratorSettings:
    """SamAutomaticMaskGenerator's arguments, at LangSplat's values (other ones at SAM's)."""

    points_per_side: int = setting(32, "Point grid per side.")
    points_per_batch: int = setting(64, "Points per decoder pass.")
    pred_iou_thresh: float = setting(0.7, "Keep masks with predicted IoU above this.")
    stability_score_thresh: float = setting(0.85, "Keep masks with stability at least this.")
    stability_score_offset: float = setting(1.0, "Logit offset of the stability score.")
    box_nms_thresh: float = setting(0.7, "Box IoU of duplicates within a crop.")
    crop_n_layers: int = setting(1, "Layers of image crops (layer i has 4^i crops).")
    crop_nms_thresh: float = setting(0.7, "Box IoU of duplicates between crops.")
    crop_overlap_ratio: float = setting(512 / 1500, "Crop overlap, fraction of the short side.")
    crop_n_points_downscale_factor: int = setting(1, "Points per side shrink by this per crop layer.")
    min_mask_region_area: int = setting(100, "Remove holes and islands smaller than this (pixels); 0 = off.")

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class FilterSettings:
    """LangSplat's mask_nms arguments in its preprocess.py."""

    iou_thr: float = setting(0.8, "Drop a mask whose IoU with a better one is above this.")
    score_thr: float = setting(0.7, "Drop masks whose stability x IoU is at most this.")
    inner_thr: float = setting(0.5, "LangSplat's inner_thr for masks inside larger ones.")

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class PreprocessSettings:
    """One ``genls preprocess`` run (the fields are its flags)."""

    scene: Path
    sam_checkpoint: Path | None = None
    sam_model: str = setting("vit_h", "vit_h, vit_l or vit_b, matching --sam-checkpoint.")
    clip_model: str = DEFAULT_CLIP_MODEL
    clip_pretrained: str = DEFAULT_CLIP_PRETRAINED
    clip_precision: str = "auto"  # fp16 on CUDA, fp32 on CPU
    clip_batch_size: int = setting(64, "Crops per CLIP forward pass.")
    generator: GeneratorSettings = field(default_factory=GeneratorSettings)
    filter: FilterSettings = field(default_factory=FilterSettings)
    resolution: int | None = None
    images: str | None = None  # a glob on image names or stems
    shard: str | None = None  # "I/N"
    overwrite: bool = setting(False, "Redo images whose feature file already exists.")
    from_langsplat: Path | None = None  # import LangSplat's files instead of computing
    to_langsplat: Path | None = None  # export the scene's files in LangSplat's layout instead
    device: str = "auto"
