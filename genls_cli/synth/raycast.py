"""The analytic ray caster: a scene of named objects, rays, shading, one rendered view.

This is deliberately independent of the Gaussian rasterizer: every pixel is the exact nearest
surface of closed-form shapes, so images rendered here can test the rasterizer and the fitting.

Hierarchy. Each :class:`SceneObject` is made of one or more :class:`Part` s (each a list of
shapes with their textures) and may belong to a :class:`Group`. The three levels are

* ``s``: parts; an object without named parts is its own single s entity;
* ``m``: objects;
* ``l``: groups; an object in no group is its own l entity.

Entity ids of a level index ``SynthScene.levels()[level]``; -1 is the table or the background.

Shading is view independent: albedo x (ambient + diffuse x max(0, n . light)), and on the table a
soft blob shadow under each object, cast along the light direction. Rays that hit nothing get the
constant background colour.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from genls_cli.synth.primitives import Ground, Shape
from genls_cli.synth.textures import Texture

MISS = -2  # shape index of a ray that hits nothing
TABLE = -1  # shape index of a ray that hits the table


@dataclass
class Part:
    name: str
    shapes: list[tuple[Shape, Texture]]


@dataclass
class SceneObject:
    name: str
    parts: list[Part]
    has_parts: bool = False  # False: one implicit part named like the object
    group: str | None = None
    kind: str = ""
    color: str = ""

    def bound(self) -> tuple[np.ndarray, float]:
        """A sphere around all shapes of the object (for culling rays)."""
        bounds = [s.bound() for p in self.parts for s, _ in p.shapes]
        lo = np.min([c - r for c, r in bounds], axis=0)
        hi = np.max([c + r for c, r in bounds], axis=0)
        center = 0.5 * (lo + hi)
        radius = max(float(np.linalg.norm(c - center)) + r for c, r in bounds)
        return center, radius


@dataclass
class Group:
    name: str
    members: list[str]  # object names


@dataclass
class View:
    """A pinhole camera: world-to-camera ``viewmat`` (OpenCV axes) and intrinsics ``K``."""

    name: str
    viewmat: np.ndarray
    K: np.ndarray
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:
        return -self.viewmat[:3, :3].T @ self.viewmat[:3, 3]

    def rays(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World rays through pixel coordinates (u, v) (pixel centre of (i, j) is (j+.5, i+.5)).

        Directions have camera-space z = 1, so a hit's ray parameter is its z-depth.
        """
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        d_cam = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u, dtype=np.float64)], axis=-1)
        d = d_cam.reshape(-1, 3) @ self.viewmat[:3, :3]  # row form of R^T d_cam
        o = np.broadcast_to(self.center, d.shape)
        return o, d


@dataclass
class Lighting:
    direction: np.ndarray = field(default_factory=lambda: np.array([0.45, 0.3, 0.84]))  # towards the light
    ambient: float = 0.35
    diffuse: float = 0.65
    shadow: float = 0.4  # darkening at the centre of a blob shadow

    def __post_init__(self) -> None:
        d = np.asarray(self.direction, np.float64)
        self.direction = d / np.linalg.norm(d)


@dataclass
class SynthScene:
    objects: list[SceneObject]
    groups: list[Group] = field(default_factory=list)
    ground: Ground | None = None
    ground_texture: Texture | None = None
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lighting: Lighting = field(default_factory=Lighting)

    def __post_init__(self) -> None:
        self._index()

    # ------------------------------------------------------------------ hierarchy
    def _index(self) -> None:
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise ValueError(f"object names are not distinct: {names}")
        group_of = {}
        for g in self.groups:
            for member in g.members:
                if member not in names:
                    raise ValueError(f"group {g.name!r} names an unknown object {member!r}")
                group_of[member] = g.name
        for o in self.objects:
            o.group = group_of.get(o.name)
        s_names: list[str] = []
        l_names: list[str] = []
        self.shapes: list[tuple[Shape, Texture]] = []
        shape_ids = []  # per shape: (s, m, l)
        self.object_levels = []  # per object: (list of s ids, m id, l id)
        for m_id, obj in enumerate(self.objects):
            l_name = obj.group or obj.name
            if l_name not in l_names:
                l_names.append(l_name)
            l_id = l_names.index(l_name)
            s_ids = []
            for part in obj.parts:
                s_ids.append(len(s_names))
                s_names.append(part.name if obj.has_parts else obj.name)
                for shape, tex in part.shapes:
                    self.shapes.append((shape, tex))
                    shape_ids.append((s_ids[-1], m_id, l_id))
            self.object_levels.append((s_ids, m_id, l_id))
        self._levels = {"s": s_names, "m": names, "l": l_names}
        for level, ls in self._levels.items():
            if len(set(ls)) != len(ls):
                raise ValueError(f"level {level} names are not distinct: {ls}")
        # a name on several levels must mean the same pixels (the object itself)
        owner: dict[str, set] = {}
        for m_id, (s_ids, _, l_id) in enumerate(self.object_levels):
            obj = self.objects[m_id]
            for s in s_ids:
                owner.setdefault(s_names[s], set()).add(("s", s) if obj.has_parts else ("m", m_id))
            owner.setdefault(obj.name, set()).add(("m", m_id))
            owner.setdefault(l_names[l_id], set()).add(("l", l_id) if obj.group else ("m", m_id))
        clash = [n for n, who in owner.items() if len(who) > 1]
        if clash:
            raise ValueError(f"names used for different entities on different levels: {clash}")
        # level ids per shape; row len(shapes) (= index -1) and MISS map to -1
        table = np.array(shape_ids + [(-1, -1, -1), (-1, -1, -1)], np.int32).reshape(-1, 3)
        self._shape_level_ids = table
        self._object_of_shape = np.array([ids[1] for ids in shape_ids], np.int64)
        self._object_bounds = [o.bound() for o in self.objects]

    def levels(self) -> dict[str, list[str]]:
        """id -> name for each level s, m, l."""
        return {k: list(v) for k, v in self._levels.items()}

    def level_ids(self, shape_index: np.ndarray) -> np.ndarray:
        """(3, ...) int32 entity ids of levels s, m, l for shape indices (TABLE/MISS -> -1)."""
        idx = np.where(shape_index < 0, len(self.shapes), shape_index)
        return np.moveaxis(self._shape_level_ids[idx], -1, 0)

    # ------------------------------------------------------------------ rays
    def cast(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest hit of each ray: (t (N,), shape index (N,), unit normal (N, 3)).

        The shape index is a position in ``self.shapes``, TABLE for the table and MISS (t = inf)
        for a ray that hits nothing.
        """
        o = np.ascontiguousarray(np.broadcast_to(o, d.shape), np.float64)
        d = np.ascontiguousarray(d, np.float64)
        n_rays = len(d)
        t_best = np.full(n_rays, np.inf)
        index = np.full(n_rays, MISS, np.int64)
        normal = np.zeros((n_rays, 3))
        if self.ground is not None:
            t, n = self.ground.intersect(o, d)
            hit = np.isfinite(t)
            t_best[hit], index[hit], normal[hit] = t[hit], TABLE, n[hit]
        first = 0
        for obj, (center, radius) in zip(self.objects, self._object_bounds):
            count = sum(len(p.shapes) for p in obj.parts)
            sel = _rays_near_sphere(o, d, center, radius)
            if len(sel):
                os_, ds = o[sel], d[sel]
                for k in range(first, first + count):
                    t, n = self.shapes[k][0].intersect(os_, ds)
                    better = t < t_best[sel]
                    rows = sel[better]
                    t_best[rows], index[rows], normal[rows] = t[better], k, n[better]
            first += count
        return t_best, index, normal

    def shade(self, points: np.ndarray, index: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """Colour (N, 3) of hits at ``points`` with shape ``index`` and ``normal``."""
        light = self.lighting
        rgb = np.empty((len(index), 3))
        rgb[:] = self.background
        order = np.argsort(index, kind="stable")
        keys, starts = np.unique(index[order], return_index=True)
        ends = np.append(starts[1:], len(order))
        for key, a, b in zip(keys, starts, ends):
            if key == MISS:
                continue
            rows = order[a:b]
            p = points[rows]
            if key == TABLE:
                tex = self.ground_texture
                albedo = tex.albedo(p) if tex is not None else np.full((len(rows), 3), 0.6)
                albedo = albedo * self._table_shadow(p)[:, None]
            else:
                albedo = self.shapes[key][1].albedo(p)
            lambert = np.maximum(normal[rows] @ light.direction, 0.0)
            rgb[rows] = albedo * (light.ambient + light.diffuse * lambert)[:, None]
        return np.clip(rgb, 0.0, 1.0)

    def _table_shadow(self, p: np.ndarray) -> np.ndarray:
        """Soft blob shadows: a Gaussian falloff around each object's centre projected along the light."""
        light = self.lighting
        factor = np.ones(len(p))
        if light.shadow <= 0:
            return factor
        slope = light.direction[:2] / max(light.direction[2], 1e-3)
        for center, radius in self._object_bounds:
            footprint = 0.8 * radius
            shadow_xy = center[:2] - slope * center[2]
            d2 = ((p[:, :2] - shadow_xy) ** 2).sum(axis=1)
            factor *= 1.0 - light.shadow * np.exp(-d2 / (footprint * footprint))
        return factor

    # ------------------------------------------------------------------ images
    def render(self, view: View, samples: int = 2, rng: np.random.Generator | None = None) -> Rendering:
        """Render one view: anti-aliased colour and pixel-centre ground truth.

        ``samples`` x ``samples`` jittered rays per pixel (stratified in the pixel, one random
        offset per stratum from ``rng``) are averaged for the image; ids, depth, hit points and
        their colour come from the single ray through each pixel centre.
        """
        h, w = view.height, view.width
        ii, jj = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
        # pixel-centre rays: ground truth
        o, d = view.rays(jj + 0.5, ii + 0.5)
        t, index, normal = self.cast(o, d)
        hit = index != MISS
        points = np.full(d.shape, np.nan)
        points[hit] = o[hit] + t[hit, None] * d[hit]
        centre_rgb = self.shade(points, index, normal)
        ids = self.level_ids(index.reshape(h, w))
        depth = np.where(hit, t, np.inf).reshape(h, w).astype(np.float32)
        # supersampled colour
        if samples <= 1:
            image = centre_rgb.reshape(h, w, 3)
        else:
            rng = rng if rng is not None else np.random.default_rng(0)
            acc = np.zeros((h * w, 3))
            for sy in range(samples):
                for sx in range(samples):
                    ju = (sx + rng.random((h, w))) / samples
                    jv = (sy + rng.random((h, w))) / samples
                    o, d = view.rays(jj + ju, ii + jv)
                    t_s, index_s, normal_s = self.cast(o, d)
                    p = np.where(np.isfinite(t_s)[:, None], o + np.where(np.isfinite(t_s), t_s, 0.0)[:, None] * d, 0.0)
                    acc += self.shade(p, index_s, normal_s)
            image = (acc / (samples * samples)).reshape(h, w, 3)
        return Rendering(
            image.astype(np.float32),
            ids,
            depth,
            points.reshape(h, w, 3),
            centre_rgb.reshape(h, w, 3).astype(np.float32),
        )


@dataclass
class Rendering:
    image: np.ndarray  # (H, W, 3) float32 in [0, 1], supersampled
    ids: np.ndarray  # (3, H, W) int32: entity ids of levels s, m, l at the pixel centre, -1 = none
    depth: np.ndarray  # (H, W) float32 z-depth of the pixel-centre hit, inf where nothing is hit
    points: np.ndarray  # (H, W, 3) world point of the pixel-centre hit, nan where nothing is hit
    centre_rgb: np.ndarray  # (H, W, 3) float32 shaded colour of the pixel-centre hit


def _rays_near_sphere(o: np.ndarray, d: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """Indices of rays that pass within ``radius`` of ``center`` ahead of their origin."""
    oc = center - o
    along = np.einsum("ij,ij->i", oc, d)
    dd = np.einsum("ij,ij->i", d, d)
    miss2 = np.einsum("ij,ij->i", oc, oc) - along * along / dd
    outside = np.einsum("ij,ij->i", oc, oc) > radius * radius
    keep = (miss2 <= radius * radius) & ((along > 0) | ~outside)
    return np.nonzero(keep)[0]
