"""genls synth: the analytic ray caster, the files it writes, planted features and the CLI.

Geometry is checked against closed forms written here (the projected conic of a sphere, convex
hulls of projected corners and cap circles, the on-axis distance), and the written scene against
the loaders (pycolmap, load_scene, the label readers), never against the generator's own output.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from genls_cli.synth.cameras import look_at, rotation_to_quaternion
from genls_cli.synth.primitives import Box, Frustum, Ground, Sphere
from genls_cli.synth.raycast import Part, SceneObject, SynthScene, View
from genls_cli.synth.textures import Texture


# ---------------------------------------------------------------------------- helpers

def flat_texture() -> Texture:
    return Texture("plain", (0.5, 0.5, 0.5), (0.5, 0.5, 0.5), amount=0.0)


def single(name: str, shape) -> SceneObject:
    return SceneObject(name, [Part(name, [(shape, flat_texture())])])


def pitched_viewmat(eye, pitch: float) -> np.ndarray:
    """Camera at ``eye`` looking along +y, tilted down by ``pitch`` (written out by hand)."""
    c, s = math.cos(pitch), math.sin(pitch)
    R = np.array([[1.0, 0.0, 0.0],    # x right
                  [0.0, -s, -c],      # y down
                  [0.0, c, -s]])      # z forward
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
        q = (x @ c) ** 2 - (x * x).sum(-1) * (c @ c - sph.radius ** 2)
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
        rims = [np.stack([f.base[0] + rad * np.cos(a), f.base[1] + rad * np.sin(a), np.full_like(a, f.base[2] + zz)], 1)
                for rad, zz in ((f.r0, 0.0), (f.r1, f.height))]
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
        back = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        assert np.allclose(back, R, rtol=0, atol=1e-12)
