"""Camera paths for synthetic scenes and the rotation <-> quaternion conversion COLMAP needs."""

from __future__ import annotations

import math

import numpy as np

from genls_cli.synth.raycast import View

WORLD_UP = np.array([0.0, 0.0, 1.0])


def look_at(eye, target, up=WORLD_UP) -> np.ndarray:
    """World-to-camera 4x4 in OpenCV axes (x right, y down, z forward) for a camera at ``eye``."""
    eye = np.asarray(eye, np.float64)
    forward = np.asarray(target, np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    viewmat = np.eye(4)
    viewmat[:3, :3] = R
    viewmat[:3, 3] = -R @ eye
    return viewmat


def intrinsics(width: int, height: int, focal_factor: float) -> np.ndarray:
    """PINHOLE intrinsics with fx = fy = focal_factor * width and the principal point at the centre."""
    f = focal_factor * width
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def orbit_views(
    count: int,
    width: int,
    height: int,
    radius: float,
    target,
    rng: np.random.Generator,
    focal_factor: float = 1.05,
    elevation=(20.0, 50.0),
) -> list[View]:
    """``count`` views on a spiral around ``target``, all looking at it.

    Azimuth steps evenly once around; elevation swings between ``elevation`` degrees (two swings
    for 16 or more views, one otherwise); azimuth, elevation, distance and aim get a little
    jitter from ``rng``. Names are frame_00001.png, frame_00002.png, ...
    """
    K = intrinsics(width, height, focal_factor)
    lo, hi = elevation
    swings = 2 if count >= 16 else 1
    target = np.asarray(target, np.float64)
    views = []
    for k in range(count):
        az = 2.0 * math.pi * k / count + rng.uniform(-0.15, 0.15) * (2.0 * math.pi / count)
        phase = 2.0 * math.pi * swings * k / count
        el = lo + (hi - lo) * (0.5 - 0.5 * math.cos(phase)) + rng.uniform(-2.0, 2.0)
        el = math.radians(min(max(el, lo - 2.0), hi + 2.0))
        dist = radius * rng.uniform(0.96, 1.04)
        eye = target + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        aim = target + rng.uniform(-0.03, 0.03, size=3)
        views.append(View(f"frame_{k + 1:05d}.png", look_at(eye, aim), K.copy(), width, height))
    return views


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] >= R[1, 1] and R[0, 0] >= R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] >= R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q
