"""genls cameras (OpenCV world-to-camera: x right, y down, z forward; docs/design.md "Cameras and
scenes") as viser poses.

viser's camera frames use the same OpenCV axes, and a scene node's pose is the camera-to-world
transform: ``wxyz`` the rotation R_world_camera = Rᵀ and ``position`` the camera centre −Rᵀt of
the world-to-camera [R | t]. Its field of view is vertical: 2·atan(H / (2·f_y)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def viser_pose(viewmat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera 4x4 (OpenCV) -> (wxyz, position) of the camera frame in the world."""
    from genls_cli.synth.cameras import rotation_to_quaternion

    R, t = np.asarray(viewmat, np.float64)[:3, :3], np.asarray(viewmat, np.float64)[:3, 3]
    return rotation_to_quaternion(R.T), -R.T @ t


def vertical_fov(K: np.ndarray, height: int) -> float:
    return float(2.0 * np.arctan(0.5 * height / float(K[1, 1])))


def world_up(viewmats) -> np.ndarray:
    """The scenes' up: the mean over cameras of each camera's up (−y) axis in world coordinates
    (capture rigs and orbits keep the cameras upright), normalised; +z when undecided."""
    ups = [-np.asarray(v, np.float64)[1, :3] for v in viewmats]
    up = np.mean(ups, 0) if ups else np.zeros(3)
    n = np.linalg.norm(up)
    return up / n if n > 1e-6 else np.array([0.0, 0.0, 1.0])


@dataclass
class ViewPose:
    """An initial viewer camera: where it is, the point it looks at (the orbit pivot), its up
    vector and vertical field of view, all in world coordinates."""

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    fov: float


def pose_of(camera, pivot: np.ndarray) -> ViewPose:
    """The viewer camera that sees what ``camera`` (a genls Camera) sees. The look-at point is on
    its optical axis at the depth of ``pivot`` (e.g. the centroid of the Gaussians), so orbiting
    turns around the scene."""
    V = np.asarray(camera.viewmat, np.float64)
    R, c = V[:3, :3], camera.center
    forward, up = R[2], -R[1]
    depth = float(np.dot(np.asarray(pivot, np.float64) - c, forward))
    depth = depth if depth > 1e-3 else 1.0
    return ViewPose(c, c + depth * forward, up, vertical_fov(camera.K, camera.height))
