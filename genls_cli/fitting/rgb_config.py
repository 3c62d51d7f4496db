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
    # None: scaled with the run (docs/design.md, "Densification schedule"): 3DGS's 500 / 15000 / 100
    # from 18750 iterations on; shorter runs start at a twentieth (at least 100) and stop at 4/5
    densify_from: int | None = setting(
        None,
        "Densify (clone, split, prune) after this iteration "
        "(default: 500; a twentieth of runs under 10000 iterations, at least 100).",
    )
    densify_until: int | None = setting(
        None, "Last densification (and opacity reset) iteration (default: 4/5 of the run, at most 15000)."
    )
    densify_interval: int | None = setting(None, "Densify every N iterations (default: 100).")
    opacity_reset_interval: int | None = setting(
        None,
        "Clamp every opacity to at most 0.01 every N iterations (until --densify-until); oversized "
        "Gaussians are pruned after the first (default: 3000, or a fifth of --densify-until if that is 200 to 3000).",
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

    def densify_schedule(self) -> tuple[int, int, int]:
        """(from, until, interval): densification runs at the iterations ``it`` with from < it < until
        and it % interval == 0. Unset values scale with ``iterations``, so a run of 1000 iterations
        densifies 6 times and one of 2000 14 times (3DGS's fixed 500..iterations/2 never densified
        a run of 1000)."""
        n = self.iterations
        start = self.densify_from if self.densify_from is not None else min(500, max(100, n // 20))
        until = self.densify_until if self.densify_until is not None else min(15_000, 4 * n // 5)
        every = self.densify_interval if self.densify_interval is not None else 100
        return start, until, every

    def reset_interval(self) -> int:
        """Iterations between opacity resets: 3DGS's 3000 (a fifth of its 15000 densifying ones),
        and a fifth of the densifying iterations of shorter runs, so they reset (and prune
        oversized Gaussians) too; but never under 200, the least a reset needs to recover from
        (runs that short keep 3000: no reset)."""
        if self.opacity_reset_interval is not None:
            return self.opacity_reset_interval
        scaled = self.densify_schedule()[1] // 5
        return scaled if 200 <= scaled < 3000 else 3000
