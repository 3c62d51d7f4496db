"""LangSplat's crop of a mask for CLIP, and the segmentation map of a level.

Crop recipe (LangSplat's ``get_seg_img`` + ``pad_img`` + resize): pixels outside the mask are set
to black; the image is cut to the mask's box as SAM reports it in XYWH, where W = x_max - x_min
and H = y_max - y_min (so the last column and row of the mask fall outside, as in LangSplat);
the cut is zero-padded to a square with the content centred (offset (L - side) // 2); the
square is resized to 224x224 with bilinear interpolation on uint8. A one-pixel mask, whose
LangSplat crop would be empty (and crash its resize), is cut as that one pixel instead.
"""

from __future__ import annotations

import numpy as np

CROP_SIZE = 224


def mask_box_xywh(mask: np.ndarray) -> tuple[int, int, int, int]:
    """SAM's box of a mask in XYWH (w = x_max - x_min, h = y_max - y_min); zeros if empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        return 0, 0, 0, 0
    return int(cols[0]), int(rows[0]), int(cols[-1] - cols[0]), int(rows[-1] - rows[0])


def mask_crop(image: np.ndarray, mask: np.ndarray, size: int = CROP_SIZE) -> np.ndarray:
    """(H, W, 3) uint8 image and (H, W) bool mask -> (size, size, 3) uint8 crop."""
    import cv2

    x, y, w, h = mask_box_xywh(mask)
    if w == 0 and h == 0:
        w = h = 1
    region = image[y : y + h, x : x + w] * mask[y : y + h, x : x + w, None].astype(image.dtype)
    side = max(w, h)
    square = np.zeros((side, side, 3), np.uint8)
    if h > w:
        off = (h - w) // 2
        square[:, off : off + w] = region
    else:
        off = (w - h) // 2
        square[off : off + h, :] = region
    return cv2.resize(square, (size, size))


def crops_to_tensor(crops: list[np.ndarray]):
    """uint8 (size, size, 3) crops -> (B, 3, size, size) float32 tensor in [0, 1]."""
    import torch

    if not crops:
        return torch.zeros(0, 3, CROP_SIZE, CROP_SIZE)
    batch = torch.from_numpy(np.stack(crops)).permute(0, 3, 1, 2).float()
    return batch / 255.0


def level_map(masks, offset: int = 0):
    """(n, H, W) bool tensor -> (H, W) int32 map: the last mask covering a pixel wins, -1 if none.

    Values are ``offset + i`` for mask i, so a level's map points at its global feature rows.
    """
    import torch

    n = masks.shape[0]
    shape = masks.shape[1:]
    out = torch.full((int(np.prod(shape)),), -1, dtype=torch.int32, device=masks.device)
    if n == 0:
        return out.view(shape)
    flat = masks.reshape(n, -1)
    ids = torch.arange(1, n + 1, dtype=torch.int32, device=masks.device).view(n, 1)
    chunk = max(1, (1 << 24) // n)  # bounds the int32 temporary to 64 MB
    for start in range(0, flat.shape[1], chunk):
        top = (flat[:, start : start + chunk].to(torch.int32) * ids).amax(dim=0)  # last covering mask + 1
        out[start : start + chunk] = torch.where(top > 0, top - 1 + offset, out[start : start + chunk])
    return out.view(shape)
