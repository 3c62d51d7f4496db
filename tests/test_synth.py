"""genls synth: the analytic ray caster, the files it writes, planted features and the CLI.

Geometry is checked against closed forms written here (the projected conic of a sphere, convex
hulls of projected corners and cap circles, the on-axis distance), and the written scene against
the loaders (pycolmap, load_scene, the label readers), never against the generator's own output.
"""

from __future__ import annotations

import json
import math
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import ROOT, assert_one_line_error, run_genls

from genls_cli.errors import GenlsError
from genls_cli.formats.features import FEATURE_LEVELS, feature_path, read_features
from genls_cli.formats.labels import read_3dovs, read_lerf_labels
from genls_cli.scenes import load_scene
from genls_cli.synth import PRESETS, generate
from genls_cli.synth.cameras import look_at, rotation_to_quaternion
from genls_cli.synth.catalog import build_scene
from genls_cli.synth.planted import plant_features
from genls_cli.synth.primitives import Box, Frustum, Ground, Sphere
from genls_cli.synth.raycast import Part, SceneObject, SynthScene, View
from genls_cli.synth.textures import Texture

# ---------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, dict, float]:
    out = tmp_path_factory.mktemp("synth") / "tiny"
    start = time.perf_counter()
    manifest = generate(out, preset="tiny", seed=0)
    return out, manifest, time.perf_counter() - start


def load_gt(root: Path, stem: str) -> tuple[np.ndarray, np.ndarray]:
    with np.load(root / "gt" / f"{stem}.npz") as z:
        return z["ids"], z["depth"]


def flat_texture() -> Texture:
    return Texture("plain", (0.5, 0.5, 0.5), (0.5, 0.5, 0.5), amount=0.0)


def single(name: str, shape) -> SceneObject:
    return SceneObject(name, [Part(name, [(shape, flat_texture())])])


def pitched_viewmat(eye, pitch: float) -> np.ndarray:
    """Camera at ``eye`` looking along +y, tilted down by ``pitch`` (written out by hand)."""
    c, s = math.cos(pitch), math.sin(pitch)
    R = np.array(
        [
            [1.0, 0.0, 0.0],  # x right
            [0.0, -s, -c],  # y down
            [0.0, c, -s],
        ]
    )  # z forward
    vm = np.eye(4)
    vm[:3, :3] = R
    vm[:3, 3] = -R @ np.asarray(eye, float)
    return vm


def pixel_rays_cam(K: np.ndarray, w: int, h: int) -> np.ndarray:
    """(H, W, 3) camera-space directions K^-1 (j+.5, i+.5, 1) of the pixel centres."""
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    uv1 = np.stack([jj, ii, np.ones_like(jj)], -1)
    return uv1 @ np.linalg.inv(K).T


def project(K: np.ndarray, viewmat: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and z-depth (N,) of world points."""
    Xc = X @ viewmat[:3, :3].T + viewmat[:3, 3]
    uv = Xc @ K.T
    return uv[:, :2] / uv[:, 2:3], Xc[:, 2]


# ---------------------------------------------------------------------------- ray caster geometry


def test_sphere_silhouette_is_the_projected_conic_and_depth_is_exact():
    w, h = 41, 31
    K = np.array([[40.0, 0, w / 2], [0, 40.0, h / 2], [0, 0, 1]])
    eye = np.array([0.0, -4.0, 0.0])
    vm = pitched_viewmat(eye, 0.0)
    on_axis = Sphere((0.0, 0.0, 0.0), 0.5)  # straight ahead at distance 4
    off_axis = Sphere((1.6, 2.0, 0.9), 0.4)  # up-right and farther: an ellipse
    scene = SynthScene([single("a", on_axis), single("b", off_axis)])
    r = scene.render(View("v", vm, K, w, h), samples=1)

    # the centre pixel (15, 20) looks down the optical axis: depth = distance - radius
    assert r.depth[15, 20] == pytest.approx(4.0 - 0.5, abs=1e-6)  # depth is stored as float32

    x = pixel_rays_cam(K, w, h)
    for m_id, sph in enumerate((on_axis, off_axis)):
        c = vm[:3, :3] @ sph.center + vm[:3, 3]
        # x^T (c c^T - (|c|^2 - r^2) I) x >= 0: the cone of rays tangent to the sphere
        q = (x @ c) ** 2 - (x * x).sum(-1) * (c @ c - sph.radius**2)
        inside = (q > 0) & (x @ c > 0)
        decided = np.abs(q) > 1e-9
        hit = r.ids[1] == m_id
        assert inside.sum() > 20
        assert np.array_equal(hit[decided], inside[decided])
        # hit points lie on the sphere
        pts = eye + (r.depth[hit][:, None] * x[hit]) @ vm[:3, :3]
        assert np.allclose(np.linalg.norm(pts - sph.center, axis=1), sph.radius, rtol=0, atol=2e-6)
        # Lambertian shading of a grey 0.5 albedo with the outward normal (p - c) / r
        n = (pts - sph.center) / sph.radius
        light = scene.lighting
        expect = 0.5 * (light.ambient + light.diffuse * np.maximum(n @ light.direction, 0.0))
        assert np.allclose(r.centre_rgb[hit], expect[:, None], rtol=0, atol=1e-5)
    assert np.isinf(r.depth[r.ids[1] < 0]).all()


def _hull_check(r_hit: np.ndarray, hull_pts: np.ndarray, tol: float = 0.01) -> None:
    hull = cv2.convexHull(hull_pts.astype(np.float32).reshape(-1, 1, 2))
    h, w = r_hit.shape
    inside = np.zeros((h, w), bool)
    decided = np.zeros((h, w), bool)
    for i in range(h):
        for j in range(w):
            dist = cv2.pointPolygonTest(hull, (j + 0.5, i + 0.5), True)
            inside[i, j] = dist > 0
            decided[i, j] = abs(dist) > tol
    assert inside.sum() > 20
    assert np.array_equal(r_hit[decided], inside[decided])


def test_box_and_frustum_silhouettes_are_convex_hulls_of_their_projections():
    w, h = 64, 48
    K = np.array([[70.0, 0, w / 2], [0, 70.0, h / 2], [0, 0, 1]])
    vm = pitched_viewmat((0.0, -2.3, 1.0), 0.38)
    box = Box((-0.45, 0.1, 0.2), (0.25, 0.12, 0.2), yaw=0.6)
    cone = Frustum((0.5, 0.3, 0.0), 0.5, 0.25, 0.08)
    cylinder = Frustum((0.05, 1.0, 0.0), 0.3, 0.15, 0.15)
    scene = SynthScene([single("box", box), single("cone", cone), single("cyl", cylinder)])
    r = scene.render(View("v", vm, K, w, h), samples=1)

    c, s = math.cos(0.6), math.sin(0.6)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * box.half
    corners = corners @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + box.center
    hit = [r.ids[1] == k for k in range(3)]
    # the three do not overlap in this view, so each silhouette is complete
    assert not (hit[0] & hit[1]).any() and not (hit[1] & hit[2]).any()
    _hull_check(hit[0], project(K, vm, corners)[0])
    a = np.linspace(0, 2 * np.pi, 1440, endpoint=False)
    for k, f in ((1, cone), (2, cylinder)):
        rims = [
            np.stack([f.base[0] + rad * np.cos(a), f.base[1] + rad * np.sin(a), np.full_like(a, f.base[2] + zz)], 1)
            for rad, zz in ((f.r0, 0.0), (f.r1, f.height))
        ]
        _hull_check(hit[k], project(K, vm, np.vstack(rims))[0])

    # hit points of the box lie on its surface: in box coordinates max |x_i| / half_i == 1
    eye = np.array([0.0, -2.3, 1.0])
    x = pixel_rays_cam(K, w, h)[hit[0]]
    pts = eye + (r.depth[hit[0]][:, None] * x) @ vm[:3, :3]
    local = (pts - box.center) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    ratio = np.abs(local / box.half)
    assert np.allclose(ratio.max(axis=1), 1.0, rtol=0, atol=2e-5)
    # shading uses the face normal: the axis where the point touches the box, turned by the yaw
    face = ratio.argmax(axis=1)
    n_local = np.zeros_like(local)
    n_local[np.arange(len(face)), face] = np.sign(local[np.arange(len(face)), face])
    n = n_local @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    light = scene.lighting
    expect = 0.5 * (light.ambient + light.diffuse * np.maximum(n @ light.direction, 0.0))
    assert np.allclose(r.centre_rgb[hit[0]], expect[:, None], rtol=0, atol=1e-5)
    assert len(np.unique(face)) >= 2  # more than one face is seen


def test_table_hits_lie_on_the_finite_plane():
    w, h = 40, 30
    K = np.array([[30.0, 0, w / 2], [0, 30.0, h / 2], [0, 0, 1]])
    eye = np.array([0.0, -2.5, 1.5])
    vm = pitched_viewmat(eye, 0.45)
    scene = SynthScene([single("ball", Sphere((0, 0, 0.2), 0.2))], ground=Ground(0.8, 0.6))
    r = scene.render(View("v", vm, K, w, h), samples=1)
    x = pixel_rays_cam(K, w, h)
    d = x @ vm[:3, :3]  # world directions
    # closed form: the ray meets z = 0 at t = -eye_z / d_z, inside the rectangle
    t = -eye[2] / d[..., 2]
    p = eye + t[..., None] * d
    on_table = (t > 0) & (np.abs(p[..., 0]) <= 0.8) & (np.abs(p[..., 1]) <= 0.6)
    table = (r.ids[1] == -1) & np.isfinite(r.depth)
    assert table.sum() > 100
    assert np.allclose(r.depth[table], t[table], rtol=1e-6, atol=0)  # float32 depth
    # every table pixel is on the rectangle; rectangle pixels not on the table show the ball
    assert on_table[table].all()
    assert (r.ids[1][on_table & ~table] == 0).all()
    assert np.isinf(r.depth[~on_table & (r.ids[1] == -1)]).all()


def test_look_at_and_quaternion_conventions():
    # look_at from (0, -3, 0) towards the origin is the hand-written level camera
    assert np.allclose(look_at((0, -3, 0), (0, 0, 0)), pitched_viewmat((0, -3, 0), 0.0), rtol=0, atol=1e-15)
    rng = np.random.default_rng(5)
    mats = [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    for _ in range(50):
        qr = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        mats.append(qr * np.sign(np.linalg.det(qr)))
    for R in mats:
        w, x, y, z = rotation_to_quaternion(R)
        assert w >= 0
        back = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        assert np.allclose(back, R, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------- the written scene


def test_tiny_generates_under_5_seconds_with_every_file(tiny):
    out, manifest, seconds = tiny
    assert seconds < 5.0
    spec = PRESETS["tiny"]
    names = sorted(p.name for p in (out / "images").glob("*.png"))
    assert names == [f"frame_{k:05d}.png" for k in range(1, spec.views + 1)]
    for n in names:
        img = cv2.imread(str(out / "images" / n), cv2.IMREAD_UNCHANGED)
        assert img.shape == (spec.height, spec.width, 3) and img.dtype == np.uint8
    assert {p.name for p in (out / "sparse" / "0").iterdir()} == {"cameras.txt", "images.txt", "points3D.txt"}
    assert not list(out.parent.glob(".tiny.*")), "temporary folders left behind"


def test_manifest_is_consistent(tiny):
    out, manifest, _ = tiny
    spec = PRESETS["tiny"]
    assert json.loads((out / "scene.json").read_text()) == manifest
    assert (manifest["preset"], manifest["seed"]) == ("tiny", 0)
    assert (manifest["width"], manifest["height"], manifest["num_views"]) == (spec.width, spec.height, spec.views)
    names = [v["name"] for v in manifest["views"]]
    assert manifest["test_views"] == names[::8] == ["frame_00001.png", "frame_00009.png"]
    lv = manifest["levels"]
    assert len(manifest["objects"]) == spec.objects == len(lv["m"])
    for level in ("s", "m", "l"):
        assert len(set(lv[level])) == len(lv[level])
    s_seen = []
    for m_id, obj in enumerate(manifest["objects"]):
        assert obj["m_id"] == m_id and lv["m"][m_id] == obj["name"]
        s_seen += obj["s_ids"]
        if obj["parts"]:
            assert [lv["s"][s] for s in obj["s_ids"]] == obj["parts"]
        else:
            assert [lv["s"][s] for s in obj["s_ids"]] == [obj["name"]]
        assert lv["l"][obj["l_id"]] == (obj["group"] or obj["name"])
    assert sorted(s_seen) == list(range(len(lv["s"])))
    for g in manifest["groups"]:
        assert all(next(o for o in manifest["objects"] if o["name"] == n)["group"] == g["name"] for n in g["members"])
    K = np.array(manifest["intrinsics"]["K"])
    assert K[0, 2] == spec.width / 2 and K[1, 2] == spec.height / 2


def test_pycolmap_opens_the_model(tiny):
    import pycolmap

    out, manifest, _ = tiny
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert len(rec.cameras) == 1
    cam = next(iter(rec.cameras.values()))
    assert "PINHOLE" in str(cam.model) and "SIMPLE" not in str(cam.model)
    intr = manifest["intrinsics"]
    assert np.allclose(cam.params, [intr["fx"], intr["fy"], intr["cx"], intr["cy"]])
    assert (cam.width, cam.height) == (manifest["width"], manifest["height"])
    assert sorted(im.name for im in rec.images.values()) == [v["name"] for v in manifest["views"]]
    assert len(rec.points3D) == manifest["num_points"] > 0


def test_load_scene_cameras_match_and_points_sit_on_visible_surfaces(tiny):
    import pycolmap

    out, manifest, _ = tiny
    scene = load_scene(out)
    assert [c.name for c in scene.cameras] == [v["name"] for v in manifest["views"]]
    assert [c.name for c in scene.split()[1]] == manifest["test_views"]
    K = np.array(manifest["intrinsics"]["K"])
    for cam, v in zip(scene.cameras, manifest["views"]):
        assert np.allclose(cam.K, K) and (cam.width, cam.height) == (manifest["width"], manifest["height"])
        assert np.allclose(cam.viewmat, np.array(v["viewmat"]), rtol=0, atol=1e-12)
    with np.load(out / "gt" / "points3D.npz") as z:
        xyz, rgb, pids = z["xyz"], z["rgb"], z["ids"]
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    for i in (0, len(xyz) // 2, len(xyz) - 1):
        p = rec.points3D[i + 1]
        assert np.allclose(p.xyz, xyz[i], rtol=0, atol=1e-6) and np.array_equal(p.color, rgb[i])
    assert len(scene.points) == len(xyz)

    gts = [load_gt(out, c.stem) for c in scene.cameras]
    exact = np.zeros(len(xyz), bool)
    agree = total = 0
    for cam, (ids, depth) in zip(scene.cameras, gts):
        uv, z = project(cam.K, cam.viewmat, xyz.astype(np.float64))
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        jj, ii = np.floor(uv[ok]).astype(int).T
        # each point was sampled at a pixel centre of some view: there its projection is exactly
        # (j + 0.5, i + 0.5) and its depth is that pixel's depth
        centred = np.abs(uv[ok] - np.floor(uv[ok]) - 0.5).max(axis=1) < 1e-4
        same_depth = np.abs(depth[ii, jj] - z[ok]) <= 1e-5 * z[ok]
        rows = np.flatnonzero(ok)[centred & same_depth]
        exact[rows] = True
        assert np.array_equal(ids[:, ii, jj].T[centred & same_depth], pids[rows])
        # in the other views, where the depth test says the point is visible, it lies in the
        # masks of its own entities
        visible = np.abs(depth[ii, jj] - z[ok]) <= 0.01 * z[ok]
        on_object = pids[ok][:, 1] >= 0
        sel = visible & on_object
        agree += int((ids[:, ii, jj].T[sel] == pids[ok][sel]).all(axis=1).sum())
        total += int(sel.sum())
    assert exact.all()
    assert total > 200 and agree / total > 0.95


def test_ground_truth_maps_and_hierarchy(tiny):
    out, manifest, _ = tiny
    lv = manifest["levels"]
    obj_of_s = {s: o["m_id"] for o in manifest["objects"] for s in o["s_ids"]}
    l_of_m = {o["m_id"]: o["l_id"] for o in manifest["objects"]}
    seen = {"s": set(), "m": set(), "l": set()}
    for v in manifest["views"]:
        ids, depth = load_gt(out, Path(v["name"]).stem)
        assert ids.shape == (3, manifest["height"], manifest["width"]) and ids.dtype == np.int32
        assert depth.shape == ids.shape[1:] and depth.dtype == np.float32
        none = ids[0] < 0
        assert np.array_equal(none, ids[1] < 0) and np.array_equal(none, ids[2] < 0)
        assert np.isfinite(depth[~none]).all() and (depth[~none] > 0).all()
        for s in np.unique(ids[0][~none]):
            m = np.unique(ids[1][ids[0] == s])  # an s entity lies inside exactly one m entity
            assert m.tolist() == [obj_of_s[s]]
        for m in np.unique(ids[1][~none]):
            l_ = np.unique(ids[2][ids[1] == m])
            assert l_.tolist() == [l_of_m[m]]
        for k, level in enumerate("sml"):
            seen[level] |= set(np.unique(ids[k][~none]).tolist())
    with_parts = [o for o in manifest["objects"] if len(o["parts"]) >= 2]
    assert with_parts and any(set(o["s_ids"]) <= seen["s"] for o in with_parts)
    groups = [g for g in manifest["groups"] if len(g["members"]) >= 2]
    assert groups and any(lv["l"].index(g["name"]) in seen["l"] for g in groups)
    assert len(lv["s"]) > len(lv["m"]) > len(lv["l"])


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_seed_has_parts_and_a_group(preset):
    spec = PRESETS[preset]
    for seed in range(12):
        scene = build_scene(spec, seed).scene
        lv = scene.levels()
        assert len(lv["m"]) == spec.objects
        assert any(o.has_parts and len(o.parts) >= 2 for o in scene.objects)
        assert len(scene.groups) == spec.groups and all(len(g.members) >= 2 for g in scene.groups)
        for names in lv.values():
            assert len(set(names)) == len(names)


def test_lerf_labels_load_back_and_match_the_masks(tiny):
    out, manifest, _ = tiny
    frames = read_lerf_labels(out / "label")
    assert [f.name for f in frames] == manifest["test_views"]
    lv = manifest["levels"]
    all_names = set(lv["s"]) | set(lv["m"]) | set(lv["l"])
    checked = 0
    for f in frames:
        assert (f.width, f.height) == (manifest["width"], manifest["height"])
        ids, _ = load_gt(out, f.stem)
        gt = {}
        for k, level in enumerate("sml"):
            for e, name in enumerate(lv[level]):
                gt[name] = gt.get(name, np.zeros(ids.shape[1:], bool)) | (ids[k] == e)
        assert set(f.categories()) <= all_names
        for name, mask in gt.items():
            if mask.sum() >= 30:  # every clearly visible name at any level is a category
                assert name in f.categories(), name
        for cat in f.categories():
            mask = gt[cat]
            assert mask.any()
            label = f.mask(cat)
            if mask.sum() >= 30:
                iou = (label & mask).sum() / (label | mask).sum()
                assert iou > 0.7, (cat, iou)
                checked += 1
            for o in (o for o in f.objects if o.category == cat):
                x1, y1, x2, y2 = o.bbox
                assert (o.polygon[:, 0] >= x1).all() and (o.polygon[:, 0] <= x2).all()
                assert (o.polygon[:, 1] >= y1).all() and (o.polygon[:, 1] <= y2).all()
    assert checked >= 4


def test_3dovs_segmentations_load_back(tiny):
    out, manifest, _ = tiny
    ovs = read_3dovs(out)
    assert ovs.classes == manifest["levels"]["m"]
    assert sorted(ovs.views) == [Path(n).stem for n in manifest["test_views"]]
    for stem, masks in ovs.views.items():
        ids, _ = load_gt(out, stem)
        for m, name in enumerate(ovs.classes):
            truth = ids[1] == m
            if truth.any():
                assert np.array_equal(masks[name], truth)
            else:
                assert name not in masks


def test_same_seed_same_bytes_different_seeds_different_scenes(tiny, tmp_path):
    out, manifest, _ = tiny
    again = tmp_path / "again"
    generate(again, preset="tiny", seed=0)
    for rel in sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file()):
        a, b = out / rel, again / rel
        if rel.suffix == ".npz":  # zip entries carry timestamps: compare the arrays
            with np.load(a) as za, np.load(b) as zb:
                assert za.files == zb.files and all(np.array_equal(za[k], zb[k]) for k in za.files)
        else:
            assert a.read_bytes() == b.read_bytes(), rel
    others = [generate(tmp_path / f"s{seed}", preset="tiny", seed=seed) for seed in (1, 2)]
    for other in others:
        assert other["levels"] != manifest["levels"]
        centres = {o["name"]: o["bound"]["center"] for o in other["objects"]}
        assert all(centres.get(o["name"]) != o["bound"]["center"] for o in manifest["objects"])
    img0 = cv2.imread(str(out / "images" / "frame_00001.png"))
    img1 = cv2.imread(str(tmp_path / "s1" / "images" / "frame_00001.png"))
    assert np.abs(img0.astype(int) - img1).mean() > 5


def test_interrupted_generation_leaves_nothing(tmp_path):
    def stop(stage, done, total):
        if done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate(tmp_path / "scene", preset="tiny", seed=0, progress=stop)
    assert list(tmp_path.iterdir()) == []


def test_library_errors(tmp_path, monkeypatch):
    with pytest.raises(GenlsError, match="tiny, quick, demo, large"):
        generate(tmp_path / "x", preset="huge")
    (tmp_path / "file").write_text("x")
    with pytest.raises(GenlsError, match="not a directory"):
        generate(tmp_path / "file", preset="tiny")
    with pytest.raises(GenlsError, match="--seed"):
        generate(tmp_path / "y", preset="tiny", seed=-1)
    # --overwrite replaces an earlier scene, never an unrelated non-empty folder
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "notes.txt").write_text("keep me")
    with pytest.raises(GenlsError, match="refusing"):
        generate(tmp_path / "home", preset="tiny", overwrite=True)
    assert (tmp_path / "home" / "notes.txt").read_text() == "keep me"
    # an existing empty folder is simply filled
    (tmp_path / "empty").mkdir()
    assert generate(tmp_path / "empty", preset="tiny")["num_views"] == PRESETS["tiny"].views
    # the current directory is never renamed away under the shell
    monkeypatch.chdir(tmp_path / "empty")
    with pytest.raises(GenlsError, match="current directory"):
        generate(".", preset="tiny", overwrite=True)


# ---------------------------------------------------------------------------- planted features


def name_vector(name: str, dim: int = 24) -> np.ndarray:
    v = np.random.default_rng(zlib.crc32(name.encode())).normal(size=dim)
    return v / np.linalg.norm(v)


def test_plant_features_follow_the_ground_truth(tiny):
    out, manifest, _ = tiny
    calls = []

    def embed(names):
        calls.append(list(names))
        return np.stack([name_vector(n) for n in names]) * 3.0  # not normalised: plant must normalise

    paths = plant_features(out, embed)
    assert len(calls) == 1
    assert paths == [feature_path(out, Path(v["name"]).stem) for v in manifest["views"]]
    lv = manifest["levels"]
    source = {"default": (1, "m"), "s": (0, "s"), "m": (1, "m"), "l": (2, "l")}
    for path in paths:
        feats = read_features(path)
        ids, _ = load_gt(out, path.stem)
        assert feats.features.dtype == np.float16 and feats.seg_maps.shape == (4,) + ids.shape[1:]
        start = 0
        for k, level in enumerate(FEATURE_LEVELS):
            gi, gl = source[level]
            seg = feats.seg_maps[k]
            assert np.array_equal(seg < 0, ids[gi] < 0)
            present = np.unique(ids[gi][ids[gi] >= 0])
            rows = np.unique(seg[seg >= 0])
            # LangSplat layout: this level's rows are the next block, one row per visible entity
            assert rows.tolist() == list(range(start, start + len(present)))
            start += len(present)
            for e in present:
                r = np.unique(seg[ids[gi] == e])
                assert len(r) == 1
                got = feats.features[r[0]].astype(np.float32)
                assert np.allclose(got, name_vector(lv[gl][e]), rtol=0, atol=2e-3)  # float16
        assert feats.num_masks == start


def test_plant_features_for_chosen_views(tiny):
    out, manifest, _ = tiny
    paths = plant_features(
        out, lambda names: np.stack([name_vector(n, 8) for n in names]), views=["frame_00002", "frame_00003.png"]
    )
    assert [p.name for p in paths] == ["frame_00002.npz", "frame_00003.npz"]
    assert read_features(paths[0]).features.shape[1] == 8
    with pytest.raises(GenlsError, match="frame_00099"):
        plant_features(out, lambda names: np.eye(len(names)), views=["frame_00099"])
    with pytest.raises(GenlsError, match="embed returned shape"):
        plant_features(out, lambda names: np.ones((1, 4)))


# ---------------------------------------------------------------------------- CLI


def test_cli_json_summary_and_overwrite(tmp_path):
    out = tmp_path / "scene"
    proc = run_genls("synth", out, "--preset", "tiny", "--seed", "3", "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    manifest = json.loads((out / "scene.json").read_text())
    assert doc["out_dir"] == str(out) and doc["views"] == PRESETS["tiny"].views
    assert doc["levels"] == manifest["levels"] and doc["objects"] == PRESETS["tiny"].objects
    assert doc["seconds"] > 0

    proc = run_genls("synth", out, "--preset", "tiny")
    assert_one_line_error(proc, str(out), "--overwrite")
    (out / "marker").write_text("old")
    proc = run_genls("synth", out, "--preset", "tiny", "--seed", "4", "--overwrite")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
    assert not (out / "marker").exists() and json.loads((out / "scene.json").read_text())["seed"] == 4


def test_cli_unknown_preset(tmp_path):
    proc = run_genls("synth", tmp_path / "x", "--preset", "huge")
    assert_one_line_error(proc, "huge", "tiny", "demo")
    assert not (tmp_path / "x").exists()


def test_command_module_imports_no_numpy():
    code = "import sys, genls_cli.app; print('numpy' in sys.modules, 'torch' in sys.modules)"
    import subprocess

    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert proc.stdout.split() == ["False", "False"], proc.stderr


def test_package_generate_stays_a_function_after_use(tmp_path):
    """The writer lives in its own module, so importing it never shadows the package's generate()."""
    import types

    import genls_cli.synth as synth

    synth.generate(tmp_path / "a", preset="tiny", seed=0)
    assert isinstance(synth.generate, types.FunctionType)
    synth.generate(tmp_path / "b", preset="tiny", seed=0)
