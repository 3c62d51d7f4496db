"""Per-image language features (docs/design.md, "Files") and LangSplat's feature files.

genls writes ``language_features/<image stem>.npz`` holding

* ``features``: (M, D) float16, L2-normalised CLIP features, one row per mask (D = 512 for CLIP);
  the reader refuses non-float features and rows whose norm is off 1 by more than UNIT_TOLERANCE;
* ``seg_maps``: (4, H, W) int32, one map per level in the order default, s, m, l; each pixel is
  -1 (no mask) or a row of ``features``.

LangSplat writes the same content as ``<stem>_f.npy`` (M, 512) float32 and ``<stem>_s.npy``
(4, H, W) float32 with global row indices; :func:`import_langsplat` and :func:`export_langsplat`
convert both ways, so scenes preprocessed by LangSplat (and its successors) work unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from genls_cli.errors import GenlsError, require_dir, require_file
from genls_cli.formats.arrays import ArraySpec, load_npy, load_npz
from genls_cli.formats.atomic import atomic_file

FEATURE_LEVELS = ("default", "s", "m", "l")
FEATURE_DIR = "language_features"
UNIT_TOLERANCE = 0.01  # |L2 norm - 1| allowed for a stored feature (float16 rounding is < 0.0005)
MAX_FEATURE_DIM = 8192  # CLIP widths are 512-1280
MAX_IMAGE_SIDE = 32768  # pixels, per side of a segmentation map
FILE_ARRAYS = {  # the arrays of a feature file, as read
    "features": ArraySpec("f", 2, (None, MAX_FEATURE_DIM)),
    "seg_maps": ArraySpec("iu", 3, (None, MAX_IMAGE_SIDE, MAX_IMAGE_SIDE)),
}


@dataclass
class ImageFeatures:
    features: np.ndarray  # (M, D) float16
    seg_maps: np.ndarray  # (4, H, W) int32

    def __post_init__(self) -> None:
        self.features = np.asarray(self.features)
        self.seg_maps = np.asarray(self.seg_maps)
        problem = validate(self.features, self.seg_maps)
        if problem:
            raise ValueError(problem)

    @property
    def num_masks(self) -> int:
        return int(self.features.shape[0])

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of the segmentation maps."""
        return int(self.seg_maps.shape[1]), int(self.seg_maps.shape[2])

    def level_map(self, level: str) -> np.ndarray:
        return self.seg_maps[FEATURE_LEVELS.index(level)]

    def masks_per_level(self) -> dict[str, int]:
        out = {}
        for i, level in enumerate(FEATURE_LEVELS):
            ids = np.unique(self.seg_maps[i])
            out[level] = int((ids >= 0).sum())
        return out


def validate(features: np.ndarray, seg_maps: np.ndarray) -> str | None:
    """Return a description of what is wrong with the arrays, or None."""
    if features.ndim != 2 or features.shape[1] < 1:
        return f"features has shape {features.shape}, expected (M, D)"
    if seg_maps.ndim != 3 or seg_maps.shape[0] != 4:
        return f"seg_maps has shape {seg_maps.shape}, expected (4, H, W)"
    if seg_maps.shape[1] < 1 or seg_maps.shape[2] < 1:
        return f"seg_maps has an empty image size {seg_maps.shape[1:]}"
    if seg_maps.dtype.kind not in "iu":
        return f"seg_maps has dtype {seg_maps.dtype}, expected integers"
    finite = np.isfinite(features.astype(np.float32)).all(axis=1)
    if not finite.all():
        return f"features row {np.flatnonzero(~finite)[0]} contains NaN or inf"
    if seg_maps.size:
        lo, hi = int(seg_maps.min()), int(seg_maps.max())
        if lo < -1 or hi >= features.shape[0]:
            return f"seg_maps values span [{lo}, {hi}], expected -1 or a row of features (0..{features.shape[0] - 1})"
    return None


def normalize_rows(features: np.ndarray) -> np.ndarray:
    f = np.asarray(features, np.float32)
    norm = np.linalg.norm(f, axis=1, keepdims=True)
    return f / np.maximum(norm, 1e-12)


def make_features(features: np.ndarray, seg_maps: np.ndarray) -> ImageFeatures:
    """Build ImageFeatures from float features (normalised here) and integer maps."""
    return ImageFeatures(normalize_rows(features).astype(np.float16), np.asarray(seg_maps, np.int32))


def feature_path(scene_dir: str | Path, stem: str) -> Path:
    return Path(scene_dir) / FEATURE_DIR / f"{stem}.npz"


def write_features(path: str | Path, feats: ImageFeatures) -> None:
    """Write atomically; an interrupted run never leaves a truncated NPZ."""
    with atomic_file(path) as f:  # a file object: the temp name must not end in .npz (globbed)
        np.savez_compressed(f, features=feats.features.astype(np.float16), seg_maps=feats.seg_maps.astype(np.int32))


def read_features(path: str | Path) -> ImageFeatures:
    """Read a genls feature file. Sizes are checked from the array headers before anything is
    read (see :mod:`genls_cli.formats.arrays`), then dtypes, values and unit length."""
    p = require_file(path, "feature file")
    arrays = load_npz(p, FILE_ARRAYS)
    features, seg_maps = arrays["features"], arrays["seg_maps"]
    problem = validate(features, seg_maps) or unit_rows_problem(features)
    if problem:
        raise GenlsError(f"{p}: {problem}")
    return ImageFeatures(features, seg_maps.astype(np.int32, copy=False))


def unit_rows_problem(features: np.ndarray) -> str | None:
    """What is wrong when a row of ``features`` is not a unit vector (within UNIT_TOLERANCE)."""
    if not len(features):
        return None
    norm = np.linalg.norm(features.astype(np.float32), axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > UNIT_TOLERANCE)
    if len(bad):
        return (
            f"features row {bad[0]} has L2 norm {norm[bad[0]]:.4g} ({len(bad)} such rows); feature "
            f"files hold unit vectors (|norm - 1| <= {UNIT_TOLERANCE})"
        )
    return None


def is_valid_feature_file(path: str | Path) -> bool:
    try:
        read_features(path)
    except GenlsError:
        return False
    return True


def list_feature_files(directory: str | Path) -> list[Path]:
    """Feature files of a scene: accepts the scene root or its language_features folder."""
    d = require_dir(directory, "feature directory")
    if (d / FEATURE_DIR).is_dir():
        d = d / FEATURE_DIR
    return sorted(d.glob("*.npz"))


# ---------------------------------------------------------------------------- LangSplat files


def import_langsplat(f_path: str | Path, s_path: str | Path) -> ImageFeatures:
    """Read LangSplat's ``<stem>_f.npy`` and ``<stem>_s.npy`` pair."""
    fp, sp = require_file(f_path, "LangSplat feature file"), require_file(s_path, "LangSplat segmentation file")
    features = load_npy(fp, FILE_ARRAYS["features"], "features")
    seg = load_npy(sp, replace(FILE_ARRAYS["seg_maps"], kinds="fiu"), "segmentation maps")
    if seg.ndim == 3 and seg.shape[0] == 4 and seg.dtype.kind == "f":
        if not np.isfinite(seg).all() or not np.array_equal(seg, np.round(seg)):
            raise GenlsError(f"{sp}: segmentation map holds non-integer values")
        seg = seg.astype(np.int32)
    problem = validate(np.asarray(features), np.asarray(seg))
    if problem:
        raise GenlsError(f"{fp.stem[:-2]}: {problem}")
    return make_features(features, seg)


def export_langsplat(feats: ImageFeatures, out_dir: str | Path, stem: str, staged=None) -> tuple[Path, Path]:
    """Write ``<stem>_f.npy`` and ``<stem>_s.npy``; through ``staged`` (formats.atomic.StagedFiles)
    they appear only when the caller commits."""
    out = Path(out_dir)
    f_path, s_path = out / f"{stem}_f.npy", out / f"{stem}_s.npy"
    for path, array in ((f_path, feats.features), (s_path, feats.seg_maps)):
        with atomic_file(staged.path(path) if staged is not None else path) as f:
            np.save(f, array.astype(np.float32))
    return f_path, s_path


def langsplat_stems(directory: str | Path) -> list[str]:
    d = require_dir(directory, "LangSplat feature directory")
    stems = sorted(p.name[: -len("_f.npy")] for p in d.glob("*_f.npy"))
    return [s for s in stems if (d / f"{s}_s.npy").exists()]
