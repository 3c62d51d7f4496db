"""One synthetic scene in the dialect of each tool users' scenes come from (``genls synth --format``).

:func:`generate` first writes the scene as ``images/`` plus a COLMAP text model in ``sparse/0``
(see :mod:`genls_cli.synth.writer`); :func:`write_dialect` then rewrites that folder the way the
tool would have left it, following each tool's writer:

* ``colmap``: ``sparse/0/*.bin`` written by pycolmap's ``Reconstruction.write`` (COLMAP's binary
  model, with pycolmap's rigs and frames);
* ``colmap-text``: ``sparse/0/*.txt`` written by pycolmap's ``Reconstruction.write_text``;
* ``nerfstudio``: what ``ns-process-data`` leaves (nerfstudio's ``colmap_to_json``):
  ``transforms.json`` with the intrinsics of each frame's camera in the frame (its multi-camera
  form: ``w h fl_x fl_y cx cy k1 k2 p1 p2 camera_model``), ``file_path`` ``images/NAME``,
  ``colmap_im_id``, camera-to-world in OpenGL camera axes in nerfstudio's world
  (``applied_transform`` = world axes (x, z, -y) of COLMAP's), ``ply_file_path`` ``sparse_pc.ply``
  (nerfstudio's ASCII PLY of points3D in that world), the model moved to ``colmap/sparse/0``;
* ``instant-ngp``: what ``colmap2nerf.py`` writes: one global camera (``camera_angle_x/y fl_x fl_y
  k1 k2 k3 k4 p1 p2 is_fisheye cx cy w h aabb_scale``), frames with ``file_path``
  ``./images/NAME`` (with its extension), ``sharpness`` (variance of the Laplacian, as
  colmap2nerf computes it) and the camera-to-world in OpenGL camera axes; no points. colmap2nerf
  also re-centres, re-orients and re-scales the world, which it records nowhere; that is a choice
  of the converter, not of the format, so the world here stays COLMAP's;
* ``blender``: NeRF-synthetic: ``transforms_train.json``, ``transforms_val.json`` and
  ``transforms_test.json`` with ``camera_angle_x`` only and frames ``{file_path: ./SPLIT/r_I,
  rotation, transform_matrix}`` (no extension), RGBA PNGs in ``train/ val/ test/`` (alpha 0 where
  the pixel centre hits nothing), no points; val holds the test views again.

The dialects have no lens distortion (the synthetic cameras are pinholes: PINHOLE in COLMAP,
OPENCV with zero coefficients in nerfstudio, zero coefficients in instant-ngp); the loaders'
distortion handling is tested on scenes written with distortion on purpose.

Each writer returns ``image_paths``: view name -> the image file (relative to the scene) that
holds that view in this dialect; :func:`generate` stores it, with ``format``, in scene.json.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from genls_cli.errors import GenlsError

FORMATS = ("colmap", "colmap-text", "nerfstudio", "instant-ngp", "blender")
BLENDER_ROTATION = 0.012566370614359171  # the (unused) "rotation" every NeRF-synthetic frame carries
INGP_AABB_SCALE = 4
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])  # flips camera y and z: OpenCV <-> OpenGL camera axes


def check_format(fmt: str) -> str:
    if fmt not in FORMATS:
        raise GenlsError(f"--format {fmt}: expected one of {', '.join(FORMATS)}")
    return fmt


def write_dialect(root: Path, fmt: str, test_names: set[str]) -> dict[str, str]:
    """Rewrite the synthetic scene in ``root`` (images/ + sparse/0 text model) in dialect ``fmt``;
    ``test_names``: the scene's test views (Blender's test split)."""
    if check_format(fmt) == "blender":
        return write_blender(root, test_names)
    writer = {
        "colmap": write_colmap_binary,
        "colmap-text": write_colmap_text,
        "nerfstudio": write_nerfstudio,
        "instant-ngp": write_instant_ngp,
    }[fmt]
    return writer(root)


# ---------------------------------------------------------------------------- shared


def _model(root: Path):
    from genls_cli.signals import import_pycolmap

    return import_pycolmap().Reconstruction(str(root / "sparse" / "0"))


def _images(rec) -> list:
    """The model's images in image-id order (the order COLMAP and the converters walk them)."""
    return [rec.images[i] for i in sorted(rec.images)]


def _w2c(image) -> np.ndarray:
    cfw = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
    m = np.eye(4)
    m[:3, :] = np.asarray(cfw.matrix())
    return m


def c2w_opengl(w2c: np.ndarray) -> np.ndarray:
    """World-to-camera (OpenCV axes) to the camera-to-world, OpenGL camera axes, that transforms.json holds."""
    return np.linalg.inv(w2c) @ _CV_TO_GL


def _pinhole(camera) -> tuple[float, float, float, float]:
    model = camera.model.name if hasattr(camera.model, "name") else str(camera.model)
    p = [float(v) for v in camera.params]
    if model == "PINHOLE":
        return p[0], p[1], p[2], p[3]
    if model == "SIMPLE_PINHOLE":
        return p[0], p[0], p[1], p[2]
    raise GenlsError(f"camera model {model}: the dialect writers take pinhole synthetic cameras only")


def _replace_model(root: Path, write) -> None:
    rec = _model(root)
    sparse = root / "sparse" / "0"
    shutil.rmtree(sparse)
    sparse.mkdir(parents=True)
    write(rec, str(sparse))


def _dump(path: Path, doc: dict) -> None:
    path.write_text(json.dumps(doc, indent=4) + "\n")


def _same_names(rec) -> dict[str, str]:
    return {im.name: f"images/{im.name}" for im in _images(rec)}


# ---------------------------------------------------------------------------- COLMAP


def write_colmap_binary(root: Path) -> dict[str, str]:
    _replace_model(root, lambda rec, d: rec.write(d))
    return _same_names(_model(root))


def write_colmap_text(root: Path) -> dict[str, str]:
    _replace_model(root, lambda rec, d: rec.write_text(d))
    return _same_names(_model(root))


# ---------------------------------------------------------------------------- nerfstudio


def nerfstudio_applied_transform() -> np.ndarray:
    """nerfstudio's ``applied_transform`` (3x4): its world is COLMAP's with axes (x, z, -y)."""
    a = np.eye(4)[:3, :]
    a = a[[0, 2, 1], :]
    a[2, :] *= -1
    return a


def write_nerfstudio(root: Path) -> dict[str, str]:
    rec = _model(root)
    A = np.vstack([nerfstudio_applied_transform(), [0, 0, 0, 1]])
    frames = []
    for image_id in sorted(rec.images):
        im = rec.images[image_id]
        cam = rec.cameras[im.camera_id]
        fx, fy, cx, cy = _pinhole(cam)
        frames.append(
            {
                "file_path": f"images/{im.name}",
                "transform_matrix": (A @ c2w_opengl(_w2c(im))).tolist(),
                "colmap_im_id": int(image_id),
                "w": int(cam.width),
                "h": int(cam.height),
                "fl_x": fx,
                "fl_y": fy,
                "cx": cx,
                "cy": cy,
                "k1": 0.0,
                "k2": 0.0,
                "p1": 0.0,
                "p2": 0.0,
                "camera_model": "OPENCV",
            }
        )
    ids = sorted(rec.points3D)
    xyz = np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
    rgb = np.array([rec.points3D[i].color for i in ids], np.uint8).reshape(-1, 3)
    xyz_ns = xyz @ A[:3, :3].T + A[:3, 3]
    lines = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(xyz_ns)}",
        "property float x",
        "property float y",
        "property float z",
        "property uint8 red",
        "property uint8 green",
        "property uint8 blue",
        "end_header",
    ]
    lines += [f"{x:8f} {y:8f} {z:8f} {r} {g} {b}" for (x, y, z), (r, g, b) in zip(xyz_ns, rgb)]
    (root / "sparse_pc.ply").write_text("\n".join(lines) + "\n")
    _dump(
        root / "transforms.json",
        {"frames": frames, "applied_transform": A[:3].tolist(), "ply_file_path": "sparse_pc.ply"},
    )
    (root / "colmap").mkdir()
    shutil.move(str(root / "sparse"), str(root / "colmap" / "sparse"))
    return _same_names(rec)


# ---------------------------------------------------------------------------- instant-ngp


def sharpness(path: Path) -> float:
    """colmap2nerf's frame sharpness: the variance of the Laplacian of the grey image."""
    import cv2

    grey = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def write_instant_ngp(root: Path) -> dict[str, str]:
    import math

    rec = _model(root)
    if len(rec.cameras) != 1:
        raise GenlsError("instant-ngp's transforms.json has one camera; the scene has several")
    cam = next(iter(rec.cameras.values()))
    fx, fy, cx, cy = _pinhole(cam)
    w, h = float(cam.width), float(cam.height)
    frames = [
        {
            "file_path": f"./images/{im.name}",
            "sharpness": sharpness(root / "images" / im.name),
            "transform_matrix": c2w_opengl(_w2c(im)).tolist(),
        }
        for im in _images(rec)
    ]
    doc = {
        "camera_angle_x": math.atan(w / (fx * 2)) * 2,
        "camera_angle_y": math.atan(h / (fy * 2)) * 2,
        "fl_x": fx,
        "fl_y": fy,
        "k1": 0.0,
        "k2": 0.0,
        "k3": 0.0,
        "k4": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "is_fisheye": False,
        "cx": cx,
        "cy": cy,
        "w": w,
        "h": h,
        "aabb_scale": INGP_AABB_SCALE,
        "frames": frames,
    }
    _dump(root / "transforms.json", doc)
    shutil.rmtree(root / "sparse")
    return _same_names(rec)


# ---------------------------------------------------------------------------- Blender


def write_blender(root: Path, test_names: set[str]) -> dict[str, str]:
    """NeRF-synthetic layout; the test split is ``test_names`` (the scene's test views)."""
    import math

    import cv2

    from genls_cli.formats.images import write_png

    rec = _model(root)
    cam = next(iter(rec.cameras.values()))
    fx, fy, cx, cy = _pinhole(cam)
    if (
        len(rec.cameras) != 1
        or abs(fx - fy) > 1e-9 * fx
        or abs(cx - cam.width / 2) > 1e-9
        or abs(cy - cam.height / 2) > 1e-9
    ):
        raise GenlsError("Blender's camera_angle_x needs one camera with square pixels and a centred principal point")
    images = sorted(_images(rec), key=lambda im: im.name)
    splits = {
        "train": [im for im in images if im.name not in test_names],
        "val": [im for im in images if im.name in test_names],
        "test": [im for im in images if im.name in test_names],
    }
    paths: dict[str, str] = {}
    for split, members in splits.items():
        (root / split).mkdir()
        frames = []
        for i, im in enumerate(members):
            bgr = cv2.imread(str(root / "images" / im.name), cv2.IMREAD_COLOR)
            gt = root / "gt" / f"{Path(im.name).stem}.npz"
            hit = np.isfinite(np.load(gt)["depth"]) if gt.is_file() else np.ones(bgr.shape[:2], bool)
            bgra = np.dstack([bgr, np.where(hit, 255, 0).astype(np.uint8)])
            write_png(root / split / f"r_{i}.png", bgra, bgr=True)
            frames.append(
                {
                    "file_path": f"./{split}/r_{i}",
                    "rotation": BLENDER_ROTATION,
                    "transform_matrix": c2w_opengl(_w2c(im)).tolist(),
                }
            )
            if split != "val":
                paths[im.name] = f"{split}/r_{i}.png"
        _dump(
            root / f"transforms_{split}.json",
            {"camera_angle_x": 2.0 * math.atan(cam.width / (2.0 * fx)), "frames": frames},
        )
    shutil.rmtree(root / "images")
    shutil.rmtree(root / "sparse")
    return paths
