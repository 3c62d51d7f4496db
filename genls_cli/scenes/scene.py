"""One :class:`Scene` for COLMAP models and transforms.json files, as the real tools write them.

``load_scene(path)`` accepts (docs/design.md, "Cameras and scenes")

* a COLMAP scene: ``images/`` plus ``sparse/0`` (or ``sparse``) with cameras/images/points3D in
  .bin or .txt form, read through pycolmap; any number of cameras of the models in
  :data:`~genls_cli.scenes.camera.SUPPORTED_MODELS`; image names may hold subfolders; with
  ``-r 2/4/8`` the Mip-NeRF 360 / 3DGS folders ``images_2/4/8`` are used when present;
* a transforms.json scene (nerfstudio ``ns-process-data``, instant-ngp ``colmap2nerf``) or a
  Blender NeRF-synthetic scene (``transforms_train.json`` + ``transforms_test.json``):
  camera-to-world poses in OpenGL axes, converted here to world-to-camera OpenCV; global or
  per-frame intrinsics; nerfstudio's ``applied_transform`` is undone, so a nerfstudio scene has
  the world of the COLMAP model it came from.

Images a scene lists but that are not on disk are skipped with one warning line (instant-ngp's
rule); a scene with none left is an error. Cameras are sorted by image name. The train/test split
is 3DGS's ``--eval`` rule (every 8th camera, starting with the first, is a test view) unless the
scene defines its own split (Blender's transforms_test.json).
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from genls_cli.errors import GenlsError, require_dir
from genls_cli.scenes.camera import DIVISORS, Camera, image_size, intrinsics_from_colmap, make_camera

LLFF_HOLD = 8
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".JPG", ".JPEG", ".PNG")
NAMES_SHOWN = 3  # missing image names a warning lists

Warn = Callable[[str], None]


@dataclass
class Scene:
    root: Path
    cameras: list[Camera]
    points: np.ndarray  # (P, 3) float32, may be empty
    colors: np.ndarray  # (P, 3) float32 in [0, 1]
    test_names: set[str] | None = None  # explicit split; None = every 8th camera
    bounds: tuple[np.ndarray, np.ndarray] | None = None  # optional scene box (min, max)
    kind: str = "colmap"
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.cameras = sorted(self.cameras, key=lambda c: c.name)

    # ------------------------------------------------------------------ split
    def is_test(self, index: int) -> bool:
        if self.test_names is not None:
            return self.cameras[index].name in self.test_names
        return index % LLFF_HOLD == 0

    def split(self, eval: bool = True) -> tuple[list[Camera], list[Camera]]:
        """(train, test) cameras; without ``eval`` every camera trains and none tests."""
        if not eval:
            return list(self.cameras), []
        train = [c for i, c in enumerate(self.cameras) if not self.is_test(i)]
        test = [c for i, c in enumerate(self.cameras) if self.is_test(i)]
        return train, test

    def camera(self, name: str) -> Camera:
        """Look a camera up by image name or stem."""
        for c in self.cameras:
            if c.name == name or c.stem == name or Path(c.name).name == name:
                return c
        raise GenlsError(f"{self.root}: no camera for image {name!r}")

    def select(self, names: list[str] | None) -> list[Camera]:
        return list(self.cameras) if not names else [self.camera(n) for n in names]

    # ------------------------------------------------------------------ geometry
    @property
    def extent(self) -> float:
        """3DGS's scene radius: 1.1 x the largest distance of a camera centre from their mean."""
        centers = np.stack([c.center for c in self.cameras])
        radius = float(np.linalg.norm(centers - centers.mean(0), axis=1).max()) * 1.1
        return radius if radius > 0 else 1.0

    def check_same_size(self) -> tuple[int, int]:
        """The one (width, height) of all cameras; an error naming the odd one out otherwise."""
        sizes = {(c.width, c.height) for c in self.cameras}
        if len(sizes) > 1:
            first = self.cameras[0]
            odd = next(c for c in self.cameras if (c.width, c.height) != (first.width, first.height))
            raise GenlsError(
                f"{odd.image_path}: image size {odd.width}x{odd.height} differs from "
                f"{first.width}x{first.height} of {first.name}; this command needs one image size"
            )
        return sizes.pop()


# ---------------------------------------------------------------------------- dispatch


def stderr_warning(message: str) -> None:
    """The default ``warn``: one ``genls: warning: ...`` line on stderr."""
    sys.stderr.write("genls: warning: " + " ".join(message.split()) + "\n")
    sys.stderr.flush()


def load_scene(
    path: str | Path,
    resolution: int | None = None,
    images: str = "images",
    background=(0.0, 0.0, 0.0),
    warn: Warn | None = None,
) -> Scene:
    """Load a COLMAP or transforms.json scene (see the module docstring).

    ``resolution``: as :func:`~genls_cli.scenes.camera.target_size`. ``background``: the colour
    RGBA images are composited on (fit-rgb's --background). ``warn`` is told, in one message,
    about listed images that are missing (default: one line on stderr)."""
    root = require_dir(path, "scene directory")
    warn = warn if warn is not None else stderr_warning
    sparse = find_colmap_model(root)
    if sparse is not None:
        scene = load_colmap(root, sparse, resolution, images, background, warn)
    elif (root / "transforms.json").is_file() or (root / "transforms_train.json").is_file():
        scene = load_transforms(root, resolution, background, warn)
    else:
        raise GenlsError(f"{root}: not a scene (expected sparse/0 with a COLMAP model, or transforms.json)")
    if not scene.cameras:
        raise GenlsError(f"{root}: the scene has no images")
    return scene


def find_colmap_model(root: Path) -> Path | None:
    for cand in (root / "sparse" / "0", root / "sparse"):
        if any((cand / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
            return cand
    return None


def _first_names(names: list[str]) -> str:
    return ", ".join(names[:NAMES_SHOWN]) + (", ..." if len(names) > NAMES_SHOWN else "")


def downscaled_folder(root: Path, images: str, resolution: int | None) -> Path | None:
    """``root/images_N`` for ``-r N`` (N in 2, 4, 8) when the scene has it (Mip-NeRF 360, 3DGS)."""
    if resolution in DIVISORS and resolution != 1:
        cand = root / f"{images}_{resolution}"
        if cand.is_dir():
            return cand
    return None


def downscaled_intrinsics(
    path: Path, K: np.ndarray, size: tuple[int, int], factor: int, exif_upright: bool
) -> tuple[np.ndarray, tuple[int, int]]:
    """(K, size) of a pre-downscaled copy of a ``size`` image: scaled by the file's actual size,
    which must be the full size divided by ``factor`` (rounded either way)."""
    w, h = size
    aw, ah = image_size(path, exif_upright)
    if abs(aw - w / factor) > 1 or abs(ah - h / factor) > 1:
        raise GenlsError(
            f"{path}: is {aw}x{ah}, but images_{factor} should hold the {w}x{h} images "
            f"divided by {factor} ({w / factor:g}x{h / factor:g})"
        )
    K = np.asarray(K, np.float64).copy()
    K[0, :] *= aw / w
    K[1, :] *= ah / h
    return K, (aw, ah)


# ---------------------------------------------------------------------------- COLMAP


def load_colmap(
    root: Path,
    sparse: Path,
    resolution: int | None,
    images: str = "images",
    background=(0.0, 0.0, 0.0),
    warn: Warn = stderr_warning,
) -> Scene:
    from genls_cli.signals import import_pycolmap

    pycolmap = import_pycolmap()

    image_dir = root / images
    if not image_dir.is_dir():
        raise GenlsError(f"{root}: COLMAP scene has no {images}/ folder")
    small_dir = downscaled_folder(root, images, resolution)
    try:
        rec = pycolmap.Reconstruction(str(sparse))
    except Exception as e:  # pycolmap raises a bare RuntimeError/ValueError on bad files
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise GenlsError(f"{sparse}: unreadable COLMAP model ({msg})") from None
    intr = {}
    for cid, cam in rec.cameras.items():
        model = cam.model.name if hasattr(cam.model, "name") else str(cam.model)
        try:
            intr[cid] = (intrinsics_from_colmap(model, np.asarray(cam.params)), (cam.width, cam.height))
        except GenlsError as e:
            raise GenlsError(f"{sparse}: camera {cid}: {e}") from None
        except ValueError:
            raise GenlsError(f"{sparse}: camera {cid}: wrong number of parameters for {model}") from None
    cameras, missing, listed = [], [], set()
    posed = [im for _, im in sorted(rec.images.items(), key=lambda kv: kv[1].name) if im.has_pose]
    for im in posed:
        name = im.name.replace("\\", "/")
        listed.add(name)
        cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        viewmat = np.eye(4)
        viewmat[:3, :] = np.asarray(cfw.matrix())
        if not np.all(np.isfinite(viewmat)):
            raise GenlsError(f"{sparse}: image {name}: its pose is not finite")
        (K, dist, fisheye), size = intr[im.camera_id]
        path = (small_dir or image_dir) / name
        if not path.is_file():
            missing.append(name)
            continue
        res = resolution
        if small_dir is not None:  # already downscaled on disk: use it as it is
            K, size = downscaled_intrinsics(path, K, size, resolution, exif_upright=False)
            res = 1
        # COLMAP reads the stored pixel grid and ignores EXIF orientation: so does genls.
        cameras.append(make_camera(name, path, viewmat, K, size, dist, res, background, fisheye, exif_upright=False))
    folder = small_dir or image_dir
    unlisted = sorted(
        p.relative_to(folder).as_posix()
        for p in folder.rglob("*")
        if p.suffix in IMAGE_EXTS and p.is_file() and p.relative_to(folder).as_posix() not in listed
    )
    if missing and not cameras:
        raise GenlsError(f"{sparse}: none of the {len(posed)} images of the model is in {folder} (first: {missing[0]})")
    ignored = (
        f"{len(unlisted)} image files in {folder.name}/ are not in the model and are ignored ({_first_names(unlisted)})"
    )
    if missing:
        msg = (
            f"{sparse}: {len(missing)} of the {len(posed)} images of the model are not in {folder} "
            f"and are skipped ({_first_names(missing)})"
        )
        warn(msg + (f"; {ignored}" if unlisted else ""))
    elif unlisted:  # a model that registered only some of the photos: say which were left out
        warn(f"{sparse}: the model lists {len(posed)} images, {folder} holds {len(posed) + len(unlisted)}: {ignored}")
    pts = [(p.xyz, p.color) for _, p in sorted(rec.points3D.items())]
    if pts:
        xyz = np.array([p[0] for p in pts], np.float32)
        rgb = np.array([p[1] for p in pts], np.float32) / 255.0
    else:
        xyz, rgb = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    if not np.all(np.isfinite(xyz)):
        raise GenlsError(f"{sparse}: points3D holds coordinates that are not finite")
    info = {
        "format": "colmap",
        "model": str(sparse),
        "images_dir": str(folder),
        "images_listed": len(posed),
        "images_missing": len(missing),
        "images_not_in_model": len(unlisted),
        "cameras": len(rec.cameras),
    }
    return Scene(root, cameras, xyz, rgb, kind="colmap", info=info)


# ---------------------------------------------------------------------------- transforms.json

_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
# camera_model values of transforms.json (nerfstudio's names, which are COLMAP's): perspective
# models carry k1..k3, p1, p2; OPENCV_FISHEYE carries k1..k4.
TRANSFORMS_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE")


def c2w_gl_to_viewmat(c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world in OpenGL axes (x right, y up, z back) to world-to-camera OpenCV."""
    c2w = np.asarray(c2w, np.float64)
    if c2w.shape == (3, 4):
        c2w = np.vstack([c2w, [0, 0, 0, 1]])
    return np.linalg.inv(c2w @ _GL_TO_CV)


def rigid_matrix(value, what: str) -> np.ndarray:
    """A 3x4 or 4x4 rigid transform (finite, rotation part orthonormal with det +1) as 4x4, or an error."""
    try:
        m = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise GenlsError(f"{what} is not a matrix of numbers") from None
    if m.shape not in ((3, 4), (4, 4)):
        raise GenlsError(f"{what} must be a 4x4 (or 3x4) matrix, got shape {list(m.shape)}")
    if not np.all(np.isfinite(m)):
        raise GenlsError(f"{what} holds values that are not finite (NaN or inf)")
    if m.shape == (3, 4):
        m = np.vstack([m, [0, 0, 0, 1]])
    R = m[:3, :3]
    if (
        not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6)
        or not np.allclose(R.T @ R, np.eye(3), atol=1e-3)
        or np.linalg.det(R) < 0
    ):
        raise GenlsError(f"{what} is not a rigid camera pose (rotation part not orthonormal, or last row not 0 0 0 1)")
    return m


def resolve_image(base: Path, file_path: str) -> Path | None:
    """The image file a transforms.json ``file_path`` names, or None when there is none.

    Backslashes are folder separators (Windows tools); a path without an extension (Blender's
    ``./train/r_0``) gets the first of IMAGE_EXTS that exists."""
    rel = Path(file_path.replace("\\", "/"))
    p = rel if rel.is_absolute() else base / rel
    if p.is_file():
        return p
    for ext in IMAGE_EXTS:
        cand = p.with_name(p.name + ext)
        if cand.is_file():
            return cand
    return None


def _number(doc: dict, key: str, default: float | None, where: str) -> float | None:
    value = doc.get(key, default)
    if value is None:
        return None
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise GenlsError(f"{where}: {key} {value!r} is not a number") from None
    if not math.isfinite(x):
        raise GenlsError(f"{where}: {key} is not finite ({value})")
    return x


def _frame_intrinsics(f: dict, img_path: Path, where: str):
    """(K, size, distortion, fisheye) of one frame, from its merged global + per-frame keys."""
    if "w" in f and "h" in f:
        w, h = (int(round(_number(f, k, None, where))) for k in ("w", "h"))
    else:  # Blender: the size of the image (upright, as viewers and ns-process-data's ffmpeg see it)
        w, h = image_size(img_path, exif_upright=True)
    if w < 1 or h < 1:
        raise GenlsError(f"{where}: image size {w}x{h} is not positive")
    if "fl_x" in f:
        fx = _number(f, "fl_x", None, where)
        fy = _number(f, "fl_y", fx, where)
    elif "camera_angle_x" in f:
        ax = _number(f, "camera_angle_x", None, where)
        if not 0 < ax < math.pi:
            raise GenlsError(f"{where}: camera_angle_x {ax} is not an angle in (0, pi) radians")
        fx = 0.5 * w / math.tan(0.5 * ax)
        ay = _number(f, "camera_angle_y", None, where)  # absent (Blender): square pixels, as in 3DGS
        fy = 0.5 * h / math.tan(0.5 * ay) if ay is not None and 0 < ay < math.pi else fx
    else:
        raise GenlsError(f"{where}: no focal length (fl_x or camera_angle_x)")
    cx, cy = _number(f, "cx", w / 2, where), _number(f, "cy", h / 2, where)
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    model = str(f.get("camera_model", "OPENCV_FISHEYE" if f.get("is_fisheye") is True else "OPENCV"))
    if model not in TRANSFORMS_MODELS:
        raise GenlsError(f"{where}: camera_model {model} is not supported ({', '.join(TRANSFORMS_MODELS)})")
    k = {key: _number(f, key, 0.0, where) for key in ("k1", "k2", "k3", "k4", "p1", "p2")}
    if model == "OPENCV_FISHEYE":
        return K, (w, h), np.array([k["k1"], k["k2"], k["k3"], k["k4"]]), True
    if k["k4"]:
        raise GenlsError(f"{where}: k4 {k['k4']} is only supported with camera_model OPENCV_FISHEYE")
    dist = np.array([k["k1"], k["k2"], k["p1"], k["p2"]] + ([k["k3"]] if k["k3"] else []))
    return K, (w, h), (dist if np.any(dist) else None), False


def _read_doc(fpath: Path) -> dict:
    try:
        doc = json.loads(fpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise GenlsError(f"{fpath}: unreadable transforms file ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list):
        raise GenlsError(f"{fpath}: no 'frames' list")
    return doc


def _aabb(doc: dict, fpath: Path) -> tuple[np.ndarray, np.ndarray] | None:
    if doc.get("aabb") is None:
        return None
    try:
        a = np.asarray(doc["aabb"], np.float64)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != (2, 3) or not np.all(np.isfinite(a)) or np.any(a[0] > a[1]):
        raise GenlsError(
            f"{fpath}: aabb must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] (2x3 finite numbers, "
            f"min <= max), got {json.dumps(doc['aabb'])[:80]}"
        )
    return a[0], a[1]


def load_transforms(
    root: Path, resolution: int | None, background=(0.0, 0.0, 0.0), warn: Warn = stderr_warning
) -> Scene:
    files = [root / "transforms.json"]
    test_names: set[str] | None = None
    if not files[0].is_file():  # Blender: its own train/test split (val is not used, as in 3DGS)
        files = [root / f"transforms_{s}.json" for s in ("train", "test") if (root / f"transforms_{s}.json").is_file()]
    small_dir = downscaled_folder(root, "images", resolution)
    cameras: list[Camera] = []
    missing: list[str] = []
    total = 0
    docs = []
    info: dict = {"format": "transforms", "files": [f.name for f in files]}
    for fpath in files:
        doc = _read_doc(fpath)
        docs.append((fpath, doc))
        applied = None
        if doc.get("applied_transform") is not None:
            applied = rigid_matrix(doc["applied_transform"], f"{fpath}: applied_transform")
            info["applied_transform_undone"] = True
        if "aabb_scale" in doc:
            scale = _number(doc, "aabb_scale", None, str(fpath))
            if scale is None or scale <= 0:
                raise GenlsError(f"{fpath}: aabb_scale {doc['aabb_scale']!r} must be a positive number")
            info["aabb_scale"] = scale
        is_test_file = fpath.name == "transforms_test.json"
        if is_test_file and test_names is None:
            test_names = set()
        glob = {k: v for k, v in doc.items() if k != "frames"}
        for i, frame in enumerate(doc["frames"]):
            where = f"{fpath}: frame {i}"
            if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
                raise GenlsError(f"{where} is malformed (expected an object with a file_path string)")
            if "transform_matrix" not in frame:
                raise GenlsError(f"{where} ({frame['file_path']}) has no transform_matrix")
            total += 1
            c2w = rigid_matrix(frame["transform_matrix"], f"{where} ({frame['file_path']}): transform_matrix")
            img_path = resolve_image(fpath.parent, frame["file_path"])
            if img_path is None:
                missing.append(frame["file_path"])
                continue
            f = {**glob, **frame}
            K, size, dist, fisheye = _frame_intrinsics(f, img_path, where)
            if applied is not None:  # nerfstudio's world is applied_transform @ the COLMAP world
                c2w = np.linalg.inv(applied) @ c2w
            viewmat = c2w_gl_to_viewmat(c2w)
            try:
                name = img_path.relative_to(root).as_posix()
            except ValueError:
                name = img_path.name
            res, path = resolution, img_path
            if small_dir is not None and Path(name).parts[0] == "images":
                small = small_dir.joinpath(*Path(name).parts[1:])
                if not small.is_file():
                    missing.append(small.relative_to(root).as_posix())
                    continue
                K, size = downscaled_intrinsics(small, K, size, resolution, exif_upright=True)
                res, path = 1, small
            cam = make_camera(name, path, viewmat, K, size, dist, res, background, fisheye, exif_upright=True)
            cameras.append(cam)
            if is_test_file and test_names is not None:
                test_names.add(cam.name)
    where = str(files[0]) if len(files) == 1 else f"{root} ({', '.join(f.name for f in files)})"
    if missing:
        if not cameras:
            raise GenlsError(f"{where}: none of its {total} frames has an image file (first: {missing[0]})")
        warn(f"{where}: {len(missing)} of {total} frames have no image file and are skipped ({_first_names(missing)})")
    info.update(frames_listed=total, frames_missing=len(missing))

    points = np.zeros((0, 3), np.float32)
    colors = np.zeros((0, 3), np.float32)
    ply = next(((fp, d) for fp, d in docs if d.get("ply_file_path")), None)
    if ply is not None:
        fpath, doc = ply
        ply_path = fpath.parent / str(doc["ply_file_path"]).replace("\\", "/")
        if not ply_path.is_file():
            raise GenlsError(f"{fpath}: ply_file_path {doc['ply_file_path']} not found")
        points, colors = _read_point_ply(ply_path)
        if doc.get("applied_transform") is not None:
            A = rigid_matrix(doc["applied_transform"], f"{fpath}: applied_transform")
            points = ((points.astype(np.float64) - A[:3, 3]) @ A[:3, :3]).astype(np.float32)  # A^-1 x
    bounds = next((b for fp, d in docs if (b := _aabb(d, fp)) is not None), None)
    return Scene(root, cameras, points, colors, test_names=test_names, bounds=bounds, kind="transforms", info=info)


def _read_point_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    from plyfile import PlyData

    try:
        v = PlyData.read(str(path))["vertex"].data
        xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float32)
        if all(k in v.dtype.names for k in ("red", "green", "blue")):
            rgb = np.stack([v["red"], v["green"], v["blue"]], 1).astype(np.float32) / 255.0
        else:
            rgb = np.full_like(xyz, 0.5)
    except Exception as e:
        raise GenlsError(f"{path}: unreadable point cloud ({e})") from None
    if not np.all(np.isfinite(xyz)):
        raise GenlsError(f"{path}: point coordinates that are not finite")
    return xyz, rgb
