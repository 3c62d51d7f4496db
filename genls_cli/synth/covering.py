"""Training scenes for a generalized autoencoder that together name everything in a held-out scene.

A randomly initialised text tower is not compositional: the latent of a name the autoencoder
never saw does not decode back to it. Pretraining on scenes that contain every concept of the
held-out scene (never the held-out scene itself) stands in for the breadth of ScanNet that the
paper's autoencoder has.
"""

from __future__ import annotations


def scene_names(preset: str, seed: int) -> set[str]:
    """Every entity name (levels s, m, l) of a synthetic scene, from its layout alone (no rendering)."""
    from genls_cli.synth.catalog import build_scene
    from genls_cli.synth.presets import PRESETS

    levels = build_scene(PRESETS[preset], seed).scene.levels()
    return {n for level in ("s", "m", "l") for n in levels[level]}


def covering_seeds(names: set[str], preset: str = "tiny", skip: int | None = None, limit: int = 500) -> list[int]:
    """Seeds of ``preset`` scenes that together contain every name in ``names``: greedy in seed
    order, each chosen scene adds at least one uncovered name; ``skip`` is never chosen."""
    covered: set[str] = set()
    chosen = []
    for seed in range(limit):
        if seed == skip:
            continue
        found = scene_names(preset, seed) & (names - covered)
        if found:
            chosen.append(seed)
            covered |= found
        if covered == names:
            return chosen
    raise ValueError(f"no {preset} scenes among the first {limit} seeds name {sorted(names - covered)}")
