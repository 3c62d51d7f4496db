"""Scene formats as the real tools write them: COLMAP, nerfstudio, instant-ngp, Blender.

References are independent of the loaders: the generator's own cameras (scene.json), pycolmap's
projection through each COLMAP camera model, cv2's EXIF-aware decoder, PIL's exif_transpose,
and nerfstudio's colmap_to_json recipe for its world, written out here step by step.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import assert_one_line_error, run_genls

from genls_cli.errors import GenlsError
from genls_cli.scenes import load_scene, target_size
from genls_cli.scenes.camera import apply_orientation
from genls_cli.synth.dialects import FORMATS

# ---------------------------------------------------------------------------- helpers


def look_at_c2w_gl(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world in OpenGL camera axes (x right, y up, looking down -z), z-up world."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, np.cross(back, right), back, eye
    return m


def ring_c2w(n: int, radius: float = 3.0) -> list[np.ndarray]:
    return [
        look_at_c2w_gl([radius * math.cos(2 * math.pi * i / n), radius * math.sin(2 * math.pi * i / n), 1.0])
        for i in range(n)
    ]


from test_scenes import quat_wxyz_from_R as quat_wxyz  # noqa: E402  (rotation to COLMAP's quaternion, written independently)


def write_colmap_text(
    root: Path,
    cameras: list[tuple[str, int, int, tuple]],
    images: list[tuple[str, int]],
    poses: list[np.ndarray] | None = None,
    sparse: str = "sparse/0",
) -> None:
    """cameras.txt / images.txt / empty points3D.txt as COLMAP writes them.

    ``cameras``: (model, w, h, params) with ids 1..; ``images``: (name, camera id);
    ``poses``: world-to-camera 4x4 (OpenCV axes) per image (default: a small sideways step)."""
    model_dir = root / sparse
    model_dir.mkdir(parents=True, exist_ok=True)
    lines = [
        f"{i} {m} {w} {h} {' '.join(repr(float(p)) for p in params)}"
        for i, (m, w, h, params) in enumerate(cameras, start=1)
    ]
    (model_dir / "cameras.txt").write_text("# Camera list\n" + "\n".join(lines) + "\n")
    out = ["# Image list"]
    for i, (name, cid) in enumerate(images, start=1):
        w2c = (
            poses[i - 1]
            if poses is not None
            else np.array([[1, 0, 0, 0.1 * i], [0, 1, 0, 0], [0, 0, 1, 3.0], [0, 0, 0, 1]], np.float64)
        )
        q, t = quat_wxyz(w2c[:3, :3]), w2c[:3, 3]
        out += [f"{i} {' '.join(repr(float(v)) for v in (*q, *t))} {cid} {name}", ""]
    (model_dir / "images.txt").write_text("\n".join(out) + "\n")
    (model_dir / "points3D.txt").write_text("")


def noise_image(path: Path, w: int, h: int, seed: int = 0, channels: int = 3) -> np.ndarray:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(seed).integers(0, 256, (h, w, channels), dtype=np.uint8)
    assert cv2.imwrite(str(path), img)
    return img


def write_transforms(root: Path, doc: dict, name: str = "transforms.json") -> None:
    root.mkdir(parents=True, exist_ok=True)
    (root / name).write_text(json.dumps(doc))


class Warnings(list):
    def __call__(self, message: str) -> None:
        self.append(message)


# ---------------------------------------------------------------------------- one scene, every dialect


@pytest.fixture(scope="module")
def dialects(tmp_path_factory):
    """The tiny synthetic scene (seed 0) written in every dialect."""
    from genls_cli.synth import generate

    base = tmp_path_factory.mktemp("dialects")
    return {fmt: (base / fmt, generate(base / fmt, preset="tiny", seed=0, format=fmt)) for fmt in FORMATS}


def cameras_by_view(root: Path, manifest: dict) -> dict:
    scene = load_scene(root)
    by_file = {c.image_path.resolve(): c for c in scene.cameras}
    return {view: by_file[(root / rel).resolve()] for view, rel in manifest["image_paths"].items()}


def test_every_dialect_gives_the_generators_cameras(dialects):
    """Same view, every dialect: viewmat and K agree to 1e-6 with each other and with scene.json."""
    _, manifest = dialects["colmap"]
    truth = {v["name"]: np.array(v["viewmat"]) for v in manifest["views"]}
    K = np.array(manifest["intrinsics"]["K"])
    seen = {}
    for fmt, (root, man) in dialects.items():
        cams = cameras_by_view(root, man)
        assert set(cams) == set(truth), fmt
        for view, cam in cams.items():
            np.testing.assert_allclose(cam.viewmat, truth[view], atol=1e-6, rtol=0, err_msg=f"{fmt} {view}")
            np.testing.assert_allclose(cam.K, K, atol=1e-6, rtol=0, err_msg=f"{fmt} {view}")
            assert (cam.width, cam.height) == (manifest["width"], manifest["height"])
        seen[fmt] = cams
    # the test split is the same views everywhere (every 8th, or Blender's transforms_test.json)
    for fmt, (root, man) in dialects.items():
        train, test = load_scene(root).split(eval=True)
        names = {c.image_path.resolve() for c in test}
        assert names == {(root / man["image_paths"][v]).resolve() for v in manifest["test_views"]}, fmt
    # the RGB dialects hold the very same pixels; Blender's RGBA composites back to them where opaque
    img = {fmt: seen[fmt]["frame_00002.png"].load_image() for fmt in FORMATS}
    for fmt in ("colmap-text", "nerfstudio", "instant-ngp"):
        np.testing.assert_array_equal(img[fmt], img["colmap"])
    opaque = np.isfinite(np.load(dialects["colmap"][0] / "gt" / "frame_00002.npz")["depth"])
    np.testing.assert_array_equal(img["blender"][opaque], img["colmap"][opaque])
    assert (img["blender"][~opaque] == 0).all()  # composited on the default black background


def test_dialect_files_follow_each_tool(dialects):
    manifest = dialects["colmap"][1]
    view = manifest["views"][3]
    w2c = np.array(view["viewmat"])
    # colmap_to_json's recipe: inv(w2c), flip camera y/z, swap world rows y/z, negate the new z row
    c2w = np.linalg.inv(w2c)
    c2w[0:3, 1:3] *= -1
    c2w_colmap_world = c2w.copy()
    c2w = c2w[[0, 2, 1, 3], :]
    c2w[2, :] *= -1

    root = dialects["nerfstudio"][0]
    doc = json.loads((root / "transforms.json").read_text())
    frame = next(f for f in doc["frames"] if f["file_path"] == f"images/{view['name']}")
    np.testing.assert_allclose(frame["transform_matrix"], c2w, atol=1e-9)
    assert {"w", "h", "fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2", "camera_model", "colmap_im_id"} <= set(frame)
    assert frame["camera_model"] == "OPENCV"
    assert doc["applied_transform"] == [[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0]]
    assert doc["ply_file_path"] == "sparse_pc.ply" and (root / "colmap" / "sparse" / "0").is_dir()
    assert not (root / "sparse").exists()
    ply = (root / "sparse_pc.ply").read_text().splitlines()
    assert ply[:3] == ["ply", "format ascii 1.0", f"element vertex {manifest['num_points']}"]
    # nerfstudio's points come back in the COLMAP world, to the PLY's 6 decimals
    np.testing.assert_allclose(load_scene(root).points, load_scene(dialects["colmap"][0]).points, atol=1e-6)

    root = dialects["instant-ngp"][0]
    doc = json.loads((root / "transforms.json").read_text())
    for key in (
        "camera_angle_x",
        "camera_angle_y",
        "fl_x",
        "fl_y",
        "k1",
        "k2",
        "k3",
        "k4",
        "p1",
        "p2",
        "is_fisheye",
        "cx",
        "cy",
        "w",
        "h",
        "aabb_scale",
    ):
        assert key in doc, key
    frame = next(f for f in doc["frames"] if f["file_path"] == f"./images/{view['name']}")
    assert frame["sharpness"] > 0
    np.testing.assert_allclose(frame["transform_matrix"], c2w_colmap_world, atol=1e-9)
    assert load_scene(root).info["aabb_scale"] == doc["aabb_scale"]
    assert len(load_scene(root).points) == 0

    root = dialects["blender"][0]
    for split in ("train", "val", "test"):
        doc = json.loads((root / f"transforms_{split}.json").read_text())
        assert set(doc) == {"camera_angle_x", "frames"}
        for f in doc["frames"]:
            assert f["file_path"].startswith(f"./{split}/r_") and Path(f["file_path"]).suffix == ""
            assert cv2.imread(str(root / (f["file_path"] + ".png")), cv2.IMREAD_UNCHANGED).shape[2] == 4
    assert not (root / "images").exists() and not (root / "sparse").exists()


@pytest.mark.slow
def test_short_fit_gives_the_same_psnr_in_every_dialect_with_points(dialects, one_torch_thread):
    from genls_cli.fitting.rgb import RGBConfig, RGBTrainer, train

    psnr = {}
    for fmt in ("colmap", "colmap-text", "nerfstudio"):
        cfg = RGBConfig(iterations=200, sh_degree=1, densify_from=100, densify_until=150, densify_interval=50)
        trainer = RGBTrainer(load_scene(dialects[fmt][0]), cfg, eval=True)
        train(trainer, 200)
        psnr[fmt] = trainer.evaluate()["psnr"]
    assert psnr["colmap"] > 15.0, psnr
    for fmt in ("colmap-text", "nerfstudio"):
        assert abs(psnr[fmt] - psnr["colmap"]) <= 0.3, psnr


def test_synth_format_cli(tmp_path):
    proc = run_genls("synth", tmp_path / "b", "--format", "blender", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["format"] == "blender"
    assert (tmp_path / "b" / "transforms_train.json").is_file()
    assert_one_line_error(run_genls("synth", tmp_path / "x", "--format", "ply"), "--format ply", "blender")
    assert not (tmp_path / "x").exists()


# ---------------------------------------------------------------------------- transforms.json


def test_missing_frames_are_skipped_with_one_warning(tmp_path):
    c2ws = ring_c2w(6)
    names = [f"{i:04d}.jpg" for i in range(1, 7)]
    for i, n in enumerate(names):
        if i not in (1, 3, 4, 5):
            noise_image(tmp_path / "images" / n, 16, 12, i)
    noise_image(tmp_path / "images" / names[5], 16, 12, 5)
    frames = [{"file_path": f"images/{n}", "transform_matrix": c.tolist()} for n, c in zip(names, c2ws)]
    write_transforms(tmp_path, {"fl_x": 20.0, "w": 16, "h": 12, "frames": frames})
    warn = Warnings()
    scene = load_scene(tmp_path, warn=warn)
    assert [c.name for c in scene.cameras] == ["images/0001.jpg", "images/0003.jpg", "images/0006.jpg"]
    assert warn == [
        f"{tmp_path / 'transforms.json'}: 3 of 6 frames have no image file and are skipped "
        "(images/0002.jpg, images/0004.jpg, images/0005.jpg)"
    ]
    assert scene.info["frames_missing"] == 3 and scene.info["frames_listed"] == 6
    for n in ("0001.jpg", "0003.jpg", "0006.jpg"):
        (tmp_path / "images" / n).unlink()
    with pytest.raises(GenlsError, match="none of its 6 frames has an image file"):
        load_scene(tmp_path, warn=warn)


def test_more_than_three_missing_names_end_with_dots(tmp_path):
    frames = [{"file_path": f"images/{i}.png", "transform_matrix": c.tolist()} for i, c in enumerate(ring_c2w(6))]
    noise_image(tmp_path / "images" / "0.png", 8, 8)
    write_transforms(tmp_path, {"fl_x": 8.0, "w": 8, "h": 8, "frames": frames})
    warn = Warnings()
    load_scene(tmp_path, warn=warn)
    assert len(warn) == 1 and warn[0].endswith("(images/1.png, images/2.png, images/3.png, ...)")


def test_extensionless_and_backslash_paths(tmp_path):
    c2w = ring_c2w(2)
    noise_image(tmp_path / "train" / "r_0.png", 10, 10)
    noise_image(tmp_path / "sub" / "dir" / "b.jpg", 10, 10, 1)
    frames = [
        {"file_path": "./train/r_0", "transform_matrix": c2w[0].tolist()},
        {"file_path": "sub\\dir\\b.jpg", "transform_matrix": c2w[1].tolist()},
    ]
    write_transforms(tmp_path, {"camera_angle_x": 1.0, "frames": frames})
    scene = load_scene(tmp_path)
    assert [c.name for c in scene.cameras] == ["sub/dir/b.jpg", "train/r_0.png"]


def test_camera_angle_x_only_takes_the_size_from_the_image(tmp_path):
    noise_image(tmp_path / "a.png", 30, 20)
    write_transforms(
        tmp_path,
        {"camera_angle_x": 2 * math.atan(0.75), "frames": [{"file_path": "a", "transform_matrix": np.eye(4).tolist()}]},
    )
    cam = load_scene(tmp_path).cameras[0]
    assert (cam.width, cam.height) == (30, 20)
    np.testing.assert_allclose(cam.K, [[20, 0, 15], [0, 20, 10], [0, 0, 1]])  # fx = 15 / 0.75, fy = fx


def test_per_frame_intrinsics_override_the_global_ones(tmp_path):
    c2w = ring_c2w(2)
    noise_image(tmp_path / "images" / "a.png", 40, 30)
    noise_image(tmp_path / "images" / "b.png", 20, 16)
    frames = [
        {"file_path": "images/a.png", "transform_matrix": c2w[0].tolist()},
        {
            "file_path": "images/b.png",
            "transform_matrix": c2w[1].tolist(),
            "w": 20,
            "h": 16,
            "fl_x": 11.0,
            "fl_y": 12.0,
            "cx": 9.5,
            "cy": 8.5,
        },
    ]
    write_transforms(
        tmp_path,
        {"w": 40, "h": 30, "fl_x": 30.0, "fl_y": 31.0, "cx": 20, "cy": 15, "camera_model": "OPENCV", "frames": frames},
    )
    a, b = load_scene(tmp_path).cameras
    np.testing.assert_allclose(a.K, [[30, 0, 20], [0, 31, 15], [0, 0, 1]])
    np.testing.assert_allclose(b.K, [[11, 0, 9.5], [0, 12, 8.5], [0, 0, 1]])
    assert (b.width, b.height) == (20, 16)


def test_instant_ngp_distortion_matches_colmap_opencv(tmp_path):
    """Global k1 k2 p1 p2 in transforms.json: the same camera and pixels as COLMAP's OPENCV model."""
    w, h = 48, 36
    params = (40.0, 41.0, 24.5, 17.0, -0.2, 0.05, 0.003, -0.002)
    w2c = np.linalg.inv(ring_c2w(1)[0] @ np.diag([1.0, -1, -1, 1]))
    colmap = tmp_path / "colmap"
    noise_image(colmap / "images" / "a.png", w, h)
    write_colmap_text(colmap, [("OPENCV", w, h, params)], [("a.png", 1)], [w2c])
    ngp = tmp_path / "ngp"
    noise_image(ngp / "images" / "a.png", w, h)
    fx, fy, cx, cy, k1, k2, p1, p2 = params
    write_transforms(
        ngp,
        {
            "fl_x": fx,
            "fl_y": fy,
            "cx": cx,
            "cy": cy,
            "w": float(w),
            "h": float(h),
            "k1": k1,
            "k2": k2,
            "k3": 0,
            "k4": 0,
            "p1": p1,
            "p2": p2,
            "is_fisheye": False,
            "aabb_scale": 16,
            "frames": [{"file_path": "./images/a.png", "sharpness": 30.0, "transform_matrix": ring_c2w(1)[0].tolist()}],
        },
    )
    a, b = load_scene(colmap).cameras[0], load_scene(ngp).cameras[0]
    np.testing.assert_allclose(b.viewmat, a.viewmat, atol=1e-9)
    np.testing.assert_allclose(b.K, a.K, atol=1e-9)
    np.testing.assert_array_equal(b.load_image(), a.load_image())
    assert not np.allclose(a.K, a.source_K)  # undistortion changed the intrinsics


def dot_test(cam, project, pc, w, h):
    """Draw a dot where ``project`` puts a point (camera coordinates) in the distorted image; after
    load_image it must sit where the undistorted pinhole K puts it."""
    pc = np.asarray(pc, np.float64)
    uv = project(pc)
    img = np.zeros((h, w, 3), np.uint8)
    cv2.circle(img, tuple(int(round(v)) for v in uv), 2, (255, 255, 255), -1)
    cv2.imwrite(str(cam.image_path), img)
    und = cam.load_image()[:, :, 0]
    ys, xs = np.nonzero(und > 0.3)
    found = np.array([xs.mean(), ys.mean()])
    expected = (cam.K @ (pc / pc[2]))[:2]
    return found, expected, uv


MODELS = {
    "SIMPLE_PINHOLE": (70.0, 60.0, 45.0),
    "PINHOLE": (70.0, 72.0, 60.0, 45.0),
    "SIMPLE_RADIAL": (70.0, 60.0, 45.0, -0.25),
    "RADIAL": (70.0, 60.0, 45.0, -0.25, 0.06),
    "OPENCV": (70.0, 72.0, 60.0, 45.0, -0.25, 0.06, 0.003, -0.002),
    "OPENCV_FISHEYE": (70.0, 72.0, 60.0, 45.0, 0.05, -0.02, 0.004, -0.001),
}


def test_multi_camera_colmap_every_model_undistorts_as_colmap_projects(tmp_path):
    """One model, six cameras of six models, images in subfolders: each image is undistorted so a
    point that COLMAP (pycolmap's img_from_cam) projects into it lands at its pinhole projection."""
    import pycolmap

    w, h = 120, 90
    cams = [(m, w, h, p) for m, p in MODELS.items()]
    images = [(f"cam{k}/img.png", k + 1) for k in range(len(cams))]
    for name, _ in images:
        noise_image(tmp_path / "images" / name, w, h)
    write_colmap_text(tmp_path, cams, images)
    scene = load_scene(tmp_path)
    assert scene.info["cameras"] == 6 and len(scene.cameras) == 6
    for (model, _, _, params), (name, _) in zip(cams, images):
        cam = scene.camera(name)
        ref = pycolmap.Camera(model=model, width=w, height=h, params=list(params))
        found, expected, uv = dot_test(cam, lambda pc, ref=ref: ref.img_from_cam(pc[None])[0], [1.35, -0.9, 3.0], w, h)
        assert np.linalg.norm(found - expected) < 0.75, (model, found, expected)
        if model not in ("SIMPLE_PINHOLE", "PINHOLE"):  # the distortion was not negligible
            assert np.linalg.norm(uv - (cam.source_K @ [0.45, -0.3, 1.0])[:2]) > 2.0, model
        assert cam.fisheye == (model == "OPENCV_FISHEYE")


def test_nerfstudio_fisheye_and_instant_ngp_is_fisheye(tmp_path):
    """transforms.json OPENCV_FISHEYE (k1..k4) is undistorted as cv2.fisheye projects; instant-ngp's
    is_fisheye flag means the same lens."""
    w, h = 120, 90
    fx, fy, cx, cy, *k = MODELS["OPENCV_FISHEYE"]
    c2w = ring_c2w(1)[0]
    lens = {"fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": w, "h": h, "k1": k[0], "k2": k[1], "k3": k[2], "k4": k[3]}
    noise_image(tmp_path / "ns" / "images" / "a.png", w, h)
    write_transforms(
        tmp_path / "ns",
        {
            "frames": [
                {
                    "file_path": "images/a.png",
                    "transform_matrix": c2w.tolist(),
                    "camera_model": "OPENCV_FISHEYE",
                    **lens,
                }
            ]
        },
    )
    cam = load_scene(tmp_path / "ns").cameras[0]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])

    def project(pc):
        uv, _ = cv2.fisheye.projectPoints(pc.reshape(1, 1, 3), np.zeros(3), np.zeros(3), K, np.array(k))
        return uv.ravel()

    found, expected, uv = dot_test(cam, project, [0.9, -0.6, 1.0], w, h)
    assert np.linalg.norm(found - expected) < 0.75, (found, expected)
    assert np.linalg.norm(uv - (K @ [0.9, -0.6, 1.0])[:2]) > 2.0
    noise_image(tmp_path / "ngp" / "images" / "a.png", w, h)
    write_transforms(
        tmp_path / "ngp",
        {
            **lens,
            "is_fisheye": True,
            "p1": 0.0,
            "p2": 0.0,
            "frames": [{"file_path": "images/a.png", "transform_matrix": c2w.tolist()}],
        },
    )
    other = load_scene(tmp_path / "ngp").cameras[0]
    assert other.fisheye
    np.testing.assert_allclose(other.K, cam.K)


def test_unsupported_lens_keys_are_clean_errors(tmp_path):
    noise_image(tmp_path / "a.png", 8, 8)
    frame = {"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}
    write_transforms(tmp_path, {"fl_x": 8.0, "k4": 0.1, "frames": [frame]})
    with pytest.raises(GenlsError, match="k4 0.1 is only supported with camera_model OPENCV_FISHEYE"):
        load_scene(tmp_path)
    write_transforms(tmp_path, {"fl_x": 8.0, "camera_model": "EQUIRECTANGULAR", "frames": [frame]})
    with pytest.raises(GenlsError, match="camera_model EQUIRECTANGULAR is not supported"):
        load_scene(tmp_path)


def test_rgba_is_composited_on_the_background(tmp_path):
    img = np.zeros((4, 5, 4), np.uint8)
    img[1, 2] = (0, 100, 200, 128)  # BGRA: red 200, green 100, blue 0, alpha 128
    (tmp_path / "train").mkdir()
    cv2.imwrite(str(tmp_path / "train" / "r_0.png"), img)
    write_transforms(
        tmp_path,
        {"camera_angle_x": 1.0, "frames": [{"file_path": "./train/r_0", "transform_matrix": np.eye(4).tolist()}]},
        "transforms_train.json",
    )
    a = 128 / 255
    white = load_scene(tmp_path, background=(1.0, 1.0, 1.0)).cameras[0].load_image()
    np.testing.assert_allclose(white[1, 2], [200 / 255 * a + 1 - a, 100 / 255 * a + 1 - a, 1 - a], atol=1e-6)
    np.testing.assert_allclose(white[0, 0], [1, 1, 1])
    grey = load_scene(tmp_path, background=(0.5, 0.25, 0.0)).cameras[0].load_image()
    np.testing.assert_allclose(
        grey[1, 2], [200 / 255 * a + 0.5 * (1 - a), 100 / 255 * a + 0.25 * (1 - a), 0], atol=1e-6
    )


@pytest.mark.slow
def test_fit_rgb_background_reaches_rgba_images(tmp_path):
    """fit-rgb --background 1,1,1 on fully transparent RGBA images fits exactly as on opaque white
    ones (a nerfstudio scene with sparse points, one frame's image missing: one warning line)."""
    c2ws = ring_c2w(4)
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (60, 3))
    ply = [
        "ply",
        "format ascii 1.0",
        "element vertex 60",
        "property float x",
        "property float y",
        "property float z",
        "property uint8 red",
        "property uint8 green",
        "property uint8 blue",
        "end_header",
    ]
    ply += [f"{x:8f} {y:8f} {z:8f} 128 128 128" for x, y, z in pts]
    for kind, pixel in (("rgba", (0, 0, 0, 0)), ("white", (255, 255, 255, 255))):
        root = tmp_path / kind
        (root / "images").mkdir(parents=True)
        frames = []
        for i, c in enumerate(c2ws):
            if i != 2:
                cv2.imwrite(str(root / "images" / f"{i}.png"), np.full((12, 16, 4), pixel, np.uint8))
            frames.append({"file_path": f"images/{i}.png", "transform_matrix": c.tolist()})
        (root / "sparse_pc.ply").write_text("\n".join(ply) + "\n")
        write_transforms(
            root,
            {
                "w": 16,
                "h": 12,
                "fl_x": 14.0,
                "fl_y": 14.0,
                "cx": 8.0,
                "cy": 6.0,
                "camera_model": "OPENCV",
                "ply_file_path": "sparse_pc.ply",
                "frames": frames,
            },
        )
    out = {}
    for kind in ("rgba", "white"):
        proc = run_genls(
            "fit-rgb",
            tmp_path / kind,
            "-o",
            tmp_path / f"{kind}.ply",
            "--iterations",
            "3",
            "--background",
            "1,1,1",
            "--sh-degree",
            "0",
            "--json",
            env={"OMP_NUM_THREADS": "1"},
        )
        assert proc.returncode == 0, proc.stderr
        warnings = [line for line in proc.stderr.splitlines() if "warning" in line.lower()]
        assert len(warnings) == 1 and "1 of 4 frames have no image file and are skipped (images/2.png)" in warnings[0]
        result = json.loads(proc.stdout)
        assert result["iterations"] == 3 and result["gaussians"] == 60
        out[kind] = result["train_psnr"]
    assert out["rgba"] == out["white"], out  # on black the transparent images would be black: other PSNRs


def test_exif_orientations_match_pil():
    from PIL import Image, ImageOps

    base = np.arange(3 * 5 * 3, dtype=np.uint8).reshape(3, 5, 3)
    for o in range(1, 9):
        im = Image.fromarray(base)
        exif = im.getexif()
        exif[0x0112] = o
        im.info["exif"] = exif.tobytes()
        ref = np.asarray(ImageOps.exif_transpose(im))
        np.testing.assert_array_equal(apply_orientation(base, o), ref, err_msg=f"orientation {o}")


def exif_jpeg(path: Path, w: int, h: int, orientation: int) -> None:
    from PIL import Image

    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2] = (255, 0, 0)  # left half red, right half blue: rotation is visible
    img[:, w // 2 :] = (0, 0, 255)
    img[0, 0] = (0, 255, 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    im = Image.fromarray(img)
    exif = im.getexif()
    exif[0x0112] = orientation
    im.save(path, quality=95, exif=exif.tobytes())


def test_exif_rotated_jpeg_is_upright_in_transforms_and_stored_in_colmap(tmp_path):
    """A phone JPEG stored 32x20 with orientation 6 (upright 20x32): transforms.json describes the
    upright image (as ns-process-data's ffmpeg writes it); COLMAP ignores EXIF orientation."""
    path = tmp_path / "t" / "images" / "a.jpg"
    exif_jpeg(path, 32, 20, 6)
    upright = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) / 255.0
    stored = (
        cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION), cv2.COLOR_BGR2RGB) / 255.0
    )
    assert upright.shape == (32, 20, 3) and stored.shape == (20, 32, 3)
    write_transforms(
        tmp_path / "t",
        {"camera_angle_x": 1.0, "frames": [{"file_path": "images/a.jpg", "transform_matrix": np.eye(4).tolist()}]},
    )
    cam = load_scene(tmp_path / "t").cameras[0]
    assert (cam.width, cam.height) == (20, 32)  # no w/h in the json: the upright size
    np.testing.assert_allclose(cam.load_image(), upright, atol=1e-6)
    # w/h of the stored grid (a tool that ignored the tag): the stored pixels
    write_transforms(
        tmp_path / "t",
        {
            "fl_x": 20.0,
            "w": 32,
            "h": 20,
            "frames": [{"file_path": "images/a.jpg", "transform_matrix": np.eye(4).tolist()}],
        },
    )
    np.testing.assert_allclose(load_scene(tmp_path / "t").cameras[0].load_image(), stored, atol=1e-6)
    # COLMAP: its camera is the stored size, and with a 180-degree tag (same size) it stays stored
    col = tmp_path / "c"
    exif_jpeg(col / "images" / "a.jpg", 32, 20, 3)
    write_colmap_text(col, [("PINHOLE", 32, 20, (20, 20, 16, 10))], [("a.jpg", 1)])
    raw = cv2.imread(str(col / "images" / "a.jpg"), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    np.testing.assert_allclose(
        load_scene(col).cameras[0].load_image(), cv2.cvtColor(raw, cv2.COLOR_BGR2RGB) / 255.0, atol=1e-6
    )


def test_nan_pose_bad_aabb_and_bad_numbers_are_clean_errors(tmp_path):
    noise_image(tmp_path / "a.png", 8, 8)
    good = np.eye(4).tolist()
    bad = np.eye(4)
    bad[1, 3] = np.nan
    frames = [{"file_path": "a.png", "transform_matrix": good}, {"file_path": "a.png", "transform_matrix": None}]
    frames[1]["transform_matrix"] = [[float(v) for v in row] for row in bad]
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 8.0, "frames": frames}))  # writes NaN
    with pytest.raises(
        GenlsError,
        match=r"transforms.json: frame 1 \(a.png\): transform_matrix holds values "
        r"that are not finite",
    ):
        load_scene(tmp_path)
    for matrix, needle in (
        ([[1, 0, 0], [0, 1, 0]], "must be a 4x4"),
        (np.diag([2.0, 1, 1, 1]).tolist(), "not a rigid"),
        ([["a"] * 4] * 4, "not a matrix of numbers"),
    ):
        write_transforms(tmp_path, {"fl_x": 8.0, "frames": [{"file_path": "a.png", "transform_matrix": matrix}]})
        with pytest.raises(GenlsError, match=needle):
            load_scene(tmp_path)
    for aabb in ([[0, 0, 0]], [[0, 0, 0], [1, 1, "x"]], [[0, 0, 0], [1, 1, float("inf")]], 5):
        write_transforms(
            tmp_path, {"fl_x": 8.0, "aabb": aabb, "frames": [{"file_path": "a.png", "transform_matrix": good}]}
        )
        with pytest.raises(GenlsError, match="aabb must be"):
            load_scene(tmp_path)
    write_transforms(
        tmp_path,
        {"fl_x": 8.0, "aabb": [[-1, -2, -3], [1, 2, 3]], "frames": [{"file_path": "a.png", "transform_matrix": good}]},
    )
    lo, hi = load_scene(tmp_path).bounds
    np.testing.assert_array_equal(lo, [-1, -2, -3]) and np.testing.assert_array_equal(hi, [1, 2, 3])
    write_transforms(tmp_path, {"fl_x": "wide", "frames": [{"file_path": "a.png", "transform_matrix": good}]})
    with pytest.raises(GenlsError, match="fl_x 'wide' is not a number"):
        load_scene(tmp_path)


def test_nan_pose_reaches_the_cli_as_one_line(tmp_path):
    noise_image(tmp_path / "a.png", 8, 8)
    (tmp_path / "transforms.json").write_text(
        '{"fl_x": 8, "frames": [{"file_path": "a.png", "transform_matrix": '
        "[[1,0,0,NaN],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}"
    )
    proc = run_genls("fit-rgb", tmp_path, "-o", tmp_path / "o.ply", "--iterations", "1")
    assert_one_line_error(proc, "transforms.json: frame 0 (a.png): transform_matrix", "not finite")
    assert not (tmp_path / "o.ply").exists()


def test_huge_resolution_is_refused_before_allocating(tmp_path):
    assert target_size(100, 50, 400) == (400, 200)  # 4x is the most
    with pytest.raises(GenlsError, match="at most 4x"):
        target_size(100, 50, 401)
    with pytest.raises(GenlsError, match="16384 px"):
        target_size(5000, 100, 16385)
    noise_image(tmp_path / "images" / "a.png", 16, 12)
    write_colmap_text(tmp_path, [("PINHOLE", 16, 12, (16, 16, 8, 6))], [("a.png", 1)])
    from conftest import MEMORY_LIMIT

    proc = run_genls("fit-rgb", tmp_path, "-o", tmp_path / "o.ply", "-r", "1000000", memory_limit=MEMORY_LIMIT)
    assert_one_line_error(proc, "--resolution 1000000", "16x12")


# ---------------------------------------------------------------------------- COLMAP


def test_colmap_missing_and_unlisted_images_and_plain_sparse_folder(tmp_path):
    names = ["a/1.png", "a/2.png", "b/3.png", "b/4.png"]
    for n in names[:3]:
        noise_image(tmp_path / "images" / n, 8, 6)
    noise_image(tmp_path / "images" / "extra.png", 8, 6)
    noise_image(tmp_path / "images" / "c" / "extra2.jpg", 8, 6)
    write_colmap_text(tmp_path, [("PINHOLE", 8, 6, (8, 8, 4, 3))], [(n, 1) for n in names], sparse="sparse")
    warn = Warnings()
    scene = load_scene(tmp_path, warn=warn)
    assert [c.name for c in scene.cameras] == names[:3]
    assert warn == [
        f"{tmp_path / 'sparse'}: 1 of the 4 images of the model are not in {tmp_path / 'images'} "
        "and are skipped (b/4.png); 2 image files in images/ are not in the model and are ignored "
        "(c/extra2.jpg, extra.png)"
    ]
    assert scene.info["images_not_in_model"] == 2 and scene.info["images_missing"] == 1
    (tmp_path / "images" / "b" / "4.png").write_bytes((tmp_path / "images" / "b" / "3.png").read_bytes())
    warn.clear()
    assert len(load_scene(tmp_path, warn=warn).cameras) == 4
    # every model image is there: the two the model does not list still get their line
    assert warn == [
        f"{tmp_path / 'sparse'}: the model lists 4 images, {tmp_path / 'images'} holds 6: 2 image files in "
        "images/ are not in the model and are ignored (c/extra2.jpg, extra.png)"
    ]
    assert load_scene(tmp_path).info["images_not_in_model"] == 2
    for extra in ("extra.png", "c/extra2.jpg"):
        (tmp_path / "images" / extra).unlink()
    warn.clear()
    assert len(load_scene(tmp_path, warn=warn).cameras) == 4 and warn == []


def test_images_n_folder_is_used_for_matching_resolution(tmp_path):
    """Mip-NeRF 360: -r 4 reads images_4/ (a 4946x3286-like size rounded down) as it is."""
    w, h = 99, 66  # images_4 holds 25x16 (99/4 = 24.75, 66/4 = 16.5): COLMAP-style rounding
    noise_image(tmp_path / "images" / "a.png", w, h, 0)
    small = noise_image(tmp_path / "images_4" / "a.png", 25, 16, 1)
    write_colmap_text(tmp_path, [("PINHOLE", w, h, (90.0, 91.0, 49.5, 33.0))], [("a.png", 1)])
    cam = load_scene(tmp_path, resolution=4).cameras[0]
    assert cam.image_path == tmp_path / "images_4" / "a.png"
    assert (cam.width, cam.height) == (25, 16)
    np.testing.assert_allclose(cam.K, [[90 * 25 / 99, 0, 49.5 * 25 / 99], [0, 91 * 16 / 66, 33 * 16 / 66], [0, 0, 1]])
    np.testing.assert_allclose(cam.load_image(), cv2.cvtColor(small, cv2.COLOR_BGR2RGB) / 255.0, atol=1e-6)
    full = load_scene(tmp_path, resolution=2).cameras[0]  # no images_2: resized from images/
    assert full.image_path == tmp_path / "images" / "a.png" and (full.width, full.height) == (50, 33)
    noise_image(tmp_path / "images_4" / "a.png", 40, 16)
    with pytest.raises(GenlsError, match="images_4 should hold"):
        load_scene(tmp_path, resolution=4)


def test_fox_like_scene_fits_with_one_warning(tmp_path, capsys, one_torch_thread):
    """instant-ngp's fox: 67 frames listed, 50 portrait JPEGs present, OpenCV distortion, no points.

    Loading warns once on stderr, then fit-rgb's trainer fits from random points (fewer than
    fit-rgb's 100000, whose neighbour search alone takes minutes on a test machine)."""
    from genls_cli.fitting.rgb import RGBConfig, RGBTrainer, train

    w, h = 12, 20
    frames = []
    for i, c2w in enumerate(ring_c2w(67), start=1):
        frames.append({"file_path": f"images/{i:04d}.jpg", "sharpness": 100.0, "transform_matrix": c2w.tolist()})
        if i <= 50:
            noise_image(tmp_path / "images" / f"{i:04d}.jpg", w, h, i)
    write_transforms(
        tmp_path,
        {
            "camera_angle_x": 0.7,
            "camera_angle_y": 1.1,
            "fl_x": 16.0,
            "fl_y": 16.0,
            "k1": 0.05,
            "k2": -0.01,
            "k3": 0,
            "k4": 0,
            "p1": 0.001,
            "p2": -0.001,
            "is_fisheye": False,
            "cx": 6.1,
            "cy": 9.9,
            "w": float(w),
            "h": float(h),
            "aabb_scale": 4,
            "frames": frames,
        },
    )
    scene = load_scene(tmp_path)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("genls: warning: ")
    assert (
        "17 of 67 frames have no image file and are skipped (images/0051.jpg, images/0052.jpg, "
        "images/0053.jpg, ...)" in lines[0]
    )
    assert len(scene.cameras) == 50 and scene.cameras[0].distortion is not None
    assert (scene.cameras[0].width, scene.cameras[0].height) == (w, h)
    trainer = RGBTrainer(scene, RGBConfig(iterations=2, sh_degree=0, max_points=500), eval=True)
    train(trainer, 2)
    assert trainer.iteration == 2 and math.isfinite(trainer.evaluate()["psnr"])
    assert capsys.readouterr().err.count("warning") == 0
