"""A synthetic scene's manifest (``scene.json``): the writer writes it, and everything that reads a
scene as genls synth made it (planted features, the tests' evaluation scaffold) reads it here."""

from __future__ import annotations

import json
from pathlib import Path

from genls_cli.errors import GenlsError

MANIFEST = "scene.json"


def read_manifest(scene_dir: str | Path) -> dict:
    path = Path(scene_dir) / MANIFEST
    if not path.is_file():
        raise GenlsError(f"{scene_dir}: no {MANIFEST} (not a scene written by genls synth)")
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise GenlsError(f"{path}: unreadable manifest ({e})") from None
