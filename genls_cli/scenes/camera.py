"""Cameras in genls conventions (DESIGN.md §3) and their lazily loaded, undistorted images.

* ``viewmat``: 4x4 world-to-camera in OpenCV axes (x right, y down, z forward).
* ``K``: 3x3 pinhole intrinsics in pixels of the image genls uses (undistorted and resized);
  the centre of pixel (i, j) is at (j + 0.5, i + 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from genls_cli.errors import GenlsError

MAX_HEIGHT = 1080  # LangSplat's rule: taller images are resized to this height
DIVISORS = (1, 2, 4, 8)

# COLMAP camera models genls understands, with the OpenCV distortion vector they map to.
SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


def target_size(width: int, height: int, resolution: int | None = None) -> tuple[int, int]:
    """The (width, height) genls works at, one rule for preprocessing and fitting.

    ``None`` (or -1): LangSplat's rule, images taller than 1080 px are scaled to height 1080.
    1, 2, 4, 8: divide both sides, rounding (3DGS ``-r``). Any other positive value: a target width.
    """
    if resolution is None or resolution == -1:
        if height > MAX_HEIGHT:
            scale = height / MAX_HEIGHT
            return int(width / scale), int(height / scale)
        return width, height
    if resolution <= 0:
        raise GenlsError(f"--resolution {resolution}: must be 1, 2, 4, 8 or a target width in pixels")
    if resolution in DIVISORS:
        w, h = round(width / resolution), round(height / resolution)
    else:
        scale = width / resolution
        w, h = round(width / scale), round(height / scale)
    if w < 1 or h < 1:
        raise GenlsError(f"--resolution {resolution}: a {width}x{height} image would shrink to {w}x{h} pixels")
    return int(w), int(h)


def intrinsics_from_colmap(model: str, params: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Return (K, OpenCV distortion coefficients or None) for a COLMAP camera model."""
    p = [float(v) for v in params]
    if model == "SIMPLE_PINHOLE":
        f, cx, cy = p
        fx = fy = f
        dist = None
    elif model == "PINHOLE":
        fx, fy, cx, cy = p
        dist = None
    elif model == "SIMPLE_RADIAL":
        f, cx, cy, k = p
        fx = fy = f
        dist = np.array([k, 0, 0, 0], np.float64)
    elif model == "RADIAL":
        f, cx, cy, k1, k2 = p
        fx = fy = f
        dist = np.array([k1, k2, 0, 0], np.float64)
    elif model == "OPENCV":
        fx, fy, cx, cy, k1, k2, p1, p2 = p
        dist = np.array([k1, k2, p1, p2], np.float64)
    elif model == "FULL_OPENCV":
        fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6 = p
        dist = np.array([k1, k2, p1, p2, k3, k4, k5, k6], np.float64)
    else:
        raise GenlsError(f"camera model {model} is not supported (supported: {', '.join(SUPPORTED_MODELS)})")
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    if dist is not None and not np.any(dist):
        dist = None
    return K, dist


@dataclass
class Camera:
    name: str  # image file name, relative to the scene's image folder
    image_path: Path
    viewmat: np.ndarray  # (4, 4) float64, world-to-camera, OpenCV axes
    K: np.ndarray  # (3, 3) float64, intrinsics of the image as genls uses it
    width: int
    height: int
    source_size: tuple[int, int] = (0, 0)  # (width, height) of the file on disk
    source_K: np.ndarray | None = None  # intrinsics of the file on disk (before undistortion)
    distortion: np.ndarray | None = None  # OpenCV distortion coefficients of the file
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)  # for RGBA images
    _undistort_K: np.ndarray | None = field(default=None, repr=False)

    @property
    def stem(self) -> str:
        return Path(self.name).stem

    def tensors(self, device="cpu"):
        """(viewmat, K) as float32 torch tensors on ``device``, as the rasterizer takes them."""
        import torch

        return (torch.as_tensor(self.viewmat, dtype=torch.float32, device=device),
                torch.as_tensor(self.K, dtype=torch.float32, device=device))

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        R, t = self.viewmat[:3, :3], self.viewmat[:3, 3]
        return -R.T @ t

    def load_image(self) -> np.ndarray:
        """The image as float32 RGB in [0, 1], (height, width, 3): undistorted, then resized."""
        import cv2

        if not self.image_path.is_file():
            raise GenlsError(f"{self.image_path}: image file not found")
        img = cv2.imread(str(self.image_path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise GenlsError(f"{self.image_path}: unreadable or corrupt image")
        img = to_rgb_float(img, self.background)
        h, w = img.shape[:2]
        if (w, h) != tuple(self.source_size):
            raise GenlsError(
                f"{self.image_path}: image is {w}x{h} but its camera is {self.source_size[0]}x{self.source_size[1]}"
            )
        if self.distortion is not None:
            assert self.source_K is not None and self._undistort_K is not None
            img = cv2.undistort(img, self.source_K, self.distortion, None, self._undistort_K)
        if (w, h) != (self.width, self.height):
            interp = cv2.INTER_AREA if self.width < w else cv2.INTER_LINEAR
            img = cv2.resize(img, (self.width, self.height), interpolation=interp)
        return np.clip(img, 0.0, 1.0).astype(np.float32, copy=False)


def to_rgb_float(img: np.ndarray, background=(0.0, 0.0, 0.0)) -> np.ndarray:
    """cv2.imread output (gray, BGR or BGRA; 8 or 16 bit) to float32 RGB in [0, 1]."""
    import cv2

    scale = 65535.0 if img.dtype == np.uint16 else 255.0 if img.dtype == np.uint8 else 1.0
    img = img.astype(np.float32) / scale
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 4:
        rgb = cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2RGB)
        a = img[:, :, 3:4]
        return rgb * a + np.asarray(background, np.float32) * (1.0 - a)
    return cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2RGB)


def make_camera(
    name: str,
    image_path: Path,
    viewmat: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
    distortion: np.ndarray | None = None,
    resolution: int | None = None,
    background=(0.0, 0.0, 0.0),
) -> Camera:
    """A Camera for an image of ``size`` (w, h) with intrinsics K, undistorted then resized."""
    import cv2

    w, h = int(size[0]), int(size[1])
    if w < 1 or h < 1:
        raise GenlsError(f"{image_path}: camera size {w}x{h} is not positive")
    K_src = np.asarray(K, np.float64)
    # the rasterizer checks only shapes per render (genls_cli.ops.check_inputs): a camera's values
    # are checked here, where it enters
    if not np.isfinite(K_src).all() or K_src[0, 0] <= 0 or K_src[1, 1] <= 0:
        raise GenlsError(f"{image_path}: camera intrinsics must be finite with positive focal lengths")
    if not np.isfinite(np.asarray(viewmat, np.float64)).all():
        raise GenlsError(f"{image_path}: camera pose contains NaN or inf")
    K_use = K_src
    if distortion is not None:
        K_use, _ = cv2.getOptimalNewCameraMatrix(K_src, distortion, (w, h), 0.0, (w, h))
    tw, th = target_size(w, h, resolution)
    K_out = K_use.copy()
    K_out[0, :] *= tw / w
    K_out[1, :] *= th / h
    return Camera(
        name=name,
        image_path=Path(image_path),
        viewmat=np.asarray(viewmat, np.float64),
        K=K_out,
        width=tw,
        height=th,
        source_size=(w, h),
        source_K=K_src,
        distortion=distortion,
        background=tuple(background),
        _undistort_K=K_use if distortion is not None else None,
    )
