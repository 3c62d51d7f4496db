"""Procedural synthetic scenes rendered by an analytic ray caster (``genls synth``).

A few named, textured objects (spheres, yawed boxes, capped cylinders and cone frustums) stand on
a finite textured table; some have named parts and some belong to named groups, giving the three
LangSplat levels s (part), m (object) and l (group). Views circle the scene on a spiral. The ray
caster is independent of the Gaussian rasterizer, so these scenes can test it and the fitting.

Library API::

    from genls_cli.synth import PRESETS, generate
    manifest = generate("/tmp/scene", preset="tiny", seed=0)   # -> the scene.json dict

    from genls_cli.synth.planted import plant_features
    plant_features("/tmp/scene", embed)   # language_features/<stem>.npz from ground-truth names

Presets (the seed picks objects, colours, textures, layout, light and camera jitter):

* ``tiny``  64x48, 10 views, 3 objects, 1 group: unit tests (generates in well under 5 s);
* ``demo``  160x120, 28 views, 6 objects, 2 groups: the demo and ``fit-rgb --eval``;
* ``large`` 320x240, 48 views, 8 objects, 2 groups: longer end-to-end runs.

This package's ``__init__`` imports no numpy, so the CLI can list presets cheaply.
"""

from __future__ import annotations

from pathlib import Path

from genls_cli.synth.presets import PRESETS, Preset

__all__ = ["PRESETS", "Preset", "generate", "read_manifest"]


def generate(
    out_dir: str | Path,
    preset: str = "tiny",
    seed: int = 0,
    overwrite: bool = False,
    progress=None,
    format: str | None = None,
) -> dict:
    """Write the ``preset`` scene for ``seed`` into ``out_dir``; returns the manifest (scene.json).

    See :func:`genls_cli.synth.writer.generate` for the files and the manifest's fields.
    """
    from genls_cli.synth.writer import generate as _generate

    return _generate(out_dir, preset=preset, seed=seed, overwrite=overwrite, progress=progress, format=format)


def read_manifest(scene_dir: str | Path) -> dict:
    """The scene.json of a scene written by :func:`generate`."""
    from genls_cli.synth.manifest import read_manifest as _read

    return _read(scene_dir)
