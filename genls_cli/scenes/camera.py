"""Cameras in genls conventions (docs/design.md, "Cameras and scenes") and their lazily loaded, undistorted images.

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
# The largest image --resolution may ask for: 4x the source per side and 16384 px per side, far
# beyond any useful upscale and far below what would make OpenCV allocate gigabytes.
MAX_UPSCALE = 4
MAX_SIDE = 16384

# COLMAP camera models genls understands, with the OpenCV distortion vector they map to.
SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE")
EXIF_ORIENTATION = 0x0112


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
    if w > min(MAX_UPSCALE * width, MAX_SIDE) or h > min(MAX_UPSCALE * height, MAX_SIDE):
        raise GenlsError(
            f"--resolution {resolution}: would make a {width}x{height} image {w}x{h} pixels; "
            f"genls upscales at most {MAX_UPSCALE}x and to {MAX_SIDE} px per side"
        )
    return int(w), int(h)


def intrinsics_from_colmap(model: str, params: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """Return (K, distortion coefficients or None, fisheye) for a COLMAP camera model.

    The coefficients are OpenCV's (k1, k2, p1, p2[, k3, ...]) for the perspective models and
    cv2.fisheye's (k1, k2, k3, k4) for OPENCV_FISHEYE (``fisheye`` True: an equidistant lens, whose
    image needs undistorting even with all coefficients zero)."""
    p = [float(v) for v in params]
    fisheye = False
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
    elif model == "OPENCV_FISHEYE":
        fx, fy, cx, cy, k1, k2, k3, k4 = p
        dist = np.array([k1, k2, k3, k4], np.float64)
        fisheye = True
    else:
        raise GenlsError(f"camera model {model} is not supported (supported: {', '.join(SUPPORTED_MODELS)})")
    if not np.all(np.isfinite(p)):
        raise GenlsError(f"camera model {model}: parameters are not finite ({', '.join(map(str, p))})")
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    if dist is not None and not fisheye and not np.any(dist):
        dist = None
    return K, dist, fisheye


@dataclass
class Camera:
    name: str  # image file name, relative to the scene's image folder
    image_path: Path
    viewmat: np.ndarray  # (4, 4) float64, world-to-camera, OpenCV axes
    K: np.ndarray  # (3, 3) float64, intrinsics of the image as genls uses it
    width: int
    height: int
    source_size: tuple[int, int] = (0, 0)  # (width, height) of the file on disk (as the camera sees it)
    source_K: np.ndarray | None = None  # intrinsics of the file on disk (before undistortion)
    distortion: np.ndarray | None = None  # OpenCV (or cv2.fisheye) distortion coefficients of the file
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)  # for RGBA images
    fisheye: bool = False  # OPENCV_FISHEYE: undistorted with cv2.fisheye
    exif_upright: bool = True  # where the EXIF orientation keeps the size, apply it (see read_oriented)
    _undistort_K: np.ndarray | None = field(default=None, repr=False)

    @property
    def stem(self) -> str:
        return Path(self.name).stem

    def output_name(self, suffix: str = ".png") -> Path:
        """The relative path of this view's file in an output folder (genls render, pca-viz,
        query --scene, fit-rgb --save-renders): the image's name in the scene with ``suffix``,
        sub-folders kept, so a Blender capture's train/r_0 and test/r_0 stay apart; ``.``,
        ``..``, empty and root parts are dropped, so no name leaves the output folder."""
        from pathlib import PurePosixPath

        parts = [p for p in PurePosixPath(self.name.replace("\\", "/")).parts if p not in ("", ".", "..", "/")]
        rel = Path(*parts) if parts else Path(self.stem or "view")
        return rel.with_suffix(suffix)

    def tensors(self, device="cpu"):
        """(viewmat, K) as float32 torch tensors on ``device``, as the rasterizer takes them."""
        import torch

        return (
            torch.as_tensor(self.viewmat, dtype=torch.float32, device=device),
            torch.as_tensor(self.K, dtype=torch.float32, device=device),
        )

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        R, t = self.viewmat[:3, :3], self.viewmat[:3, 3]
        return -R.T @ t

    def load_image(self) -> np.ndarray:
        """The image as float32 RGB in [0, 1], (height, width, 3): upright as its camera sees it,
        alpha composited on ``background``, undistorted, then resized."""
        return self._as_seen(to_rgb_float(self._read(), self.background))

    def load_transparency(self) -> tuple[np.ndarray, np.ndarray]:
        """(image, transparency): the image as :meth:`load_image` gives it, and how much of the
        background shows through each pixel (1 - alpha), float32 (height, width, 1); zeros for a
        photo without alpha. Compositing is linear in the background, and so are undistortion
        and resizing: the image on black plus transparency x background is the image on any
        background, and the difference of the images on white and on black is the transparency.
        The file is read once; a photo without alpha is composited and resized once."""
        raw = self._read()
        if raw.ndim == 2 or raw.shape[2] in (1, 3):  # no alpha channel
            image = self._as_seen(to_rgb_float(raw, self.background))
            return image, np.zeros(image.shape[:2] + (1,), np.float32)
        black = self._as_seen(to_rgb_float(raw, (0.0, 0.0, 0.0)))
        white = self._as_seen(to_rgb_float(raw, (1.0, 1.0, 1.0)))
        clear = np.clip(white - black, 0.0, 1.0)[:, :, :1]
        image = np.clip(black + clear * np.asarray(self.background, np.float32), 0.0, 1.0)
        return image.astype(np.float32, copy=False), clear

    def _read(self) -> np.ndarray:
        """The file's pixels as cv2 decodes them (alpha kept), upright as the camera sees them."""
        return read_oriented(self.image_path, self.source_size, self.exif_upright)

    def _as_seen(self, img: np.ndarray) -> np.ndarray:
        """An RGB float image of the file's size undistorted and resized as the camera sees it."""
        import cv2

        h, w = img.shape[:2]
        if (w, h) != tuple(self.source_size):
            raise GenlsError(
                f"{self.image_path}: image is {w}x{h} but its camera is {self.source_size[0]}x{self.source_size[1]}"
            )
        if self.distortion is not None:
            assert self.source_K is not None and self._undistort_K is not None
            if self.fisheye:
                m1, m2 = cv2.fisheye.initUndistortRectifyMap(
                    self.source_K, self.distortion, np.eye(3), self._undistort_K, (w, h), cv2.CV_32FC1
                )
                img = cv2.remap(img, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            else:
                img = cv2.undistort(img, self.source_K, self.distortion, None, self._undistort_K)
        if (w, h) != (self.width, self.height):
            interp = cv2.INTER_AREA if self.width < w else cv2.INTER_LINEAR
            img = cv2.resize(img, (self.width, self.height), interpolation=interp)
        return np.clip(img, 0.0, 1.0).astype(np.float32, copy=False)


# ---------------------------------------------------------------------------- image files


def exif_orientation(path: Path) -> int:
    """The EXIF orientation tag (1..8) of an image file; 1 when it has none or it is unreadable."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            value = int(im.getexif().get(EXIF_ORIENTATION, 1))
    except Exception:  # not an image PIL knows, or broken EXIF: no orientation to apply
        return 1
    return value if 1 <= value <= 8 else 1


def apply_orientation(img: np.ndarray, orientation: int) -> np.ndarray:
    """Turn a stored pixel grid upright by its EXIF orientation (as viewers and PIL's exif_transpose do)."""
    if orientation == 2:
        return img[:, ::-1]
    if orientation == 3:
        return img[::-1, ::-1]
    if orientation == 4:
        return img[::-1]
    if orientation == 5:
        return img.swapaxes(0, 1)
    if orientation == 6:
        return np.rot90(img, -1)
    if orientation == 7:
        return np.rot90(img, 2).swapaxes(0, 1)
    if orientation == 8:
        return np.rot90(img, 1)
    return img


def read_oriented(path: Path, size: tuple[int, int], exif_upright: bool = True) -> np.ndarray:
    """cv2.imread(IMREAD_UNCHANGED) of ``path``, turned by its EXIF orientation where the camera sees it so.

    IMREAD_UNCHANGED keeps alpha and 16 bits but ignores EXIF orientation. The camera's ``size``
    decides which pixel grid it was calibrated on: the upright one when only it has that size (a
    90-degree tag on a non-square photo), the stored one when only it has (COLMAP ignores EXIF
    orientation); where both have it (180 degrees, mirrors, square images) ``exif_upright`` decides.
    """
    import cv2

    if not path.is_file():
        raise GenlsError(f"{path}: image file not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise GenlsError(f"{path}: unreadable or corrupt image")
    orientation = exif_orientation(path)
    if orientation != 1:
        upright = np.ascontiguousarray(apply_orientation(img, orientation))
        raw_fits = (img.shape[1], img.shape[0]) == tuple(size)
        upright_fits = (upright.shape[1], upright.shape[0]) == tuple(size)
        if upright_fits and (exif_upright or not raw_fits):
            return upright
    return img


def image_size(path: Path, exif_upright: bool = True) -> tuple[int, int]:
    """(width, height) of an image file from its header, upright by its EXIF orientation if asked."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            w, h = im.size
    except FileNotFoundError:
        raise GenlsError(f"{path}: image file not found") from None
    except Exception:  # a format PIL does not read: decode it with OpenCV
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise GenlsError(f"{path}: unreadable or corrupt image") from None
        return img.shape[1], img.shape[0]
    if exif_upright and exif_orientation(path) >= 5:
        w, h = h, w
    return int(w), int(h)


def to_rgb_float(img: np.ndarray, background=(0.0, 0.0, 0.0)) -> np.ndarray:
    """cv2.imread output (gray, gray+alpha, BGR or BGRA; 8 or 16 bit) to float32 RGB in [0, 1].

    Alpha is composited on ``background`` (straight alpha, as PNG stores it): rgb * a + bg * (1 - a).
    """
    import cv2

    scale = 65535.0 if img.dtype == np.uint16 else 255.0 if img.dtype == np.uint8 else 1.0
    img = img.astype(np.float32) / scale
    if img.ndim == 2:
        img = img[:, :, None]
    if img.shape[2] in (1, 2):
        rgb = np.repeat(img[:, :, :1], 3, axis=2)
    else:
        rgb = cv2.cvtColor(np.ascontiguousarray(img[:, :, :3]), cv2.COLOR_BGR2RGB)
    if img.shape[2] in (2, 4):
        a = img[:, :, -1:]
        return rgb * a + np.asarray(background, np.float32) * (1.0 - a)
    return rgb


def make_camera(
    name: str,
    image_path: Path,
    viewmat: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
    distortion: np.ndarray | None = None,
    resolution: int | None = None,
    background=(0.0, 0.0, 0.0),
    fisheye: bool = False,
    exif_upright: bool = True,
) -> Camera:
    """A Camera for an image of ``size`` (w, h) with intrinsics K, undistorted then resized.

    Undistortion keeps the image size and picks the pinhole K that leaves no invalid pixels
    (OpenCV's getOptimalNewCameraMatrix with alpha 0, or cv2.fisheye's balance 0)."""
    import cv2

    w, h = int(size[0]), int(size[1])
    if w < 1 or h < 1:
        raise GenlsError(f"{image_path}: camera size {w}x{h} is not positive")
    K_src = np.asarray(K, np.float64)
    # the rasterizer checks only shapes per render (genls_cli.ops.check_inputs): a camera's values
    # are checked here, where it enters
    if not np.isfinite(K_src).all() or K_src[0, 0] <= 0 or K_src[1, 1] <= 0:
        raise GenlsError(
            f"{image_path}: camera intrinsics must be finite with positive focal lengths "
            f"(fx {K_src[0, 0]}, fy {K_src[1, 1]})"
        )
    if not np.isfinite(np.asarray(viewmat, np.float64)).all():
        raise GenlsError(f"{image_path}: camera pose contains NaN or inf")
    K_use = K_src
    if fisheye:
        distortion = np.zeros(4) if distortion is None else np.asarray(distortion, np.float64)
        K_use = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
            K_src, distortion, (w, h), np.eye(3), balance=0.0
        )
    elif distortion is not None:
        K_use, _ = cv2.getOptimalNewCameraMatrix(K_src, distortion, (w, h), 0.0, (w, h))
    tw, th = target_size(w, h, resolution)
    K_out = np.asarray(K_use, np.float64).copy()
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
        fisheye=fisheye,
        exif_upright=exif_upright,
        _undistort_K=K_use if distortion is not None else None,
    )


def view_pairs(cameras: list[Camera], k: int) -> list[tuple[int, int]]:
    """Each view with its ``k`` nearest views among those facing within 90 degrees of it."""
    centers = np.stack([c.center for c in cameras])
    dirs = np.stack([c.viewmat[2, :3] for c in cameras])  # optical axes in world coordinates
    dist = np.linalg.norm(centers[:, None] - centers[None], axis=2)
    dist[dirs @ dirs.T <= 0] = np.inf
    np.fill_diagonal(dist, np.inf)
    pairs = set()
    for i in range(len(cameras)):
        for j in np.argsort(dist[i])[:k]:
            if np.isfinite(dist[i, j]):
                pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)
