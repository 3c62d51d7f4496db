"""Planted language features: each ground-truth mask gets the embedding of its own name.

``plant_features(scene_dir, embed)`` writes ``language_features/<stem>.npz`` (docs/design.md, "Files") for
views of a ``genls synth`` scene, with exactly the structure preprocessing would produce, but
with perfect masks and perfect features. In each view every visible entity of a level is one
mask whose feature is ``embed([name])``; the levels are

* ``default``: the object (m) masks — genls' choice for synthetic scenes, since SAM's default
  output is dominated by whole objects;
* ``s``, ``m``, ``l``: parts, objects and groups as in ``gt/<stem>.npz``.

Rows follow LangSplat's layout: all default-level rows first, then s, then m, then l (an entity
visible on two levels, e.g. an object without parts, gets a row on each); within a level, rows
are in entity-id order; seg map values are global row indices, -1 where the level has no mask
(table or background).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from genls_cli.errors import GenlsError, require_file
from genls_cli.formats.features import FEATURE_LEVELS, feature_path, make_features, write_features
from genls_cli.synth.manifest import read_manifest

# feature level -> the gt level whose entities it holds
SOURCE_LEVEL = {"default": "m", "s": "s", "m": "m", "l": "l"}
GT_INDEX = {"s": 0, "m": 1, "l": 2}


def plant_features(
    scene_dir: str | Path, embed: Callable[[list[str]], np.ndarray], views: Iterable[str] | None = None
) -> list[Path]:
    """Write planted feature files for ``views`` (names or stems; default all) and return their paths.

    ``embed`` maps a list of names to an (N, D) array (numpy or anything ``np.asarray`` takes);
    it is called once, with every distinct name of the scene. Rows are L2-normalised and stored
    as float16.
    """
    root = Path(scene_dir)
    manifest = read_manifest(root)
    levels = manifest["levels"]
    names = list(dict.fromkeys(n for lv in ("s", "m", "l") for n in levels[lv]))
    table = np.asarray(embed(names), dtype=np.float32)
    if table.ndim != 2 or table.shape[0] != len(names) or table.shape[1] < 1:
        raise GenlsError(f"embed returned shape {table.shape} for {len(names)} names, expected ({len(names)}, D)")
    if not np.isfinite(table).all() or (np.linalg.norm(table, axis=1) == 0).any():
        raise GenlsError("embed returned a zero, NaN or inf embedding")
    row_of_name = {n: table[i] for i, n in enumerate(names)}

    all_views = [v["name"] for v in manifest["views"]]
    by_key = {**{Path(n).stem: n for n in all_views}, **{n: n for n in all_views}}
    if views is None:
        chosen = all_views
    else:
        chosen = []
        for v in views:
            if v not in by_key:
                raise GenlsError(f"{root}: no view {v!r} in the scene")
            chosen.append(by_key[v])

    written = []
    for name in chosen:
        stem = Path(name).stem
        gt_path = require_file(root / "gt" / f"{stem}.npz", "ground-truth file")
        with np.load(gt_path, allow_pickle=False) as z:
            ids = z["ids"]
        rows: list[np.ndarray] = []
        seg = np.full((len(FEATURE_LEVELS),) + ids.shape[1:], -1, np.int32)
        for li, level in enumerate(FEATURE_LEVELS):
            src = SOURCE_LEVEL[level]
            id_map = ids[GT_INDEX[src]]
            lut = np.full(len(levels[src]) + 1, -1, np.int32)  # last entry: id -1 -> -1
            present = np.unique(id_map)
            for e in present[present >= 0]:
                lut[e] = len(rows)
                rows.append(row_of_name[levels[src][e]])
            seg[li] = lut[id_map]
        feats = np.stack(rows) if rows else np.zeros((0, table.shape[1]), np.float32)
        path = feature_path(root, stem)
        write_features(path, make_features(feats, seg))
        written.append(path)
    return written
