"""One :class:`Scene` for COLMAP models and transforms.json files.

``load_scene(path)`` accepts

* a COLMAP scene: ``images/`` plus ``sparse/0`` (or ``sparse``) with cameras/images/points3D in
  .bin or .txt form, read through pycolmap;
* a transforms.json scene (nerfstudio, instant-ngp) or a Blender scene
  (``transforms_train.json`` + ``transforms_test.json``): camera-to-world poses in OpenGL axes,
  converted here to world-to-camera OpenCV.

Cameras are sorted by image name. The train/test split is 3DGS's ``--eval`` rule (every 8th
camera, starting with the first, is a test view) unless the scene defines its own split.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from genls_cli.errors import GenlsError, require_dir
from genls_cli.scenes.camera import Camera, intrinsics_from_colmap, make_camera

LLFF_HOLD = 8
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".JPG", ".JPEG", ".PNG")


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

def load_scene(path: str | Path, resolution: int | None = None, images: str = "images") -> Scene:
    root = require_dir(path, "scene directory")
    sparse = find_colmap_model(root)
    if sparse is not None:
        scene = load_colmap(root, sparse, resolution, images)
    elif (root / "transforms.json").is_file() or (root / "transforms_train.json").is_file():
        scene = load_transforms(root, resolution)
    else:
        raise GenlsError(
            f"{root}: not a scene (expected sparse/0 with a COLMAP model, or transforms.json)"
        )
    if not scene.cameras:
        raise GenlsError(f"{root}: the scene has no images")
    return scene


def find_colmap_model(root: Path) -> Path | None:
    for cand in (root / "sparse" / "0", root / "sparse"):
        if any((cand / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
            return cand
    return None


# ---------------------------------------------------------------------------- COLMAP

def load_colmap(root: Path, sparse: Path, resolution: int | None, images: str = "images") -> Scene:
    import pycolmap

    image_dir = root / images
    if not image_dir.is_dir():
        raise GenlsError(f"{root}: COLMAP scene has no {images}/ folder")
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
    cameras = []
    for _, im in sorted(rec.images.items(), key=lambda kv: kv[1].name):
        if not im.has_pose:
            continue
        cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        viewmat = np.eye(4)
        viewmat[:3, :] = np.asarray(cfw.matrix())
        (K, dist), size = intr[im.camera_id]
        cameras.append(make_camera(im.name, image_dir / im.name, viewmat, K, size, dist, resolution))
    pts = [(p.xyz, p.color) for _, p in sorted(rec.points3D.items())]
    if pts:
        xyz = np.array([p[0] for p in pts], np.float32)
        rgb = np.array([p[1] for p in pts], np.float32) / 255.0
    else:
        xyz, rgb = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    return Scene(root, cameras, xyz, rgb, kind="colmap")


# ---------------------------------------------------------------------------- transforms.json

_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def c2w_gl_to_viewmat(c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world in OpenGL axes (x right, y up, z back) to world-to-camera OpenCV."""
    c2w = np.asarray(c2w, np.float64)
    if c2w.shape == (3, 4):
        c2w = np.vstack([c2w, [0, 0, 0, 1]])
    return np.linalg.inv(c2w @ _GL_TO_CV)


def _resolve_image(root: Path, file_path: str) -> Path:
    p = (root / file_path).resolve() if not Path(file_path).is_absolute() else Path(file_path)
    if p.suffix == "" or not p.exists():
        for ext in IMAGE_EXTS:
            cand = p.with_name(p.name + ext)
            if cand.exists():
                return cand
    return p


def _image_size(path: Path) -> tuple[int, int]:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise GenlsError(f"{path}: image file missing or unreadable")
    return img.shape[1], img.shape[0]


def load_transforms(root: Path, resolution: int | None) -> Scene:
    files = [root / "transforms.json"]
    test_names: set[str] | None = None
    if not files[0].is_file():
        files = [root / f"transforms_{s}.json" for s in ("train", "test") if (root / f"transforms_{s}.json").is_file()]
    cameras: list[Camera] = []
    docs = []
    for fpath in files:
        try:
            doc = json.loads(fpath.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise GenlsError(f"{fpath}: unreadable transforms file ({e})") from None
        if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list):
            raise GenlsError(f"{fpath}: no 'frames' list")
        docs.append(doc)
        is_test_file = fpath.name == "transforms_test.json"
        if is_test_file and test_names is None:
            test_names = set()
        model = str(doc.get("camera_model", "OPENCV"))
        if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
            raise GenlsError(f"{fpath}: camera model {model} is not supported (OPENCV or PINHOLE)")
        for i, frame in enumerate(doc["frames"]):
            try:
                f = {**doc, **frame}
                img_path = _resolve_image(fpath.parent, str(frame["file_path"]))
                if "w" in f and "h" in f:
                    size = (int(f["w"]), int(f["h"]))
                else:
                    size = _image_size(img_path)
                w, h = size
                if "fl_x" in f:
                    fx = float(f["fl_x"])
                    fy = float(f.get("fl_y", fx))
                elif "camera_angle_x" in f:
                    fx = 0.5 * w / math.tan(0.5 * float(f["camera_angle_x"]))
                    fy = 0.5 * h / math.tan(0.5 * float(f["camera_angle_y"])) if "camera_angle_y" in f else fx
                else:
                    raise GenlsError(f"{fpath}: frame {i} has no focal length (fl_x or camera_angle_x)")
                cx, cy = float(f.get("cx", w / 2)), float(f.get("cy", h / 2))
                K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
                dist = np.array([float(f.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2")])
                dist = dist if np.any(dist) else None
                viewmat = c2w_gl_to_viewmat(np.asarray(frame["transform_matrix"], np.float64))
            except GenlsError:
                raise
            except (KeyError, TypeError, ValueError, np.linalg.LinAlgError) as e:
                raise GenlsError(f"{fpath}: frame {i} is malformed ({e})") from None
            try:
                name = str(img_path.relative_to(root))
            except ValueError:
                name = img_path.name
            cam = make_camera(name, img_path, viewmat, K, size, dist, resolution)
            cameras.append(cam)
            if is_test_file and test_names is not None:
                test_names.add(cam.name)

    points = np.zeros((0, 3), np.float32)
    colors = np.zeros((0, 3), np.float32)
    ply_rel = next((d["ply_file_path"] for d in docs if "ply_file_path" in d), None)
    if ply_rel:
        points, colors = _read_point_ply(root / ply_rel)
    bounds = None
    aabb = next((d.get("aabb") for d in docs if d.get("aabb") is not None), None)
    if aabb is not None:
        a = np.asarray(aabb, np.float64).reshape(2, 3)
        bounds = (a[0], a[1])
    return Scene(root, cameras, points, colors, test_names=test_names, bounds=bounds, kind="transforms")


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
    return xyz, rgb
