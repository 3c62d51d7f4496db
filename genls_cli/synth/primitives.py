"""Shapes with closed-form ray intersection, vectorised over rays with numpy.

World axes: z up, the table top is the plane z = 0. Every shape answers
``intersect(o, d) -> (t, n)`` for ray origins ``o`` (N, 3) and directions ``d`` (N, 3), which need
not be unit length: ``t`` (N,) is the ray parameter of the nearest hit with ``t > T_MIN`` (``inf``
where the ray misses) and ``n`` (N, 3) the unit outward normal there (zeros on a miss). With the
direction of a pixel written as ``R^T (x, y, 1)`` in camera coordinates, ``t`` is the pixel's
z-depth.

Shapes are placed by ``moved(offset, yaw)``: rotate about the vertical axis through the origin by
``yaw`` radians, then translate, which is how object templates built around their own origin are
put on the table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

T_MIN = 1e-6


def rot_z(yaw: float) -> np.ndarray:
    """Rotation about +z by ``yaw`` radians (maps local to world)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _move_point(p: np.ndarray, offset, yaw: float) -> np.ndarray:
    return rot_z(yaw) @ np.asarray(p, np.float64) + np.asarray(offset, np.float64)


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(norm, 1e-300)


@dataclass
class Sphere:
    center: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, np.float64)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        oc = o - self.center
        a = np.einsum("ij,ij->i", d, d)
        half_b = np.einsum("ij,ij->i", oc, d)
        c = np.einsum("ij,ij->i", oc, oc) - self.radius * self.radius
        disc = half_b * half_b - a * c
        with np.errstate(invalid="ignore"):
            root = np.sqrt(disc)  # nan where the ray misses; comparisons below are then False
        near = (-half_b - root) / a
        far = (-half_b + root) / a
        t = np.where(near > T_MIN, near, np.where(far > T_MIN, far, np.inf))
        hit = np.isfinite(t)
        n = np.zeros_like(d)
        n[hit] = (oc[hit] + t[hit, None] * d[hit]) / self.radius
        return t, n

    def bound(self) -> tuple[np.ndarray, float]:
        return self.center, float(self.radius)

    def moved(self, offset, yaw: float = 0.0) -> Sphere:
        return Sphere(_move_point(self.center, offset, yaw), self.radius)


@dataclass
class Box:
    """An axis-aligned box in its own frame, turned by ``yaw`` about the vertical axis."""

    center: np.ndarray
    half: np.ndarray  # half extents along the box's own x, y, z
    yaw: float = 0.0

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, np.float64)
        self.half = np.asarray(self.half, np.float64)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R = rot_z(self.yaw)
        ol = (o - self.center) @ R  # row-vector form of R^T (o - c)
        dl = d @ R
        tiny = 1e-300
        dl_safe = np.where(np.abs(dl) < tiny, tiny, dl)  # a parallel ray: slab bounds at +-inf
        with np.errstate(over="ignore"):
            t1 = (-self.half - ol) / dl_safe
            t2 = (self.half - ol) / dl_safe
        t_in, t_out = np.minimum(t1, t2), np.maximum(t1, t2)
        near, far = t_in.max(axis=1), t_out.min(axis=1)
        hit = (far >= near) & (far > T_MIN)
        entering = near > T_MIN
        t = np.where(hit, np.where(entering, near, far), np.inf)
        axis = np.where(entering, t_in.argmax(axis=1), t_out.argmin(axis=1))
        rows = np.arange(len(d))
        sign = np.sign(dl_safe[rows, axis])
        nl = np.zeros_like(d)
        nl[rows, axis] = np.where(entering, -sign, sign)
        n = nl @ R.T
        n[~hit] = 0.0
        return t, n

    def bound(self) -> tuple[np.ndarray, float]:
        return self.center, float(np.linalg.norm(self.half))

    def moved(self, offset, yaw: float = 0.0) -> Box:
        return Box(_move_point(self.center, offset, yaw), self.half.copy(), self.yaw + yaw)


@dataclass
class Frustum:
    """A capped cone frustum standing on ``base`` with its axis along +z.

    Radius ``r0`` at the bottom cap, ``r1`` at the top cap (``height`` above); ``r0 == r1`` is a
    capped cylinder, ``r1 == 0`` a cone.
    """

    base: np.ndarray
    height: float
    r0: float
    r1: float

    def __post_init__(self) -> None:
        self.base = np.asarray(self.base, np.float64)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rel = o - self.base
        x, y, z = rel[:, 0], rel[:, 1], rel[:, 2]
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        h, r0, r1 = self.height, self.r0, self.r1
        k = (r1 - r0) / h  # radius grows by k per unit height
        rz = r0 + k * z
        # side: (x + t dx)^2 + (y + t dy)^2 = (r0 + k (z + t dz))^2
        a = dx * dx + dy * dy - (k * dz) ** 2
        b = 2.0 * (x * dx + y * dy - k * dz * rz)
        c = x * x + y * y - rz * rz
        t = np.full(len(d), np.inf)
        part = np.zeros(len(d), np.int8)  # 1 side, 2 bottom cap, 3 top cap
        with np.errstate(divide="ignore", invalid="ignore"):
            quadratic = np.abs(a) > 1e-12 * np.einsum("ij,ij->i", d, d)
            root = np.sqrt(b * b - 4.0 * a * c)
            roots = (
                np.where(quadratic, (-b - root) / (2.0 * a), -c / b),
                np.where(quadratic, (-b + root) / (2.0 * a), np.inf),
            )
            for tr in roots:
                zr = z + tr * dz
                ok = (tr > T_MIN) & (zr >= 0.0) & (zr <= h) & (r0 + k * zr >= 0.0) & (tr < t)
                t = np.where(ok, tr, t)
                part = np.where(ok, 1, part)
            for z_cap, r_cap, code in ((0.0, r0, 2), (h, r1, 3)):
                tc = (z_cap - z) / dz
                px, py = x + tc * dx, y + tc * dy
                ok = np.isfinite(tc) & (tc > T_MIN) & (px * px + py * py <= r_cap * r_cap) & (tc < t)
                t = np.where(ok, tc, t)
                part = np.where(ok, code, part)
        hit = part > 0
        p = rel[hit] + t[hit, None] * d[hit]
        side = np.stack([p[:, 0], p[:, 1], -k * (r0 + k * p[:, 2])], axis=1)
        ph = part[hit]
        nh = np.where((ph == 1)[:, None], side, 0.0)
        nh[ph == 2] = (0.0, 0.0, -1.0)
        nh[ph == 3] = (0.0, 0.0, 1.0)
        n = np.zeros_like(d)
        n[hit] = _unit(nh)
        return t, n

    def bound(self) -> tuple[np.ndarray, float]:
        center = self.base + np.array([0.0, 0.0, 0.5 * self.height])
        return center, float(np.hypot(0.5 * self.height, max(self.r0, self.r1)))

    def moved(self, offset, yaw: float = 0.0) -> Frustum:
        return Frustum(_move_point(self.base, offset, yaw), self.height, self.r0, self.r1)


@dataclass
class Ground:
    """The table top: the rectangle |x| <= half_x, |y| <= half_y of the plane z = 0, seen from above."""

    half_x: float
    half_y: float

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[:, 2] / d[:, 2]
            px, py = o[:, 0] + t * d[:, 0], o[:, 1] + t * d[:, 1]
            hit = np.isfinite(t) & (t > T_MIN) & (np.abs(px) <= self.half_x) & (np.abs(py) <= self.half_y)
        t = np.where(hit, t, np.inf)
        n = np.zeros_like(d)
        n[hit, 2] = 1.0
        return t, n


Shape = Sphere | Box | Frustum


def horizontal_reach(shape: Shape) -> float:
    """Largest horizontal distance from the vertical axis through the origin that ``shape`` reaches."""
    if isinstance(shape, Sphere):
        return float(np.hypot(*shape.center[:2]) + shape.radius)
    if isinstance(shape, Box):
        return float(np.hypot(*shape.center[:2]) + np.hypot(*shape.half[:2]))
    return float(np.hypot(*shape.base[:2]) + max(shape.r0, shape.r1))


def top(shape: Shape) -> float:
    """Highest z the shape reaches."""
    if isinstance(shape, Sphere):
        return float(shape.center[2] + shape.radius)
    if isinstance(shape, Box):
        return float(shape.center[2] + shape.half[2])
    return float(shape.base[2] + shape.height)
