"""fit-rgb's settings at 3DGS's values (no torch import: they are the defaults and help of the
command's flags, read when ``genls --help`` runs; genls_cli/settings.py)."""

from __future__ import annotations

from dataclasses import dataclass, field

from genls_cli.settings import setting


@dataclass
class DensifyConfig:
    """Adaptive density control (genls_cli/fitting/densify.py)."""

    grad_threshold: float = setting(0.0002, "Mean view-space gradient (NDC units) that triggers clone/split.")
    percent_dense: float = 0.01
    min_opacity: float = 0.005
    max_screen_size: float = 20.0
    max_world_fraction: float = 0.1
    split_copies: int = 2


@dataclass
class RGBConfig:
    """One photometric fit (genls_cli/fitting/rgb.py)."""

    iterations: int = setting(30_000, "Training iterations.")
    sh_degree: int = setting(3, "Largest SH degree, reached one step per 1000 iterations.")
    sh_interval: int = 1000
    position_lr_init: float = 0.00016
    position_lr_final: float = 0.0000016
    position_lr_max_steps: int | None = None  # None: decay over the whole run (3DGS: 30000 = iterations)
    feature_lr: float = 0.0025
    opacity_lr: float = 0.05
    scaling_lr: float = 0.005
    rotation_lr: float = 0.001
    lambda_dssim: float = setting(0.2, "Weight of (1 - SSIM) in the loss.")
    densify_from: int = setting(500, "Densify (clone, split, prune) after this iteration.")
    # None: half the run, at most 15000 (3DGS: 15000 of 30000)
    densify_until: int | None = setting(
        None, "Last densification (and opacity reset) iteration (default: half the run, at most 15000)."
    )
    densify_interval: int = setting(100, "Densify every N iterations.")
    opacity_reset_interval: int = setting(
        3000, "Clamp every opacity to at most 0.01 every N iterations (until --densify-until)."
    )
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    random_background: bool = setting(False, "Render on a random colour each iteration.")
    background: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0),
        "Background colour R,G,B in [0, 1]; RGBA images are composited on it "
        "(1,1,1 for Blender scenes, as 3DGS's --white_background).",
    )
    start: str = setting(
        "auto",
        "Initial points: auto (the scene's points, else triangulated from the poses, else random), "
        "points, triangulate (SIFT + COLMAP with the poses fixed, cached in ~/.cache/genls/points) "
        "or random (in the region the cameras share).",
    )
    max_points: int = 100_000  # random initial points (the random start)
    seed: int = 0
    backend: str = "auto"
