"""Where fit-rgb's Gaussians start: the scene's points, points triangulated from the known poses,
or random points in the region the cameras share (docs/design.md, "Cameras and scenes").

``initial_points(scene, cameras, start)`` returns a :class:`Start` that says which start was used:

* ``points``: the scene's own points (COLMAP points3D, a transforms.json ``ply_file_path``);
* ``triangulate``: COLMAP's way for known poses (``colmap point_triangulator``): SIFT features of
  the images as genls uses them (undistorted, resized), matches (all pairs for up to
  ``EXHAUSTIVE_MAX_VIEWS`` views, else each view with its ``POSE_NEIGHBOURS`` nearest views by
  pose), geometric verification, then triangulation with the poses and PINHOLE intrinsics held
  fixed. Only the cameras passed in (fit-rgb passes its training views) are used, so held-out
  views never leak into the start. Results are cached in :func:`cache_dir` (default
  ``~/.cache/genls/points``), never inside the scene folder;
* ``random``: uniform random points in the region the cameras share (:func:`in_region`);
* ``auto``: ``points`` if the scene has any, else ``triangulate``, else (too few points, or
  pycolmap unusable) ``random``, with the reason in :attr:`Start.note`.

:func:`random_in_frusta` is genls's earlier start (uniform along each camera's frustum between
0.05 and 2 scene radii), kept for benchmarks/bench_point_start.py to compare against.
"""

from __future__ import annotations

import hashlib
import math
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from genls_cli import choices
from genls_cli.errors import GenlsError
from genls_cli.formats.images import write_png
from genls_cli.scenes.camera import Camera, view_pairs

STARTS = tuple(s.value for s in choices.Start)
MIN_TRIANGULATED = 100  # fewer triangulated points than this is no start: fall back to random
EXHAUSTIVE_MAX_VIEWS = 30  # match all pairs up to this many views (435 pairs), else pose neighbours
POSE_NEIGHBOURS = 10  # views matched with each view when not exhaustive
REGION_FRACTION = 0.5  # a random point must be inside the frusta of at least this share of cameras
NEAR, FAR = 0.05, 2.0  # the region's depth range, in camera spreads (see :func:`camera_spread`)
CACHE_VERSION = 1

Log = Callable[[str], None]
StageProgress = Callable[[int, int, str], None]  # (stages done, stages, what runs now)
TRIANGULATION_STAGES = ("images", "SIFT features", "matching", "triangulation")


RESUMED = "the checkpoint's Gaussians"


@dataclass
class Start:
    points: np.ndarray  # (P, 3) float32
    colors: np.ndarray  # (P, 3) float32 in [0, 1]
    method: str  # "scene points", "triangulated", "random in region", "random in frusta"
    seconds: float = 0.0
    note: str = ""  # why ``auto`` fell back, or where a result came from ("cached")
    filled: int = 0  # of the points, those added between triangulated ones (genls_cli.scenes.depth_fill)
    dropped: int = 0  # triangulated points left out as outliers (depth_fill.drop_outliers)

    @classmethod
    def resumed(cls) -> Start:
        """The start of ``fit-rgb --resume``: one placeholder point that the checkpoint's Gaussians
        replace before the first iteration, so no triangulation runs for a start nobody uses."""
        return cls(np.zeros((1, 3), np.float32), np.full((1, 3), 0.5, np.float32), RESUMED)

    def describe(self) -> str:
        """One line for stderr and fit-rgb's --json: 'triangulated (12,345 points)'."""
        if self.method == RESUMED:
            return RESUMED
        found = f"{len(self.points) - self.filled:,} points"
        if self.dropped:
            found += f" after dropping {self.dropped:,} outliers"
        if self.filled:
            found += f", {self.filled:,} more between them"
        text = f"{self.method} ({found})"
        return f"{text}; {self.note}" if self.note else text


def initial_points(
    scene,
    cameras: list[Camera] | None = None,
    start: str = "auto",
    n: int = 100_000,
    seed: int = 0,
    threads: int | None = None,
    log: Log | None = None,
    progress: StageProgress | None = None,
) -> Start:
    """The start of ``scene`` for ``cameras`` (default: all of the scene's cameras).

    ``n`` is the number of random points (``random``, or ``auto`` falling back to it).
    ``threads`` caps the threads of feature extraction, matching and triangulation;
    ``progress`` hears a triangulation's stages (:func:`triangulate`).
    """
    if start not in STARTS:
        raise GenlsError(f"--start {start}: must be one of {', '.join(STARTS)}")
    cams = list(scene.cameras if cameras is None else cameras)
    t0 = time.perf_counter()
    if start in ("auto", "points") and len(scene.points):
        return Start(
            np.asarray(scene.points, np.float32),
            np.asarray(scene.colors, np.float32),
            "scene points",
            time.perf_counter() - t0,
        )
    if start == "points":
        raise GenlsError(f"--start points: {scene.root} has no 3D points (use --start triangulate or random)")
    note = ""
    if start in ("auto", "triangulate"):
        try:
            pts, cols, cached = triangulate(cams, threads=threads, log=log, progress=progress)
        except TriangulationError as e:
            if start == "triangulate":
                raise GenlsError(f"--start triangulate: {scene.root}: {e}") from None
            note = f"triangulation failed: {e}"
        else:
            if len(pts) >= MIN_TRIANGULATED:
                from genls_cli.scenes.depth_fill import depth_fill, drop_outliers

                keep = drop_outliers(cams, pts)
                pts, cols = pts[keep], cols[keep]
                more, more_cols = depth_fill(cams, pts, seed)
                return Start(
                    np.concatenate([pts, more]),
                    np.concatenate([cols, more_cols]),
                    "triangulated",
                    time.perf_counter() - t0,
                    "cached" if cached else "",
                    len(more),
                    int((~keep).sum()),
                )
            why = f"triangulation found {len(pts)} points, fewer than {MIN_TRIANGULATED}"
            if start == "triangulate":
                raise GenlsError(f"--start triangulate: {scene.root}: {why}")
            note = why
    pts, cols = in_region(cams, n, seed, bounds=scene.bounds, root=scene.root)
    return Start(pts, cols, "random in region", time.perf_counter() - t0, note)


# ---------------------------------------------------------------------------- random points


def camera_spread(cameras: list[Camera]) -> float:
    """The largest distance of a camera centre from the centres' mean (0 for one camera)."""
    centers = np.stack([c.center for c in cameras])
    return float(np.linalg.norm(centers - centers.mean(0), axis=1).max()) if len(centers) > 1 else 0.0


def _checked_spread(cameras: list[Camera], root) -> float:
    spread = camera_spread(cameras)
    if spread <= 1e-9:
        raise GenlsError(
            f"{root}: the scene has no 3D points and no bounds, and its cameras do not spread"
            " out enough to bound it; add points (COLMAP points3D) or bounds"
        )
    return spread


def region_views(
    cameras: list[Camera], pts: np.ndarray, near: float, far: float, chunk: int = 16_384
) -> tuple[np.ndarray, np.ndarray]:
    """For world points ``pts``: (how many cameras see each inside their frustum at a depth in
    [near, far], whether some camera has it inside its image nearer than ``near``).

    With P = K [R | t] and (u', v', z) = P (x, 1), a point is inside a camera's image when
    z > 0, 0 <= u' <= width z and 0 <= v' <= height z: one matrix product for all cameras."""
    P = np.stack([c.K @ c.viewmat[:3, :4] for c in cameras])  # (C, 3, 4)
    A = P[:, :, :3].reshape(-1, 3).T  # (3, 3C)
    b = P[:, :, 3].reshape(-1)
    size = np.array([[c.width, c.height] for c in cameras], np.float64)
    seen = np.zeros(len(pts), np.int32)
    too_near = np.zeros(len(pts), bool)
    for s in range(0, len(pts), chunk):
        q = (pts[s : s + chunk] @ A + b).reshape(-1, len(cameras), 3)
        z = q[:, :, 2]
        inside = (
            (z > 0)
            & (q[:, :, 0] >= 0)
            & (q[:, :, 0] <= size[:, 0] * z)
            & (q[:, :, 1] >= 0)
            & (q[:, :, 1] <= size[:, 1] * z)
        )
        seen[s : s + chunk] = (inside & (z >= near) & (z <= far)).sum(1)
        too_near[s : s + chunk] = (inside & (z < near)).any(1)
    return seen, too_near


def region_min_views(num_cameras: int) -> int:
    """The fewest cameras that must see a random point: REGION_FRACTION of them, at least 2
    (at most all of them)."""
    return min(num_cameras, max(2, math.ceil(REGION_FRACTION * num_cameras)))


def in_region(
    cameras: list[Camera], n: int, seed: int = 0, bounds=None, root="scene", batch: int = 65_536
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniformly distributed in the region the cameras share, random colours.

    The region (what tests/test_point_start.py checks): every point is inside the frustum of at
    least :func:`region_min_views` cameras at a depth between NEAR and FAR camera spreads, in
    front of no camera's near plane (no camera has it in its image nearer than NEAR spreads),
    and inside the scene's ``bounds`` when it has them. Points are drawn uniformly in the
    bounding box of the region (found from samples along the frusta) and kept when inside it.
    """
    spread = _checked_spread(cameras, root) if bounds is None else max(camera_spread(cameras), 1e-9)
    near, far = NEAR * spread, FAR * spread
    need = region_min_views(len(cameras))
    rng = np.random.default_rng(seed)
    if bounds is not None:
        lo, hi = (np.asarray(b, np.float64) for b in bounds)
    else:
        probe = _frusta_samples(cameras, 4 * batch, near, far, rng)
        seen, too_near = region_views(cameras, probe, near, far)
        probe = probe[(seen >= need) & ~too_near]
        if len(probe) == 0:
            raise GenlsError(
                f"{root}: the scene has no 3D points and no region that {need} of its "
                f"{len(cameras)} cameras see together; add points (COLMAP points3D) or bounds"
            )
        lo, hi = probe.min(0), probe.max(0)
    out, total, tries = [], 0, 0
    while total < n:
        cand = rng.uniform(lo, hi, size=(batch, 3))
        seen, too_near = region_views(cameras, cand, near, far)
        keep = cand[(seen >= need) & ~too_near]
        out.append(keep)
        total += len(keep)
        tries += 1
        if tries >= 200 and total < n:  # under 1 in ~13000 candidates fits: the region is a sliver
            if total == 0:
                raise GenlsError(
                    f"{root}: no point of the scene bounds is seen by {need} of its {len(cameras)} cameras"
                )
            break
    pts = np.concatenate(out)[:n]
    colors = rng.uniform(0, 1, size=(len(pts), 3))
    return pts.astype(np.float32), colors.astype(np.float32)


def _frusta_samples(cameras: list[Camera], n: int, near: float, far: float, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform in pixel position and depth in [near, far] along random cameras' frusta."""
    cam_idx = rng.integers(0, len(cameras), n)
    pts = np.empty((n, 3))
    for ci in np.unique(cam_idx):
        cam = cameras[ci]
        sel = np.nonzero(cam_idx == ci)[0]
        u = rng.uniform(0, cam.width, len(sel))
        v = rng.uniform(0, cam.height, len(sel))
        d = rng.uniform(near, far, len(sel))
        pc = np.stack([(u - cam.K[0, 2]) / cam.K[0, 0] * d, (v - cam.K[1, 2]) / cam.K[1, 1] * d, d], 1)
        R, t = cam.viewmat[:3, :3], cam.viewmat[:3, 3]
        pts[sel] = (pc - t) @ R  # R^T (pc - t)
    return pts


def random_in_frusta(
    cameras: list[Camera], n: int, seed: int = 0, bounds=None, root="scene"
) -> tuple[np.ndarray, np.ndarray]:
    """genls's earlier start, for comparison: uniform in the scene bounds when known, else along
    random cameras' frusta between 0.05 and 2 camera spreads (:func:`camera_spread`)."""
    rng = np.random.default_rng(seed)
    if bounds is not None:
        lo, hi = (np.asarray(b, np.float64) for b in bounds)
        pts = rng.uniform(lo, hi, size=(n, 3))
    else:
        spread = _checked_spread(cameras, root)
        pts = _frusta_samples(cameras, n, 0.05 * spread, 2.0 * spread, rng)
    colors = rng.uniform(0, 1, size=(n, 3))
    return pts.astype(np.float32), colors.astype(np.float32)


# ---------------------------------------------------------------------------- triangulation


class TriangulationError(Exception):
    """Triangulation could not run (pycolmap missing or failing, too few views)."""


def cache_dir() -> Path:
    """``$GENLS_POINTS_CACHE``, else ``$GENLS_CACHE/points`` (default ``~/.cache/genls/points``)."""
    from genls_cli.cache_root import cache_dir as genls_cache_dir

    return genls_cache_dir("points", "GENLS_POINTS_CACHE")


def cache_key(cameras: list[Camera]) -> str:
    """A hash of what triangulation depends on: the method's version and settings, and each
    camera's name, size, intrinsics, pose, and image file (resolved path, size, mtime)."""
    h = hashlib.sha256(f"v{CACHE_VERSION}|{MIN_TRIANGULATED}|{EXHAUSTIVE_MAX_VIEWS}|{POSE_NEIGHBOURS}".encode())
    for cam in cameras:
        st = cam.image_path.stat()
        h.update(
            f"|{cam.name}|{cam.width}x{cam.height}|{cam.image_path.resolve()}|{st.st_size}|{st.st_mtime_ns}|"
            f"{cam.background}|{cam.distortion}".encode()
        )
        h.update(np.ascontiguousarray(cam.K, np.float64).tobytes())
        h.update(np.ascontiguousarray(cam.viewmat, np.float64).tobytes())
    return h.hexdigest()[:32]


def triangulate(
    cameras: list[Camera],
    threads: int | None = None,
    log: Log | None = None,
    cache: bool = True,
    progress: StageProgress | None = None,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Points triangulated from ``cameras`` with their poses fixed: (xyz, rgb in [0, 1], cached).

    ``progress(done, total, status)`` is called as each of the :data:`TRIANGULATION_STAGES`
    begins and once at the end (not for a cached result). A stage is one COLMAP call that can
    run for minutes on a large capture; the caller's progress bar keeps the log alive meanwhile
    (genls_cli.terminal's heartbeat). Raises :class:`TriangulationError` when it cannot run;
    an empty result is not an error.
    """
    if len(cameras) < 2:
        raise TriangulationError(f"{len(cameras)} view, at least 2 needed")
    for cam in cameras:
        if not cam.image_path.is_file():
            raise GenlsError(f"{cam.image_path}: image file not found")
    key = cache_key(cameras)
    path = cache_dir() / f"{key}.npz"
    if cache and path.is_file():
        try:
            with np.load(path) as f:
                return f["xyz"].astype(np.float32), f["rgb"].astype(np.float32), True
        except (OSError, ValueError, KeyError):
            pass  # a damaged cache file is recomputed and replaced
    xyz, rgb = _triangulate(cameras, threads, log, progress or (lambda done, total, status: None))
    if cache:
        try:
            from genls_cli.formats.atomic import atomic_path

            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(path, suffix=".npz") as tmp:
                np.savez(tmp, xyz=xyz, rgb=rgb)
        except (OSError, GenlsError):
            pass  # an unwritable cache only costs the recomputation
    return xyz, rgb, False


def _triangulate(
    cameras: list[Camera], threads: int | None, log: Log | None, stage: StageProgress
) -> tuple[np.ndarray, np.ndarray]:
    from genls_cli.signals import import_pycolmap

    try:
        import cv2  # noqa: F401  (write_png encodes with it: without it there is no triangulation)

        pycolmap = import_pycolmap()
    except ImportError as e:
        raise TriangulationError(f"pycolmap is not usable ({e})") from None
    nthreads = threads if threads and threads > 0 else -1
    pycolmap.logging.minloglevel = 2  # COLMAP's INFO and WARNING lines would flood stderr
    pycolmap.set_random_seed(0)
    work = Path(tempfile.mkdtemp(prefix="genls-triangulate-"))
    try:
        images = work / "images"
        images.mkdir()
        names = [f"{i:06d}.png" for i in range(len(cameras))]
        if log:
            log(
                f"start: triangulating points from {len(cameras)} views (SIFT, "
                f"{'all pairs' if len(cameras) <= EXHAUSTIVE_MAX_VIEWS else f'{POSE_NEIGHBOURS} neighbours each'})"
            )
        total = len(TRIANGULATION_STAGES)
        stage(0, total, f"images: {len(cameras)} views")
        for name, cam in zip(names, cameras):
            rgb8 = np.round(cam.load_image() * 255).astype(np.uint8)
            write_png(images / name, rgb8)
        db_path = work / "database.db"
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = nthreads
        extraction.sift.peak_threshold = 0.002  # COLMAP's 0.0067 finds little in soft, low-res images
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = nthreads
        try:
            stage(1, total, f"SIFT features of {len(cameras)} views")
            pycolmap.extract_features(
                db_path,
                images,
                names,
                camera_mode=pycolmap.CameraMode.PER_IMAGE,
                reader_options=reader,
                extraction_options=extraction,
            )
            stage(2, total, "matching")
            if len(cameras) <= EXHAUSTIVE_MAX_VIEWS:
                pycolmap.match_exhaustive(db_path, matching_options=matching)
            else:
                pairs_file = work / "pairs.txt"
                pairs_file.write_text(
                    "".join(f"{names[i]} {names[j]}\n" for i, j in view_pairs(cameras, POSE_NEIGHBOURS))
                )
                pairing = pycolmap.ImportedPairingOptions()
                pairing.match_list_path = str(pairs_file)
                pycolmap.match_image_pairs(db_path, matching_options=matching, pairing_options=pairing)
            rec = _posed_reconstruction(pycolmap, db_path, names, cameras)
            options = pycolmap.IncrementalPipelineOptions()
            options.num_threads = nthreads
            options.triangulation.ignore_two_view_tracks = False  # sparse views: keep 2-view points
            out = work / "triangulated"
            out.mkdir()
            stage(3, total, "triangulation")
            rec = pycolmap.triangulate_points(rec, db_path, images, out, options=options)
        except (RuntimeError, ValueError) as e:
            msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
            raise TriangulationError(f"COLMAP failed ({msg})") from None
        except (AttributeError, TypeError) as e:  # a pycolmap older than the 4.x API used here
            raise TriangulationError(
                f"pycolmap {getattr(pycolmap, '__version__', '?')} lacks what is needed ({e})"
            ) from None
        pts = list(rec.points3D.values())
        xyz = np.array([p.xyz for p in pts], np.float32).reshape(-1, 3)
        rgb = (np.array([p.color for p in pts], np.float32).reshape(-1, 3) / 255.0).astype(np.float32)
        stage(total, total, f"{len(xyz):,} points")
        return xyz, rgb
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _posed_reconstruction(pycolmap, db_path: Path, names: list[str], cameras: list[Camera]):
    """A pycolmap Reconstruction of the database's images with genls's poses and intrinsics
    (PINHOLE, the undistorted K), written back into the database's cameras too."""
    db = pycolmap.Database.open(str(db_path))
    try:
        rec = pycolmap.Reconstruction()
        for im in db.read_all_images():
            cam = cameras[names.index(im.name)]
            K = cam.K
            camera = pycolmap.Camera.create_from_model_name(
                im.camera_id, "PINHOLE", float(K[0, 0]), cam.width, cam.height
            )
            camera.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
            db.update_camera(camera)
            rec.add_camera_with_trivial_rig(camera)
            pose = pycolmap.Rigid3d(pycolmap.Rotation3d(cam.viewmat[:3, :3]), cam.viewmat[:3, 3])
            rec.add_image_with_trivial_frame(
                pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id), pose
            )
    finally:
        db.close()
    return rec
