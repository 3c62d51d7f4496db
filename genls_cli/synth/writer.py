"""Write a synthetic scene in the real formats, atomically.

Layout of OUT_DIR::

    images/frame_00001.png ...          RGB 8-bit, supersampled
    sparse/0/cameras.txt images.txt points3D.txt
                                        COLMAP text model: one PINHOLE camera; world-to-camera
                                        quaternion + translation per image; points3D sampled from
                                        the visible surfaces (pixel-centre hits) with their shaded
                                        colours, empty tracks
    label/frame_XXXXX.json              LERF-OVS labels of the test views: one category per name
                                        visible at any level (s, m, l), polygons from the masks
    segmentations/classes.txt           3D-OVS: classes = object (m) names;
    segmentations/<stem>/<class>.png    a mask per class visible in each test view
    gt/<stem>.npz                       every view: ids (3, H, W) int32 for levels s, m, l
                                        (-1 = table or background), depth (H, W) float32 z-depth
                                        (inf where nothing is hit)
    gt/points3D.npz                     xyz, rgb (uint8) and ids (P, 3) (s, m, l) of points3D, in
                                        the order of their POINT3D_IDs 1..P
    scene.json                          manifest (see :func:`generate`)

Test views are every 8th view by sorted name, starting with the first (3DGS ``--eval``).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from genls_cli import __version__
from genls_cli.choices import LEVELS
from genls_cli.errors import GenlsError
from genls_cli.models.clip import DEFAULT_CLIP_MODEL, DEFAULT_CLIP_PRETRAINED
from genls_cli.synth.cameras import orbit_views, rotation_to_quaternion
from genls_cli.synth.catalog import build_scene
from genls_cli.synth.manifest import MANIFEST
from genls_cli.synth.presets import PRESETS, Preset
from genls_cli.synth.raycast import SynthScene, View

TEST_EVERY = 8

Progress = Callable[[str, int, int], None]  # (stage, done, total)


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise GenlsError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
    return PRESETS[name]


def check_out_dir(out_dir: str | Path, overwrite: bool) -> Path:
    """Fail before any work if OUT_DIR cannot be (re)placed."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise GenlsError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise GenlsError(f"{out}: directory exists and is not empty (pass --overwrite to replace it)")
        if not (out / MANIFEST).is_file():  # a safety catch against `genls synth ~ --overwrite`
            raise GenlsError(
                f"{out}: is not empty and holds no {MANIFEST} (not a synthetic scene); refusing to replace it"
            )
    if out.is_dir():
        here = Path.cwd().resolve()
        if out.resolve() == here or out.resolve() in here.parents:
            raise GenlsError(
                f"{out}: is or contains the current directory, which cannot be replaced; choose another OUT_DIR"
            )
    parent = out.absolute().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise GenlsError(f"{out}: cannot create the parent directory ({e.strerror})") from None
    if not os.access(parent, os.W_OK):
        raise GenlsError(f"{out}: parent directory is not writable")
    return out


def generate(
    out_dir: str | Path,
    preset: str = "tiny",
    seed: int = 0,
    overwrite: bool = False,
    progress: Progress | None = None,
    format: str | None = None,
) -> dict:
    """Generate the ``preset`` scene for ``seed`` into ``out_dir`` and return its manifest.

    Everything is written into a temporary folder beside ``out_dir`` that is renamed into place
    at the end, so an error or Ctrl-C leaves nothing half-written. ``out_dir`` must be absent or
    empty, or, with ``overwrite``, an earlier scene (a folder holding scene.json).

    The manifest (also ``scene.json``) holds: generator, genls version, preset, seed, width,
    height, intrinsics (fx, fy, cx, cy and K), background, light, num_views, views (name, test flag,
    viewmat), test_views, levels {s, m, l: id -> name}, objects (name, kind, colour, parts, group,
    s_ids, m_id, l_id, bound), groups (name, members) and num_points.

    ``format`` (one of :data:`genls_cli.synth.dialects.FORMATS`) rewrites images and cameras in
    that tool's dialect (see :mod:`genls_cli.synth.dialects`); the manifest then also holds
    ``format`` and ``image_paths`` (view name -> image file in that dialect). Labels and gt/
    keep the view names' stems.
    """
    spec = get_preset(preset)
    if format is not None:
        from genls_cli.synth.dialects import check_format

        check_format(format)
    if seed < 0:
        raise GenlsError(f"--seed {seed}: must be 0 or more")
    out = check_out_dir(out_dir, overwrite).resolve()
    parent = out.parent
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.synth-", dir=parent))
    try:
        manifest = write_scene(tmp, spec, seed, progress, format)
        _move_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def synthesize(
    out_dir: str | Path,
    preset: str = "tiny",
    seed: int = 0,
    format: str | None = None,
    overwrite: bool = False,
    plant: bool = False,
    clip_model: str = DEFAULT_CLIP_MODEL,
    clip_pretrained: str = DEFAULT_CLIP_PRETRAINED,
    progress: Progress | None = None,
) -> dict:
    """``genls synth``: :func:`generate` (after the output check every command makes), then with
    ``plant`` the planted language features (genls_cli/synth/planted.py, text embeddings of
    ``clip_model``); returns the summary document ``genls synth --json`` prints."""
    import time

    from genls_cli.output_guard import check_outputs

    spec = get_preset(preset)  # fail before any work on a bad preset, format or folder
    if format is not None:
        from genls_cli.synth.dialects import check_format

        check_format(format)
    check_outputs(dirs=[out_dir])
    start = time.perf_counter()
    manifest = generate(out_dir, preset=spec.name, seed=seed, overwrite=overwrite, progress=progress, format=format)
    if plant:
        from genls_cli.models.clip import load_clip
        from genls_cli.synth.planted import plant_features

        if progress:
            progress("planting features", spec.views, spec.views)
        plant_features(out_dir, load_clip(clip_model, clip_pretrained).encode_text)
    return {
        "out_dir": str(Path(out_dir).absolute()),
        "preset": manifest["preset"],
        "seed": manifest["seed"],
        "width": manifest["width"],
        "height": manifest["height"],
        "views": manifest["num_views"],
        "test_views": manifest["test_views"],
        "objects": len(manifest["objects"]),
        "groups": [g["name"] for g in manifest["groups"]],
        "levels": manifest["levels"],
        "points": manifest["num_points"],
        "planted_features": plant,
        "format": format or "genls",
        "seconds": round(time.perf_counter() - start, 3),
    }


def _move_into_place(tmp: Path, out: Path) -> None:
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=tmp.parent))
        os.replace(out, old / "d")
    try:
        os.replace(tmp, out)
    except BaseException:
        if old is not None:
            os.replace(old / "d", out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def write_scene(
    root: Path, spec: Preset, seed: int, progress: Progress | None = None, format: str | None = None
) -> dict:
    """Render and write every file of the scene into the (existing, empty) folder ``root``."""
    from genls_cli.formats.images import write_png
    from genls_cli.formats.labels import LabelFrame, OvsLabels, mask_to_objects, write_3dovs, write_lerf_frame

    layout = build_scene(spec, seed)
    scene = layout.scene
    view_rng = np.random.default_rng([seed, 1])
    distance = 1.15 * (2.0 * layout.place_radius + 0.3)
    views = orbit_views(spec.views, spec.width, spec.height, distance, layout.target, view_rng)
    levels = scene.levels()
    test_names = [v.name for i, v in enumerate(views) if i % TEST_EVERY == 0]

    for sub in ("images", "sparse/0", "gt", "label", "segmentations"):
        (root / sub).mkdir(parents=True, exist_ok=True)

    per_view = -(-spec.points // len(views))
    pts_xyz, pts_rgb, pts_ids = [], [], []
    ovs_views: dict[str, dict[str, np.ndarray]] = {}
    visible = {lv: np.zeros(len(levels[lv]), bool) for lv in LEVELS}
    for k, view in enumerate(views):
        if progress:
            progress("render", k, len(views))
        r = scene.render(view, spec.samples, np.random.default_rng([seed, 2, k]))
        stem = Path(view.name).stem
        write_png(root / "images" / view.name, r.image)
        np.savez_compressed(root / "gt" / f"{stem}.npz", ids=r.ids.astype(np.int32), depth=r.depth)
        for li, lv in enumerate(LEVELS):
            ids = np.unique(r.ids[li])
            visible[lv][ids[ids >= 0]] = True

        # points3D: a random subset of this view's pixel-centre hits
        hit = np.flatnonzero(np.isfinite(r.depth).ravel())
        take = np.random.default_rng([seed, 3, k]).choice(hit, size=min(per_view, len(hit)), replace=False)
        take.sort()
        pts_xyz.append(r.points.reshape(-1, 3)[take])
        pts_rgb.append(np.clip(np.round(r.centre_rgb.reshape(-1, 3)[take] * 255.0), 0, 255).astype(np.uint8))
        pts_ids.append(r.ids.reshape(3, -1)[:, take].T)

        if view.name in test_names:
            frame = LabelFrame(view.name, view.width, view.height)
            for name, mask in name_masks(r.ids, levels).items():
                frame.objects.extend(mask_to_objects(name, mask))
            write_lerf_frame(root / "label" / f"{stem}.json", frame)
            ovs_views[stem] = {name: r.ids[1] == m for m, name in enumerate(levels["m"]) if (r.ids[1] == m).any()}
    if progress:
        progress("render", len(views), len(views))

    write_3dovs(root / "segmentations", OvsLabels(list(levels["m"]), ovs_views))
    xyz = np.concatenate(pts_xyz)[: spec.points]
    rgb = np.concatenate(pts_rgb)[: spec.points]
    pids = np.concatenate(pts_ids)[: spec.points].astype(np.int32)
    write_colmap_text(root / "sparse" / "0", views, xyz, rgb)
    np.savez_compressed(root / "gt" / "points3D.npz", xyz=xyz, rgb=rgb, ids=pids)

    manifest = build_manifest(spec, seed, scene, views, test_names, len(xyz), visible)
    if format is not None:
        from genls_cli.synth.dialects import write_dialect

        manifest["format"] = format
        manifest["image_paths"] = write_dialect(root, format, set(test_names))
    (root / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def name_masks(ids: np.ndarray, levels: dict[str, list[str]]) -> dict[str, np.ndarray]:
    """Every name visible in a view at any level -> its pixel mask (names in level order s, m, l)."""
    masks: dict[str, np.ndarray] = {}
    for li, lv in enumerate(LEVELS):
        present = np.unique(ids[li])
        for e in present[present >= 0]:
            name = levels[lv][e]
            mask = ids[li] == e
            masks[name] = masks[name] | mask if name in masks else mask
    return masks


def write_colmap_text(model_dir: Path, views: list[View], xyz: np.ndarray, rgb: np.ndarray) -> None:
    """cameras.txt (one shared PINHOLE camera), images.txt, points3D.txt in COLMAP's text format."""
    K = views[0].K
    w, h = views[0].width, views[0].height
    fx, fy, cx, cy = (repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    (model_dir / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        "# Number of cameras: 1\n"
        f"1 PINHOLE {w} {h} {fx} {fy} {cx} {cy}\n"
    )
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(views)}, mean observations per image: 0",
    ]
    for i, v in enumerate(views, start=1):
        q = rotation_to_quaternion(v.viewmat[:3, :3])
        t = v.viewmat[:3, 3]
        nums = " ".join(repr(float(x)) for x in (*q, *t))
        lines += [f"{i} {nums} 1 {v.name}", ""]
    (model_dir / "images.txt").write_text("\n".join(lines) + "\n")
    out = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(xyz)}, mean track length: 0",
    ]
    for i, (p, c) in enumerate(zip(xyz, rgb), start=1):
        out.append(f"{i} {p[0]:.9g} {p[1]:.9g} {p[2]:.9g} {c[0]} {c[1]} {c[2]} 0")
    (model_dir / "points3D.txt").write_text("\n".join(out) + "\n")


def build_manifest(
    spec: Preset,
    seed: int,
    scene: SynthScene,
    views: list[View],
    test_names: list[str],
    num_points: int,
    visible: dict[str, np.ndarray],
) -> dict:
    K = views[0].K
    levels = scene.levels()
    objects = []
    for obj, (s_ids, m_id, l_id) in zip(scene.objects, scene.object_levels):
        center, radius = obj.bound()
        objects.append(
            {
                "name": obj.name,
                "kind": obj.kind,
                "color": obj.color,
                "parts": [levels["s"][s] for s in s_ids] if obj.has_parts else [],
                "group": obj.group,
                "s_ids": list(s_ids),
                "m_id": m_id,
                "l_id": l_id,
                "bound": {"center": [round(float(c), 6) for c in center], "radius": round(float(radius), 6)},
            }
        )
    return {
        "generator": "genls synth",
        "genls_version": __version__,
        "preset": spec.name,
        "seed": seed,
        "width": spec.width,
        "height": spec.height,
        "intrinsics": {
            "fx": float(K[0, 0]),
            "fy": float(K[1, 1]),
            "cx": float(K[0, 2]),
            "cy": float(K[1, 2]),
            "K": K.tolist(),
        },
        "background": list(scene.background),
        "light": {
            "direction": scene.lighting.direction.tolist(),
            "ambient": scene.lighting.ambient,
            "diffuse": scene.lighting.diffuse,
        },
        "depth": "z-depth along the camera's +z axis; inf where nothing is hit",
        "num_views": len(views),
        "views": [{"name": v.name, "test": v.name in test_names, "viewmat": v.viewmat.tolist()} for v in views],
        "test_views": test_names,
        "levels": levels,
        "visible": {lv: [levels[lv][i] for i in np.flatnonzero(visible[lv])] for lv in LEVELS},
        "objects": objects,
        "groups": [{"name": g.name, "members": list(g.members)} for g in scene.groups],
        "num_points": num_points,
    }
