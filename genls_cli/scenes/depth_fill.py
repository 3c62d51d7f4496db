"""A cleaner, denser start from triangulated points (docs/design.md, "Cameras and scenes"):
outliers dropped, then each training view's depth interpolated between the points it sees,
extended beyond them where they lie on a plane, and back-projected where another view agrees.

A triangulation with the poses fixed (:func:`genls_cli.scenes.points.triangulate`) is sparse
where the texture has few corners and wrong where it repeats: 716 points on the 24 views of
160 x 120 px of a demo-preset capture (seed 4), 211 of them over 0.1 from any surface
(look-alike matches on its checkered floor), covering 56% of what the held-out views show. A
short fit grows slowly into what its start leaves empty (2000 iterations: 33.3 dB held-out
against 35.6 from the scene's own 6,000 points).

* :func:`drop_outliers`: in each view, a point's Delaunay neighbours (among the points' image
  positions) predict its inverse depth, by the plane through them where they lie on one (within
  EXTEND_FIT), else by their median; a point off by more than OUTLIER in the median view that
  sees it is dropped, in rounds. On that capture none of the 211 is kept, and 406 of the 459
  points within 0.05 of a surface are.
* :func:`depth_fill`: each view's points in front of it are projected, and a Delaunay
  triangulation of their image positions interpolates inverse depth (perspective-correct) on a
  grid of pixels, at most GRID_CELLS along the longer side; a triangle whose corners' depths
  differ by more than MAX_JUMP of the nearest is a depth edge, not a surface, and is left empty.
  Beyond the points, where their EXTEND_K nearest lie on a plane, the plane goes on. No depth
  where the photo's alpha is under OPAQUE.
* a grid pixel's 3D point is kept when one of the view's pose neighbours sees it within AGREE
  (relative) of its own depth there: a triangle spanning a look-alike mismatch rarely agrees
  with another view's; at most BUDGET points (a seeded sample), coloured by the view's pixel.

Measured (README, "outliers dropped, planes extended"): on that capture 431 points kept and
17,901 added, covering 87% of the held-out views; 34.69 dB after 2000 iterations (33.29 with
the interpolation alone, 33.53 with the extension but no outliers dropped).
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
OUTLIER = 0.05  # a triangulated point this far (relative depth) from its image neighbours is dropped
OUTLIER_ROUNDS = 10
EXTEND_K = 16  # beyond the points a view sees: the plane through this many nearest of them ...
EXTEND_FIT = 0.01  # ... where they lie on one within this (RMS of inverse depth, relative)
OPAQUE = 0.5  # no points where the photo's alpha is below this


def drop_outliers(cameras: list[Camera], xyz: np.ndarray) -> np.ndarray:
    """Which of the triangulated points ``xyz`` (P, 3) to keep, (P,) bool: a point is dropped
    when, in the median view that sees it, its depth differs by more than OUTLIER (relative) from
    what its neighbours in the view's Delaunay triangulation of the points predict (the plane
    through them, or their median beside a depth edge: :func:`_depth_deviation`). A
    look-alike match, on a surface with a repeating texture, triangulates in front of or behind
    it: a spike among its neighbours. Rounds repeat on the points kept (a spike next to another
    hides), at most OUTLIER_ROUNDS."""
    points = np.asarray(xyz, np.float64)
    keep = np.ones(len(points), bool)
    grids = [_Grid(cam) for cam in cameras]
    for _ in range(OUTLIER_ROUNDS):
        off = _depth_deviation(grids, points, keep)
        bad = keep & (off > OUTLIER)
        if not bad.any():
            break
        keep &= ~bad
    return keep


def _depth_deviation(grids: list[_Grid], points: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Per point, the median over the views that see it (with at least 3 Delaunay neighbours
    among the kept points) of |depth x predicted inverse depth - 1|; 0 where none does. The
    prediction is the plane through the neighbours (inverse depth affine in the image) where
    they lie on one within EXTEND_FIT, else their median (beside a depth edge)."""
    from scipy.spatial import Delaunay, QhullError

    values, owners = [], []
    for grid in grids:
        uv, z, seen = grid.visible(points)
        idx = np.flatnonzero(seen & keep)
        if len(idx) < 4:
            continue
        try:
            indptr, neighbours = Delaunay(uv[idx]).vertex_neighbor_vertices
        except QhullError:  # all on a line
            continue
        uv, inverse = uv[idx], 1.0 / z[idx]
        counts = np.diff(indptr)
        enough = np.flatnonzero(counts >= 3)
        predicted = _segment_median(inverse[neighbours], indptr[:-1][enough], counts[enough])
        owner = np.repeat(np.arange(len(idx)), counts)
        plane, misfit = _plane_fit(uv, uv[neighbours], inverse[neighbours], owner)
        flat = misfit[enough] <= EXTEND_FIT
        predicted[flat] = plane[enough][flat]
        values.append(np.abs(predicted / inverse[enough] - 1.0))
        owners.append(idx[enough])
    out = np.zeros(len(points))
    if values:
        who, value = np.concatenate(owners), np.concatenate(values)
        order = np.argsort(who, kind="stable")
        who, value = who[order], value[order]
        ids, starts, counts = np.unique(who, return_index=True, return_counts=True)
        out[ids] = _segment_median(value, starts, counts)
    return out


def _plane_fit(centres: np.ndarray, uv: np.ndarray, inverse: np.ndarray, owner: np.ndarray):
    """Least-squares planes of inverse depth (affine in the image, as on a plane in the world)
    through groups of points: group g holds the points with ``owner == g`` (image positions
    ``uv``, inverse depths ``inverse``). Returns each plane's inverse depth at ``centres[g]``,
    and the group's RMS misfit relative to its mean inverse depth (inf under 3 points, or where
    the plane is not positive there)."""
    n = len(centres)
    counts = np.bincount(owner, minlength=n)
    d = uv - centres[owner]
    scale = np.sqrt(np.bincount(owner, (d**2).sum(1), n) / np.maximum(counts, 1)) + 1e-12
    d = d / scale[owner][:, None]  # conditioning: unit RMS distance about each centre
    a = np.concatenate([d, np.ones((len(d), 1))], 1)  # plane: w = a0 du + a1 dv + a2
    normal = np.zeros((n, 3, 3))
    rhs = np.zeros((n, 3))
    for r in range(3):
        rhs[:, r] = np.bincount(owner, a[:, r] * inverse, n)
        for c in range(3):
            normal[:, r, c] = np.bincount(owner, a[:, r] * a[:, c], n)
    coef = np.linalg.solve(normal + 1e-9 * np.eye(3), rhs[:, :, None])[:, :, 0]
    residual = (a * coef[owner]).sum(1) - inverse
    mean = np.bincount(owner, inverse, n) / np.maximum(counts, 1)
    misfit = np.sqrt(np.bincount(owner, residual**2, n) / np.maximum(counts, 1)) / np.maximum(mean, 1e-30)
    misfit[(counts < 3) | ~np.isfinite(coef[:, 2]) | (coef[:, 2] <= 0)] = np.inf
    return coef[:, 2], misfit


def _segment_median(values: np.ndarray, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """The median of each segment ``values[starts[k]:starts[k] + counts[k]]`` (counts >= 1,
    segments in order and disjoint)."""
    first = np.cumsum(counts) - counts  # where each segment starts once they are packed
    at = np.repeat(starts - first, counts) + np.arange(counts.sum())
    segment = np.repeat(np.arange(len(counts)), counts)
    ordered = values[at][np.lexsort((values[at], segment))]
    return 0.5 * (ordered[first + (counts - 1) // 2] + ordered[first + counts // 2])


def depth_fill(cameras: list[Camera], xyz: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points between ``xyz`` (P, 3) seen from ``cameras``: (M, 3) float32 and their colours
    (M, 3) float32 in [0, 1]; M = 0 when the views agree nowhere (or fewer than 2 views)."""
    empty = np.zeros((0, 3), np.float32)
    if len(cameras) < 2 or len(xyz) < 3:
        return empty, empty
    points = np.asarray(xyz, np.float64)
    grids = [_Grid(cam) for cam in cameras]
    for grid in grids:
        grid.load()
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
        out.append(world[agreed])
        colours.append(grid.colours[rows[agreed], cols[agreed]])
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
        self.colours = np.zeros((len(self.ys), len(self.xs), 3), np.float32)
        self.opaque = np.ones((len(self.ys), len(self.xs)), bool)

    def load(self) -> None:
        """The photo's colours at the grid pixels, and where it is opaque (alpha at least OPAQUE)."""
        image, clear = self.cam.load_transparency()
        at = np.ix_(self.ys, self.xs)
        self.colours = image[at]
        self.opaque = clear[:, :, 0][at] <= 1.0 - OPAQUE

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P, 2) image positions and (P,) depths of world ``points``."""
        cam = self.cam
        p = points @ cam.viewmat[:3, :3].T + cam.viewmat[:3, 3]
        z = p[:, 2]
        uv = p[:, :2] / np.where(z > 0, z, 1.0)[:, None] @ cam.K[:2, :2].T + cam.K[:2, 2]
        return uv, z

    def visible(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`project` and which points are in front of the camera and inside the image."""
        cam = self.cam
        uv, z = self.project(points)
        seen = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        return uv, z, seen

    def depths(self, points: np.ndarray) -> np.ndarray:
        """(rows, cols) depths interpolated between the ``points`` this view sees, and extended
        beyond them where their nearest lie on a plane; NaN elsewhere, on depth edges and where
        the photo is transparent."""
        from scipy.spatial import Delaunay, QhullError

        out = np.full((len(self.ys), len(self.xs)), np.nan)
        uv, z, seen = self.visible(points)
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
        flat = out.ravel()
        beyond = np.flatnonzero(~inside)
        inside[inside] = surface[simplex[inside]]
        s = simplex[inside]
        t = tri.transform[s]
        b = np.einsum("nij,nj->ni", t[:, :2], q[inside] - t[:, 2])
        bary = np.concatenate([b, 1.0 - b.sum(1, keepdims=True)], 1)
        flat[np.flatnonzero(inside)] = 1.0 / (bary / corner[s]).sum(1)
        if len(beyond) and len(z) >= EXTEND_K:
            flat[beyond] = _extend(uv, z, q[beyond])
        out[~self.opaque] = np.nan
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


def _extend(uv: np.ndarray, z: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Depths at image positions ``q`` (Q, 2) outside the hull of the points at ``uv`` (P, 2)
    with depths ``z``: inverse depth is affine in the image on a plane, so the least-squares
    affine fit to the EXTEND_K nearest points, where they fit it within EXTEND_FIT (RMS, relative)
    and it stays between half the nearest and twice the farthest depth; NaN elsewhere."""
    from scipy.spatial import cKDTree

    _, near = cKDTree(uv).query(q, k=EXTEND_K)
    near = near.ravel()
    owner = np.repeat(np.arange(len(q)), EXTEND_K)
    at, misfit = _plane_fit(q, uv[near], 1.0 / z[near], owner)
    ok = (misfit <= EXTEND_FIT) & (at >= 0.5 / z.max()) & (at <= 2.0 / z.min())
    return np.where(ok, 1.0 / np.where(ok, at, 1.0), np.nan)
