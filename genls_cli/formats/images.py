"""PNG output: the one writer of every image genls makes (renders, heatmaps, masks, label masks,
synthetic views, the demo's overview, the ablation plot, the views handed to COLMAP).

An image is ``(H, W)`` grey, ``(H, W, 3)`` colour or ``(H, W, 4)`` colour with alpha, in RGB(A)
channel order unless ``bgr`` (OpenCV's order, for pictures drawn with cv2). ``uint8`` is written
as is, ``bool`` as 0/255, floating point as round(255 x value) clipped to [0, 255] (so [0, 1] maps
to the full 8-bit range). The PNG is encoded in memory first, so a failed encode is a one-line
error and never a missing or partial file, then written atomically (genls_cli/formats/atomic.py).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from genls_cli.errors import GenlsError
from genls_cli.formats.atomic import write_bytes_atomic


def to_uint8(image: np.ndarray) -> np.ndarray:
    """An 8-bit copy of ``image`` (uint8 as is, bool as 0/255, floats in [0, 1] scaled and clipped)."""
    a = np.asarray(image)
    if a.dtype == np.uint8:
        return a
    if a.dtype == np.bool_:
        return a.astype(np.uint8) * 255
    if np.issubdtype(a.dtype, np.floating):
        return np.clip(np.round(a * 255.0), 0, 255).astype(np.uint8)
    raise TypeError(f"PNG images are uint8, bool or float, not {a.dtype}")


def encode_png(image: np.ndarray, bgr: bool = False, name: str | Path = "image") -> bytes:
    """The PNG bytes of ``image`` (see the module docstring); ``name`` is the error's subject."""
    import cv2

    a = to_uint8(image)
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)) or 0 in a.shape[:2]:
        raise GenlsError(f"{name}: cannot write a {'x'.join(map(str, a.shape))} array as a PNG image")
    if a.ndim == 3 and a.shape[2] in (3, 4) and not bgr:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR if a.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a))
    if not ok:
        raise GenlsError(f"{name}: could not encode the PNG image")
    return buf.tobytes()


def figure_pixels(fig, dpi: float) -> np.ndarray:
    """A matplotlib figure drawn by its Agg canvas at ``dpi``: ``(H, W, 4)`` uint8 RGBA, for
    :func:`write_png` (a plot is then encoded, checked and written like every other image)."""
    fig.set_dpi(dpi)
    fig.canvas.draw()
    return np.array(fig.canvas.buffer_rgba())


def write_png(path: str | Path, image: np.ndarray, bgr: bool = False) -> Path:
    """Write ``image`` to ``path`` as a PNG, atomically (missing folders are created); returns ``path``."""
    p = Path(path)
    data = encode_png(image, bgr, p)
    try:
        write_bytes_atomic(p, data)
    except OSError as e:  # e.g. a full disk: atomic_path has removed the temp file
        raise GenlsError(f"{p}: could not write the PNG image ({e.strerror or e})") from None
    return p
