"""``--save-vis``: per-frame PNGs of what the scores saw.

For each scored (frame, label) pair, in ``DIR/<frame stem>/``:

* ``<label>.heatmap.png``: the relevancy the mask came from (LERF: 0.5 (mean + raw) of the
  chosen level; 3D-OVS: the min-max normalised relevancy), min-max scaled, turbo colour map, laid
  60/40 over the image when it can be read;
* ``<label>.mask.png``: the predicted mask (white) — green where it agrees with the ground
  truth, red false positives, blue misses;
* ``<label>.points.png`` (LERF only): the localization's mean-filtered map with the label's boxes
  (green) and every argmax pixel (red dot; a white ring when it hits).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from genls_cli.formats.images import write_png


def safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "label"


def _png(path: Path, bgr: np.ndarray) -> None:
    write_png(path, bgr, bgr=True)


def _turbo(x: torch.Tensor) -> np.ndarray:
    import cv2

    a = x.detach().float().cpu().numpy()
    lo, hi = float(a.min()), float(a.max())
    u8 = np.clip(np.round((a - lo) / (hi - lo + 1e-12) * 255.0), 0, 255).astype(np.uint8)
    return cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)


def _over(colour_bgr: np.ndarray, image_rgb: np.ndarray | None) -> np.ndarray:
    if image_rgb is None or image_rgb.shape[:2] != colour_bgr.shape[:2]:
        return colour_bgr
    img = np.clip(image_rgb[..., ::-1] * 255.0, 0, 255)
    return np.clip(0.6 * colour_bgr + 0.4 * img, 0, 255).astype(np.uint8)


def mask_picture(pred: torch.Tensor, gt: torch.Tensor) -> np.ndarray:
    p = pred.bool().cpu().numpy()
    g = gt.bool().cpu().numpy()
    out = np.zeros(p.shape + (3,), np.uint8)
    out[p & g] = (0, 200, 0)
    out[p & ~g] = (0, 0, 230)
    out[~p & g] = (230, 80, 0)
    return out


def save_heat_and_mask(
    out_dir: Path,
    stem: str,
    label: str,
    heat: torch.Tensor,
    pred: torch.Tensor,
    gt: torch.Tensor,
    image: np.ndarray | None,
) -> None:
    d = Path(out_dir) / safe_name(stem)
    name = safe_name(label)
    _png(d / f"{name}.heatmap.png", _over(_turbo(heat), image))
    _png(d / f"{name}.mask.png", mask_picture(pred, gt))


def save_points(
    out_dir: Path,
    stem: str,
    label: str,
    filtered: torch.Tensor,
    points: torch.Tensor,
    boxes: Sequence[tuple[float, float, float, float]],
    hit: bool,
    image: np.ndarray | None,
) -> None:
    import cv2

    pic = np.ascontiguousarray(_over(_turbo(filtered), image))
    for x1, y1, x2, y2 in boxes:
        cv2.rectangle(pic, (int(round(x1)), int(round(y1))), (int(round(x2)), int(round(y2))), (0, 220, 0), 1)
    r = max(1, min(pic.shape[:2]) // 100)
    for x, y in points.cpu().numpy()[:2000]:
        cv2.circle(pic, (int(x), int(y)), r, (0, 0, 255), -1)
        if hit:
            cv2.circle(pic, (int(x), int(y)), r + 1, (255, 255, 255), 1)
    _png(Path(out_dir) / safe_name(stem) / f"{safe_name(label)}.points.png", pic)
