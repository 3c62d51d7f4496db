"""Smooth camera paths fitted to a scene's cameras (``genls render --path``).

Every path camera uses the intrinsics and size of the scene's reference camera (the first
camera of the most common image size) and looks at the scene's *focus*: the point closest, in
least squares, to every camera's optical axis (where the cameras look together). The world's
*up* is the mean of the cameras' up vectors (OpenCV: minus the camera's y axis).

- ``orbit``: a full circle around the focus, in the plane through the mean camera height
  perpendicular to up, with the cameras' mean horizontal distance as radius, starting at the
  first camera's azimuth;
- ``spiral``: LLFF's forward-facing spiral: around the mean camera centre, in the plane of the
  mean camera's x and y axes, radii the 90th percentile of the centres' offsets along those axes
  (and along z for the in-out motion), two turns, looking at the focus;
- ``interpolate``: through the cameras in image-name order, positions on a centripetal-free
  uniform Catmull-Rom spline, orientations slerped between neighbours (a closed loop).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from genls_cli.choices import CameraPath
from genls_cli.errors import GenlsError
from genls_cli.scenes.camera import Camera

PATHS = tuple(p.value for p in CameraPath)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """The 4x4 world-to-camera matrix (OpenCV axes: x right, y down, z forward) of a camera at
    ``eye`` looking at ``target`` with ``up`` pointing up in the picture."""
    z = target - eye
    z = z / np.linalg.norm(z)
    y = -up - np.dot(-up, z) * z
    if np.linalg.norm(y) < 1e-9:  # looking straight along up: any perpendicular will do
        y = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    y = y / np.linalg.norm(y)
    x = np.cross(y, z)
    R = np.stack([x, y, z])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, -R @ eye
    return m


def focus_point(cameras: list[Camera]) -> np.ndarray:
    """The point closest (least squares) to every camera's optical axis."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c in cameras:
        d = c.viewmat[2, :3]  # forward axis in world
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c.center
    if np.linalg.matrix_rank(A, tol=1e-9) < 3:  # parallel axes (one camera, a forward-facing rig)
        return np.mean([c.center + c.viewmat[2, :3] for c in cameras], 0)
    return np.linalg.solve(A, b)


def world_up(cameras: list[Camera]) -> np.ndarray:
    up = -np.mean([c.viewmat[1, :3] for c in cameras], 0)
    n = np.linalg.norm(up)
    if n < 1e-9:
        raise GenlsError("--path: the cameras' up vectors cancel out; no path can be fitted")
    return up / n


def reference_camera(cameras: list[Camera]) -> Camera:
    size = Counter((c.width, c.height) for c in cameras).most_common(1)[0][0]
    return next(c for c in cameras if (c.width, c.height) == size)


def _frame(ref: Camera, i: int, viewmat: np.ndarray) -> Camera:
    name = f"frame_{i:05d}.png"
    return Camera(name, Path(name), viewmat, ref.K.copy(), ref.width, ref.height, (ref.width, ref.height))


def orbit(cameras: list[Camera], frames: int) -> list[np.ndarray]:
    focus, up = focus_point(cameras), world_up(cameras)
    offsets = np.stack([c.center - focus for c in cameras])
    heights = offsets @ up
    flat = offsets - heights[:, None] * up
    radius = float(np.linalg.norm(flat, axis=1).mean())
    if radius < 1e-9:
        raise GenlsError("--path orbit: the cameras stand on one vertical line; try --path spiral")
    a = flat[0] / max(np.linalg.norm(flat[0]), 1e-12) if np.linalg.norm(flat[0]) > 1e-9 * radius else None
    if a is None:
        a = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
    b = np.cross(up, a)
    h = float(heights.mean())
    out = []
    for t in np.arange(frames) * (2 * np.pi / frames):
        eye = focus + radius * (np.cos(t) * a + np.sin(t) * b) + h * up
        out.append(look_at(eye, focus, up))
    return out


def spiral(cameras: list[Camera], frames: int, turns: float = 2.0) -> list[np.ndarray]:
    focus, up = focus_point(cameras), world_up(cameras)
    centers = np.stack([c.center for c in cameras])
    mean = centers.mean(0)
    fwd = focus - mean
    if np.linalg.norm(fwd) < 1e-9:
        fwd = np.mean([c.viewmat[2, :3] for c in cameras], 0)
    R = look_at(mean, mean + fwd, up)[:3, :3]  # rows: the mean camera's x, y, z in world
    local = (centers - mean) @ R.T
    rx, ry, rz = (max(float(v), 1e-3 * np.linalg.norm(fwd)) for v in np.percentile(np.abs(local), 90, axis=0))
    out = []
    for t in np.arange(frames) * (2 * np.pi * turns / frames):
        eye = mean + R.T @ np.array([rx * np.cos(t), ry * np.sin(t), rz * np.sin(t / turns)])
        out.append(look_at(eye, focus, up))
    return out


def _slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - t) * th) * q0 + np.sin(t * th) * q1) / np.sin(th)


def _quat(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()


def _matrix(q: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(q).as_matrix()


def interpolate(cameras: list[Camera], frames: int) -> list[np.ndarray]:
    cams = sorted(cameras, key=lambda c: c.name)
    n = len(cams)
    if n < 2:
        raise GenlsError("--path interpolate needs at least 2 cameras")
    P = np.stack([c.center for c in cams])
    Q = [_quat(c.viewmat[:3, :3]) for c in cams]
    out = []
    for s in np.arange(frames) * (n / frames):  # a closed loop: n segments
        i, t = int(s) % n, float(s - int(s))
        p0, p1, p2, p3 = P[(i - 1) % n], P[i], P[(i + 1) % n], P[(i + 2) % n]
        eye = 0.5 * (
            2 * p1 + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3
        )
        R = _matrix(_slerp(Q[i], Q[(i + 1) % n], t))
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = R, -R @ eye
        out.append(m)
    return out


def camera_path(cameras: list[Camera], kind: str, frames: int) -> list[Camera]:
    """``frames`` cameras along the ``kind`` path fitted to ``cameras`` (named frame_00000.png, ...)."""
    if kind not in PATHS:
        raise GenlsError(f"--path {kind}: expected orbit, spiral or interpolate")
    if frames < 1:
        raise GenlsError(f"--frames {frames}: expected at least 1")
    if not cameras:
        raise GenlsError("--path: the scene has no cameras")
    mats = {"orbit": orbit, "spiral": spiral, "interpolate": interpolate}[kind](cameras, frames)
    ref = reference_camera(cameras)
    return [_frame(ref, i, m) for i, m in enumerate(mats)]
