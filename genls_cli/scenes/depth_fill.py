"""A denser start from triangulated points: each training view's depth, interpolated between the
points it sees, back-projected where another view agrees (docs/design.md, "Cameras and scenes").

A triangulation with the poses fixed (:func:`genls_cli.scenes.points.triangulate`) is sparse
where the texture has few corners: 716 points on the 24 views of 160 x 120 px of a demo-preset
capture. A short fit grows from so few in the wrong places (2000 iterations: 32.5 dB held-out
against 35.6 from the scene's own 6,000 points). The points' depths carry more than the points:

* each view's points in front of it are projected, and a Delaunay triangulation of their image
  positions interpolates inverse depth (perspective-correct) on a grid of pixels, at most
  GRID_CELLS along the longer side; a triangle whose corners' depths differ by more than
  MAX_JUMP of the nearest is a depth edge, not a surface, and is left empty;
* a grid pixel's 3D point is kept when one of the view's pose neighbours sees it within AGREE
  (relative) of its own interpolated depth there: a triangle spanning a look-alike mismatch
  rarely agrees with another view's;
* at most BUDGET points (a seeded sample), coloured by the view's pixel.

Measured (README, "why a triangulated start stays behind" and the row after it): on that capture
716 + 9,236 points, the added ones a median 0.018 from the true surface (the triangulated ones
0.026); held-out PSNR after 2000 iterations 33.29 dB against 33.58 without them, and over two
other triangulations +0.60 and -0.32 dB: about nothing on average there, where look-alike
matches are the trouble. On the sparser seed-5 capture (183 points) +0.91 and +0.88 dB.
"""

from __future__ import annotations

import math

import numpy as np

from genls_cli.scenes.camera import Camera, view_pairs

GRID_CELLS = 160  # grid pixels along a view's longer side ...
MIN_STRIDE = 4  # ... at least this many pixels apart
MAX_JUMP = 0.15  # a triangle whose corner depths differ by more than this share is a depth edge
AGREE = 0.03  # a neighbour's depth must agree this closely (relative)
NEIGHBOURS = 10  # views checked against each view: the nearest by pose, facing the same way
BUDGET = 20_000  # points added at most


def depth_fill(cameras: list[Camera], xyz: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points between ``xyz`` (P, 3) seen from ``cameras``: (M, 3) float32 and their colours
    (M, 3) float32 in [0, 1]; M = 0 when the views agree nowhere (or fewer than 2 views)."""
    empty = np.zeros((0, 3), np.float32)
    if len(cameras) < 2 or len(xyz) < 3:
        return empty, empty
    points = np.asarray(xyz, np.float64)
    grids = [_Grid(cam) for cam in cameras]
    maps = [g.depths(points) for g in grids]
    neighbours: list[list[int]] = [[] for _ in cameras]
    for i, j in view_pairs(cameras, NEIGHBOURS):
        neighbours[i].append(j)
        neighbours[j].append(i)
    out, colours = [], []
    for i, grid in enumerate(grids):
        rows, cols = np.nonzero(np.isfinite(maps[i]))
        if not len(rows):
            continue
        world = grid.back_project(rows, cols, maps[i][rows, cols])
        agreed = np.zeros(len(world), bool)
        for j in neighbours[i]:
            agreed |= grids[j].agrees(world, maps[j])
        if agreed.any():
            image = grid.cam.load_image()
            out.append(world[agreed])
            colours.append(image[grid.ys[rows[agreed]], grid.xs[cols[agreed]]])
    if not out:
        return empty, empty
    pts, cols_ = np.concatenate(out).astype(np.float32), np.concatenate(colours).astype(np.float32)
    if len(pts) > BUDGET:
        keep = np.sort(np.random.default_rng(seed).choice(len(pts), BUDGET, replace=False))
        pts, cols_ = pts[keep], cols_[keep]
    return pts, cols_


class _Grid:
    """One view's grid of pixels (centres at integer pixel + 0.5, the cameras' convention)."""

    def __init__(self, cam: Camera):
        self.cam = cam
        self.stride = max(MIN_STRIDE, math.ceil(max(cam.width, cam.height) / GRID_CELLS))
        self.offset = self.stride // 2
        self.xs = np.arange(self.offset, cam.width, self.stride)  # pixel columns of the grid
        self.ys = np.arange(self.offset, cam.height, self.stride)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P, 2) image positions and (P,) depths of world ``points``."""
        cam = self.cam
        p = points @ cam.viewmat[:3, :3].T + cam.viewmat[:3, 3]
        z = p[:, 2]
        uv = p[:, :2] / np.where(z > 0, z, 1.0)[:, None] @ cam.K[:2, :2].T + cam.K[:2, 2]
        return uv, z

    def depths(self, points: np.ndarray) -> np.ndarray:
        """(rows, cols) depths interpolated between the ``points`` this view sees; NaN outside
        their triangulation and on depth edges."""
        from scipy.spatial import Delaunay, QhullError

        cam = self.cam
        out = np.full((len(self.ys), len(self.xs)), np.nan)
        uv, z = self.project(points)
        seen = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        uv, z = uv[seen], z[seen]
        if len(z) < 3:
            return out
        try:
            tri = Delaunay(uv)
        except QhullError:  # all on a line: no surface to interpolate
            return out
        corner = z[tri.simplices]
        surface = (corner.max(1) - corner.min(1)) <= MAX_JUMP * corner.min(1)
        gx, gy = np.meshgrid(self.xs + 0.5, self.ys + 0.5)
        q = np.stack([gx.ravel(), gy.ravel()], 1)
        simplex = tri.find_simplex(q)
        inside = simplex >= 0
        inside[inside] = surface[simplex[inside]]
        s = simplex[inside]
        t = tri.transform[s]
        b = np.einsum("nij,nj->ni", t[:, :2], q[inside] - t[:, 2])
        bary = np.concatenate([b, 1.0 - b.sum(1, keepdims=True)], 1)
        flat = out.ravel()
        flat[np.flatnonzero(inside)] = 1.0 / (bary / corner[s]).sum(1)
        return out

    def back_project(self, rows: np.ndarray, cols: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """World points at the grid pixels (rows, cols) at ``depth``."""
        cam = self.cam
        pix = np.stack([self.xs[cols] + 0.5, self.ys[rows] + 0.5, np.ones(len(rows))], 1)
        in_cam = (pix @ np.linalg.inv(cam.K).T) * depth[:, None]
        R, t = cam.viewmat[:3, :3], cam.viewmat[:3, 3]
        return (in_cam - t) @ R

    def agrees(self, points: np.ndarray, depths: np.ndarray) -> np.ndarray:
        """Which world ``points`` this view sees at its own interpolated ``depths`` (within AGREE)."""
        uv, z = self.project(points)
        col = np.round((uv[:, 0] - 0.5 - self.offset) / self.stride).astype(np.int64)
        row = np.round((uv[:, 1] - 0.5 - self.offset) / self.stride).astype(np.int64)
        ok = (z > 1e-6) & (col >= 0) & (col < len(self.xs)) & (row >= 0) & (row < len(self.ys))
        out = np.zeros(len(points), bool)
        d = depths[row[ok], col[ok]]
        out[ok] = np.abs(d - z[ok]) <= AGREE * z[ok]  # NaN (no surface there) compares False
        return out
