"""fit-rgb's start (genls_cli/scenes/points.py) and the nearest-neighbour initial scale.

References are independent of the code under test: triangulated points are checked against the
ray caster's true surface points, random points against a per-camera projection written out
here, the k-d tree scale against a float64 brute-force distance matrix.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch
from conftest import assert_one_line_error, run_genls

from genls_cli.errors import GenlsError
from genls_cli.fitting.init_points import knn_mean_sq_dist
from genls_cli.scenes import load_scene, make_camera
from genls_cli.scenes.points import (
    FAR,
    NEAR,
    camera_spread,
    in_region,
    initial_points,
    random_in_frusta,
    region_min_views,
)


@pytest.fixture(autouse=True)
def own_cache(tmp_path, monkeypatch):
    """Keep each test's triangulation cache to itself (not GENLS_CACHE: the kernels live there)."""
    monkeypatch.setenv("GENLS_POINTS_CACHE", str(tmp_path / "points-cache"))


# ---------------------------------------------------------------------------- scenes


def textured_capture(root, views=16, size=(128, 96), flat=False, seed=0, distance=1.1):
    """A COLMAP scene without points of a ray-cast table with a box and a ball wearing fine noise
    textures (``flat``: every image one grey instead); returns the true surface points of all
    pixel centres."""
    from genls_cli.synth.cameras import orbit_views
    from genls_cli.synth.primitives import Box, Ground, Sphere
    from genls_cli.synth.raycast import Part, SceneObject, SynthScene
    from genls_cli.synth.textures import Texture, random_waves
    from genls_cli.synth.writer import write_colmap_text

    rng = np.random.default_rng(seed)

    def tex(c1, c2, period):
        return Texture(
            "noise",
            np.array(c1),
            np.array(c2),
            amount=0.9,
            period=period,
            sharpness=4.0,
            waves=random_waves(rng, period, count=16),
        )

    objects = [
        SceneObject(
            "box",
            [
                Part(
                    "box",
                    [
                        (
                            Box(np.array([0.15, 0.1, 0.12]), np.array([0.12, 0.1, 0.12]), 0.4),
                            tex((0.8, 0.3, 0.2), (0.2, 0.1, 0.6), 0.03),
                        )
                    ],
                )
            ],
        ),
        SceneObject(
            "ball",
            [Part("ball", [(Sphere(np.array([-0.2, -0.1, 0.1]), 0.1), tex((0.2, 0.7, 0.3), (0.9, 0.9, 0.2), 0.025))])],
        ),
    ]
    scene = SynthScene(objects, [], Ground(0.7, 0.6), tex((0.8, 0.7, 0.5), (0.3, 0.2, 0.1), 0.03))
    cams = orbit_views(views, size[0], size[1], distance, np.array([0.0, 0.0, 0.05]), np.random.default_rng(1))
    (root / "images").mkdir(parents=True)
    (root / "sparse" / "0").mkdir(parents=True)
    surface = []
    for k, view in enumerate(cams):
        r = scene.render(view, 1, np.random.default_rng(k))
        rgb8 = np.clip(np.round(r.image * 255), 0, 255).astype(np.uint8)
        if flat:
            rgb8[:] = 128
        cv2.imwrite(str(root / "images" / view.name), cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR))
        hit = r.points.reshape(-1, 3)
        surface.append(hit[np.isfinite(hit).all(1)])
    write_colmap_text(root / "sparse" / "0", cams, np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    return np.concatenate(surface)


def orbit_cameras(n=12, radius=2.0, size=(80, 60)):
    """Cameras on a circle 0.5 above the table, all looking at the origin (no image files)."""
    from genls_cli.synth.cameras import look_at

    cams = []
    for i in range(n):
        a = 2 * math.pi * i / n
        eye = np.array([radius * math.cos(a), radius * math.sin(a), 0.8])
        K = np.array([[70.0, 0, size[0] / 2], [0, 70.0, size[1] / 2], [0, 0, 1]])
        cams.append(make_camera(f"v{i:02d}.png", f"/nonexistent/v{i:02d}.png", look_at(eye, np.zeros(3)), K, size))
    return cams


def views_of(cameras, pts):
    """Reference for the region: per point, (cameras seeing it at depth in [near, far], whether one
    sees it nearer than near), by projecting through each camera with a division."""
    spread = camera_spread(cameras)
    near, far = NEAR * spread, FAR * spread
    seen = np.zeros(len(pts), int)
    too_near = np.zeros(len(pts), bool)
    for cam in cameras:
        pc = pts.astype(np.float64) @ cam.viewmat[:3, :3].T + cam.viewmat[:3, 3]
        z = pc[:, 2]
        u = cam.K[0, 0] * pc[:, 0] / z + cam.K[0, 2]
        v = cam.K[1, 1] * pc[:, 1] / z + cam.K[1, 2]
        inside = (z > 0) & (u >= 0) & (u <= cam.width) & (v >= 0) & (v <= cam.height)
        seen += inside & (z >= near) & (z <= far)
        too_near |= inside & (z < near)
    return seen, too_near


# ---------------------------------------------------------------------------- knn


def test_knn_equals_brute_force():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(1500, 3)).astype(np.float32)
    pts[10] = pts[11]  # a duplicate: distance 0 to its twin
    d = np.sqrt(((pts[:, None].astype(np.float64) - pts[None].astype(np.float64)) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    ref = np.sort(d, 1)[:, :3] ** 2
    got = knn_mean_sq_dist(torch.from_numpy(pts)).numpy()
    np.testing.assert_allclose(got, ref.mean(1), rtol=1e-6, atol=0)
    # the earlier chunked cdist search, exact in float32 (no matrix-product shortcut)
    t = torch.from_numpy(pts)
    dc = torch.cdist(t, t, compute_mode="donot_use_mm_for_euclid_dist")
    dc.fill_diagonal_(float("inf"))
    old = dc.topk(3, dim=1, largest=False).values.pow(2).mean(1)
    torch.testing.assert_close(knn_mean_sq_dist(t), old, rtol=1e-5, atol=1e-12)


def test_knn_small_clouds():
    assert knn_mean_sq_dist(torch.zeros(1, 3)).tolist() == [1.0]
    pts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 3, 0]])
    assert knn_mean_sq_dist(pts).tolist() == pytest.approx([5.0, 5.5, 9.5])  # k falls to 2
    with pytest.raises(GenlsError, match="not finite"):
        knn_mean_sq_dist(torch.tensor([[0.0, 0, 0], [1, 0, 0], [float("nan"), 0, 0]]))


# ---------------------------------------------------------------------------- random in region


def test_random_points_lie_in_the_shared_region():
    cams = orbit_cameras()
    pts, cols = in_region(cams, 4000, seed=3)
    assert pts.shape == (4000, 3) and cols.shape == (4000, 3) and pts.dtype == np.float32
    assert ((cols >= 0) & (cols <= 1)).all()
    seen, too_near = views_of(cams, pts)
    assert (seen >= region_min_views(len(cams))).all() and region_min_views(len(cams)) == 6
    assert not too_near.any()
    # uniform in a region that spans the scene, not a clump: the cameras' shared view of the
    # origin reaches well out from it
    assert np.ptp(pts[:, 0]) > 1.0 and np.ptp(pts[:, 2]) > 0.5
    np.testing.assert_array_equal(pts, in_region(cams, 4000, seed=3)[0])
    # the earlier start breaks the property: nearly a third of its points are seen by few cameras
    old, _ = random_in_frusta(cams, 4000, seed=3)
    seen_old, near_old = views_of(cams, old)
    assert ((seen_old < 6) | near_old).mean() > 0.2


def test_random_points_respect_scene_bounds():
    cams = orbit_cameras()
    lo, hi = np.array([-0.3, -0.3, -0.1]), np.array([0.3, 0.2, 0.4])
    pts, _ = in_region(cams, 2000, seed=0, bounds=(lo, hi))
    assert ((pts >= lo - 1e-6) & (pts <= hi + 1e-6)).all()
    seen, too_near = views_of(cams, pts)
    assert (seen >= 6).all() and not too_near.any()


def test_one_camera_without_points_or_bounds_is_an_error():
    with pytest.raises(GenlsError, match="no 3D points and no bounds"):
        in_region(orbit_cameras(1), 10)


# ---------------------------------------------------------------------------- triangulation


def test_triangulated_points_lie_on_the_true_surfaces(tmp_path):
    from scipy.spatial import cKDTree

    surface = textured_capture(tmp_path / "scene")
    scene = load_scene(tmp_path / "scene")
    assert len(scene.points) == 0
    train, _ = scene.split(eval=True)
    start = initial_points(scene, train, "auto")
    found = len(start.points) - start.filled
    assert start.method == "triangulated" and 0 < start.filled < len(start.points)
    dropped = f" after dropping {start.dropped:,} outliers" if start.dropped else ""
    assert start.describe() == f"triangulated ({found:,} points{dropped}, {start.filled:,} more between them)"
    assert found >= 300
    tree = cKDTree(surface)
    dist, _ = tree.query(start.points[:found])
    # a pixel is ~8 mm across on the table, which is 1.4 m long
    assert np.median(dist) < 0.01 and np.mean(dist < 0.05) > 0.9
    # the added points: the table's plane also goes on past its edge, over the black background
    # (a photo without alpha does not say where a surface ends: 14% of them lie there)
    dist, _ = tree.query(start.points[found:])
    assert np.median(dist) < 0.01 and np.mean(dist < 0.05) > 0.75
    # colours are the images' (the textures never reach pure white or black)
    assert 0.05 < float(start.colors.mean()) < 0.95
    again = initial_points(scene, train, "triangulate")
    assert again.note == "cached"
    np.testing.assert_array_equal(again.points, start.points)


def table_views(root, n=8, alpha=None):
    """``n`` orbit views of 160 x 120 px in which the table fills most of the image, each photo
    one colour (RGB 0.25, 0.5, 0.75), with ``alpha`` (0..255) as a fourth channel if given."""
    cams = []
    for i, cam in enumerate(orbit_cameras(n=n, size=(160, 120))):
        path = root / f"v{i}.png"
        bgr = np.full((120, 160, 3), (191, 128, 64), np.uint8)
        cv2.imwrite(str(path), bgr if alpha is None else np.dstack([bgr, np.full((120, 160), alpha, np.uint8)]))
        K = np.array([[220.0, 0, 80], [0, 220.0, 60], [0, 0, 1]])
        cams.append(make_camera(cam.name, path, cam.viewmat, K, (160, 120)))
    return cams


def test_depth_fill_puts_points_on_the_surface_between_the_triangulated_ones(tmp_path, monkeypatch):
    """On a plane, inverse depth is affine in the image, so the interpolation is exact: every added
    point lies on the table, in the images' colour."""
    import genls_cli.scenes.depth_fill as fill

    cams = table_views(tmp_path)
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(-0.6, 0.6, (300, 2)), np.zeros(300)]
    xyz, rgb = fill.depth_fill(cams, table)
    assert len(xyz) > 3 * len(table)
    assert np.abs(xyz[:, 2]).max() < 1e-5
    np.testing.assert_allclose(rgb, np.broadcast_to([64 / 255, 128 / 255, 191 / 255], rgb.shape), atol=1e-6)
    # a depth edge is not a surface: a small floating square 0.3 above the table, beside it in
    # every view, leaves the gap between them empty (without the edge rule, 7% of the points fill it)
    top = np.c_[rng.uniform(-0.15, 0.15, (60, 2)), np.full(60, 0.3)]
    both, _ = fill.depth_fill(cams, np.concatenate([table, top]))
    in_gap = lambda p: ((p[:, 2] > 1e-3) & (p[:, 2] < 0.3 - 1e-3)).mean()  # noqa: E731
    assert in_gap(both) < 0.01
    monkeypatch.setattr(fill, "MAX_JUMP", math.inf)
    assert in_gap(fill.depth_fill(cams, np.concatenate([table, top]))[0]) > 0.03
    monkeypatch.setattr(fill, "MAX_JUMP", 0.15)
    monkeypatch.setattr(fill, "BUDGET", 100)
    assert len(fill.depth_fill(cams, table)[0]) == 100
    assert len(fill.depth_fill(cams[:1], table)[0]) == 0


def test_depth_fill_extends_a_plane_beyond_its_points(tmp_path, monkeypatch):
    """Where a view shows more than its points cover (the far part of a floor that SIFT found no
    corners on), the plane through the nearest of them goes on: on the demo preset's floor the
    triangulated points cover 55% of a held-out view, and the fill 73% without the extension
    (README). Exact on a plane; not across a depth edge; none where the photo is transparent."""
    import genls_cli.scenes.depth_fill as fill

    cams = table_views(tmp_path)
    rng = np.random.default_rng(1)
    centre = np.c_[rng.uniform(-0.25, 0.25, (200, 2)), np.zeros(200)]
    xyz, _ = fill.depth_fill(cams, centre)
    assert np.abs(xyz[:, 2]).max() < 1e-5  # on the table plane ...
    beyond = np.abs(xyz[:, :2]).max(1) > 0.3
    assert beyond.mean() > 0.5 and np.abs(xyz[:, :2]).max() > 0.6  # ... and well past the points
    monkeypatch.setattr(fill, "EXTEND_K", 10**9)  # no extension: only between the points
    assert np.abs(fill.depth_fill(cams, centre)[0][:, :2]).max() <= 0.25 + 1e-5
    monkeypatch.setattr(fill, "EXTEND_K", 16)
    # beside a block 0.3 high the nearest points lie on no plane: next to nothing is extended
    # between the two (5 of 7,001 points here; the interpolation puts 200 there, across the
    # block's edge where the depths differ by less than MAX_JUMP)
    block = np.c_[rng.uniform(0.1, 0.25, (100, 2)), np.full(100, 0.3)]
    both = np.concatenate([centre[(centre[:, :2] < 0.1).any(1)], block])
    in_gap = lambda p: int(((p[:, 2] > 1e-3) & (p[:, 2] < 0.3 - 1e-3)).sum())  # noqa: E731
    extended = fill.depth_fill(cams, both)[0]
    assert len(extended) > 5 * len(both)
    monkeypatch.setattr(fill, "EXTEND_K", 10**9)
    assert in_gap(extended) <= in_gap(fill.depth_fill(cams, both)[0]) + 0.002 * len(extended)
    monkeypatch.setattr(fill, "EXTEND_K", 16)
    # a transparent photo shows no surface: no point is added from it, or checked against it
    (tmp_path / "clear").mkdir()
    assert len(fill.depth_fill(table_views(tmp_path / "clear", alpha=0), centre)[0]) == 0
    half = table_views(tmp_path / "clear", alpha=128)  # at OPAQUE: kept
    assert len(fill.depth_fill(half, centre)[0]) == len(fill.depth_fill(cams, centre)[0])


def test_drop_outliers_removes_look_alike_matches_and_keeps_the_surfaces(tmp_path):
    """A look-alike match (a repeating texture) triangulates along one view's ray in front of or
    behind the surface: a spike among its neighbours in every view that sees it. On the demo
    preset's floor (seed 4) 211 of 716 triangulated points lie over 0.1 from any surface, and
    none of them is kept (README)."""
    from genls_cli.scenes.depth_fill import drop_outliers

    cams = table_views(tmp_path)
    rng = np.random.default_rng(2)
    table = np.c_[rng.uniform(-0.6, 0.6, (300, 2)), np.zeros(300)]
    block = np.c_[rng.uniform(-0.15, 0.15, (80, 2)), np.full(80, 0.3)]
    # 30 table points moved along camera 0's ray by -15% .. +25% of their depth
    picked = rng.choice(300, 30, replace=False)
    eye = cams[0].center
    shift = rng.choice([-1.0, 1.0], 30) * rng.uniform(0.15, 0.25, 30)
    shift[shift < 0] *= 0.6
    wrong = eye + (table[picked] - eye) * (1.0 + shift)[:, None]
    keep = drop_outliers(cams, np.concatenate([table, block, wrong]))
    assert not keep[380:].any()
    assert keep[:300].mean() > 0.95 and keep[300:380].mean() > 0.9
    assert drop_outliers(cams, table).all()


def test_textureless_images_fall_back_to_random_and_say_so(tmp_path):
    textured_capture(tmp_path / "flat", views=6, size=(64, 48), flat=True)
    scene = load_scene(tmp_path / "flat")
    start = initial_points(scene, None, "auto", n=500)
    assert start.method == "random in region" and len(start.points) == 500
    assert "triangulation found 0 points, fewer than 100" in start.describe()
    with pytest.raises(GenlsError, match="--start triangulate: .*found 0 points"):
        initial_points(scene, None, "triangulate")
    with pytest.raises(GenlsError, match="--start points: .* has no 3D points"):
        initial_points(scene, None, "points")


# ---------------------------------------------------------------------------- fit-rgb


def test_fit_rgb_json_reports_the_start(tmp_path):
    from genls_cli.synth import generate

    generate(tmp_path / "tiny", preset="tiny", seed=0)
    env = {"GENLS_POINTS_CACHE": str(tmp_path / "points-cache")}
    proc = run_genls("fit-rgb", tmp_path / "tiny", "-o", tmp_path / "a.ply", "--iterations", "2", "--json", env=env)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["start"] == "scene points (1,500 points)"
    assert "start: scene points (1,500 points)" in proc.stderr
    proc = run_genls(
        "fit-rgb",
        tmp_path / "tiny",
        "-o",
        tmp_path / "b.ply",
        "--iterations",
        "2",
        "--json",
        "--start",
        "random",
        env=env,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["start"] == "random in region (100,000 points)" and doc["gaussians"] == 100_000
    bad = run_genls("fit-rgb", tmp_path / "tiny", "-o", tmp_path / "c.ply", "--start", "sfm", env=env)
    assert_one_line_error(bad, "--start sfm")
    assert not (tmp_path / "c.ply").exists()
