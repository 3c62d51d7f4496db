"""Scene loading: COLMAP (text and binary), transforms.json, undistortion, resize rule, split."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from genls_cli.errors import GenlsError
from genls_cli.scenes import load_scene, target_size
from genls_cli.scenes.scene import Scene


def quat_wxyz_from_R(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to COLMAP's qw qx qy qz (written independently of pycolmap)."""
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return np.array([w, x, y, z])


def rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def write_colmap(
    root, n_images=3, model="PINHOLE", params=(50, 60, 32, 24), size=(64, 48), points=True, image_sizes=None
):
    (root / "images").mkdir(parents=True)
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True)
    (sparse / "cameras.txt").write_text(f"1 {model} {size[0]} {size[1]} {' '.join(map(str, params))}\n")
    lines = []
    poses = []
    for i in range(n_images):
        R = rot_y(10 * i)
        t = np.array([0.1 * i, -0.2, 3.0])
        poses.append((R, t))
        q = quat_wxyz_from_R(R)
        lines.append(f"{i + 1} {' '.join(f'{v:.12f}' for v in q)} {' '.join(map(str, t))} 1 img_{i:03d}.png\n\n")
        w, h = image_sizes[i] if image_sizes else size
        img = np.full((h, w, 3), (40 * i) % 256, np.uint8)
        cv2.imwrite(str(root / "images" / f"img_{i:03d}.png"), img)
    (sparse / "images.txt").write_text("".join(lines))
    (sparse / "points3D.txt").write_text("1 0.5 0.25 1.0 255 128 0 0\n2 -0.3 0.1 0.2 10 20 30 0\n" if points else "")
    return poses


def test_colmap_text_scene(tmp_path):
    poses = write_colmap(tmp_path)
    scene = load_scene(tmp_path)
    assert [c.name for c in scene.cameras] == ["img_000.png", "img_001.png", "img_002.png"]
    cam = scene.cameras[1]
    R, t = poses[1]
    np.testing.assert_allclose(cam.viewmat[:3, :3], R, atol=1e-6)
    np.testing.assert_allclose(cam.viewmat[:3, 3], t, atol=1e-6)
    np.testing.assert_allclose(cam.K, [[50, 0, 32], [0, 60, 24], [0, 0, 1]])
    assert (cam.width, cam.height) == (64, 48)
    np.testing.assert_allclose(scene.points[0], [0.5, 0.25, 1.0], atol=1e-6)
    np.testing.assert_allclose(scene.colors[0], [1.0, 128 / 255, 0.0], atol=1e-6)
    img = cam.load_image()
    assert img.shape == (48, 64, 3) and img.dtype == np.float32
    np.testing.assert_allclose(img, 40 / 255, atol=1e-6)
    np.testing.assert_allclose(cam.center, -R.T @ t, atol=1e-6)


def test_colmap_binary_scene_matches_text(tmp_path):
    import pycolmap

    write_colmap(tmp_path)
    text = load_scene(tmp_path)
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse" / "0"))
    binroot = tmp_path / "bin"
    (binroot / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(binroot / "sparse" / "0"))
    (binroot / "images").symlink_to(tmp_path / "images")
    binary = load_scene(binroot)
    assert [c.name for c in binary.cameras] == [c.name for c in text.cameras]
    for a, b in zip(text.cameras, binary.cameras):
        np.testing.assert_allclose(a.viewmat, b.viewmat, atol=1e-6)
        np.testing.assert_allclose(a.K, b.K)


def test_transforms_json_opengl_to_opencv(tmp_path):
    """A camera at z = 5 in OpenGL convention looking at the origin (down its -z axis)."""
    w, h, fx = 40, 30, 35.0
    c2w = np.eye(4)
    c2w[2, 3] = 5.0
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), np.zeros((h, w, 3), np.uint8))
    doc = {
        "fl_x": fx,
        "fl_y": fx,
        "cx": 20.0,
        "cy": 15.0,
        "w": w,
        "h": h,
        "frames": [{"file_path": "images/a.png", "transform_matrix": c2w.tolist()}],
    }
    (tmp_path / "transforms.json").write_text(json.dumps(doc))
    cam = load_scene(tmp_path).cameras[0]

    def project(p):
        pc = cam.viewmat[:3, :3] @ p + cam.viewmat[:3, 3]
        return (cam.K @ (pc / pc[2]))[:2], pc[2]

    uv, z = project(np.array([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(uv, [20, 15]) and np.testing.assert_allclose(z, 5.0)
    uv, _ = project(np.array([1.0, 0.0, 0.0]))  # world +x is image right
    np.testing.assert_allclose(uv, [20 + fx / 5, 15])
    uv, _ = project(np.array([0.0, 1.0, 0.0]))  # world +y (OpenGL up) is image up: smaller v
    np.testing.assert_allclose(uv, [20, 15 - fx / 5])


def test_blender_camera_angle_and_split(tmp_path):
    w = h = 20
    for split in ("train", "test"):
        (tmp_path / split).mkdir()
        frames = []
        for i in range(2):
            cv2.imwrite(str(tmp_path / split / f"r_{i}.png"), np.zeros((h, w, 4), np.uint8))
            c2w = np.eye(4)
            c2w[0, 3], c2w[2, 3] = i, 4.0
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": c2w.tolist()})
        doc = {"camera_angle_x": 2 * math.atan(0.5), "frames": frames}
        (tmp_path / f"transforms_{split}.json").write_text(json.dumps(doc))
    scene = load_scene(tmp_path)
    assert len(scene.cameras) == 4
    np.testing.assert_allclose(scene.cameras[0].K[0, 0], 0.5 * w / 0.5)
    train, test = scene.split(eval=True)
    assert sorted(c.name for c in test) == ["test/r_0.png", "test/r_1.png"]
    assert len(train) == 2
    assert scene.cameras[0].load_image().shape == (20, 20, 3)


def test_undistortion_moves_points_to_pinhole_positions(tmp_path):
    w, h = 120, 90
    K = np.array([[80.0, 0, 60], [0, 80.0, 45], [0, 0, 1]])
    dist = np.array([-0.35, 0.08, 0.002, -0.003])
    write_colmap(tmp_path, n_images=1, model="OPENCV", params=(80, 80, 60, 45, *dist), size=(w, h))
    scene = load_scene(tmp_path)
    cam = scene.cameras[0]
    # Draw a bright dot where a 3D point lands in the DISTORTED image (OpenCV's own projection).
    p = np.array([[0.45, -0.3, 1.0]])
    pc = (cam.viewmat[:3, :3] @ p.T).T + cam.viewmat[:3, 3]
    uv_dist, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), K, dist)
    img = np.zeros((h, w, 3), np.uint8)
    cv2.circle(img, tuple(int(round(v)) for v in uv_dist.ravel()), 2, (255, 255, 255), -1)
    cv2.imwrite(str(cam.image_path), img)
    und = cam.load_image()[:, :, 0]
    ys, xs = np.nonzero(und > 0.3)
    found = np.array([xs.mean(), ys.mean()])
    expected = (cam.K @ (pc[0] / pc[0, 2]))[:2]
    assert np.linalg.norm(found - expected) < 1.0, (found, expected)
    assert np.linalg.norm(uv_dist.ravel() - expected) > 3.0  # the distortion was not negligible


def test_resize_rule():
    assert target_size(1920, 1080) == (1920, 1080)
    assert target_size(1920, 1440) == (1440, 1080)  # LangSplat: height capped at 1080
    assert target_size(1000, 751, 2) == (500, 376)  # 3DGS -r 2 rounds
    assert target_size(1000, 750, 8) == (125, 94)
    assert target_size(1000, 750, 400) == (400, 300)  # any other value is a target width
    with pytest.raises(GenlsError, match="--resolution"):
        target_size(10, 10, 0)
    with pytest.raises(GenlsError, match="0x"):
        target_size(3, 3, 8)


def test_resolution_scales_intrinsics(tmp_path):
    write_colmap(tmp_path, n_images=1)
    cam = load_scene(tmp_path, resolution=2).cameras[0]
    assert (cam.width, cam.height) == (32, 24)
    np.testing.assert_allclose(cam.K, [[25, 0, 16], [0, 30, 12], [0, 0, 1]])
    assert cam.load_image().shape == (24, 32, 3)


def test_every_eighth_camera_is_a_test_view(tmp_path):
    write_colmap(tmp_path, n_images=17)
    train, test = load_scene(tmp_path).split(eval=True)
    assert [c.name for c in test] == ["img_000.png", "img_008.png", "img_016.png"]
    assert len(train) == 14


def test_bad_scenes(tmp_path):
    with pytest.raises(GenlsError, match="not found"):
        load_scene(tmp_path / "missing")
    with pytest.raises(GenlsError, match="not a scene"):
        load_scene(tmp_path)
    write_colmap(tmp_path / "fov", n_images=1, model="FOV", params=(50, 50, 32, 24, 0.1))
    with pytest.raises(GenlsError, match="FOV is not supported"):
        load_scene(tmp_path / "fov")
    write_colmap(tmp_path / "mixed", n_images=2, image_sizes=[(64, 48), (60, 48)])
    cam = load_scene(tmp_path / "mixed").cameras[1]
    with pytest.raises(GenlsError, match="60x48"):
        cam.load_image()
    (tmp_path / "mixed" / "images" / "img_000.png").write_bytes(b"not a png")
    with pytest.raises(GenlsError, match="corrupt"):
        load_scene(tmp_path / "mixed").cameras[0].load_image()


@pytest.mark.parametrize(
    "fl_x,c2w_value,needle",
    [
        (0.0, 5.0, "positive focal"),
        (-3.0, 5.0, "positive focal"),
        (float("nan"), 5.0, "finite"),
        (35.0, float("inf"), "NaN or inf"),
    ],
)
def test_bad_camera_values_are_named(tmp_path, fl_x, c2w_value, needle):
    """The rasterizer checks only shapes per render: a camera's values are checked where it is read."""
    c2w = np.eye(4)
    c2w[2, 3] = c2w_value
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), np.zeros((30, 40, 3), np.uint8))
    doc = {
        "fl_x": fl_x,
        "fl_y": 35.0,
        "cx": 20.0,
        "cy": 15.0,
        "w": 40,
        "h": 30,
        "frames": [{"file_path": "images/a.png", "transform_matrix": c2w.tolist()}],
    }
    (tmp_path / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(GenlsError, match=needle):
        load_scene(tmp_path)


def test_check_same_size_names_the_odd_image(tmp_path):
    write_colmap(tmp_path, n_images=2)
    scene = load_scene(tmp_path)
    scene.cameras[1].width = 10
    with pytest.raises(GenlsError, match="img_001.png"):
        Scene.check_same_size(scene)
