"""fit-lang's settings (no torch import; genls_cli/fitting/lang.py runs them, and
genls_cli/fitting/lang_gradient.py's optimiser reads them)."""

from __future__ import annotations

from dataclasses import dataclass

from genls_cli.choices import LEVELS, Method
from genls_cli.errors import GenlsError

METHODS = tuple(m.value for m in Method)
DEFAULT_ITERATIONS = {"gradient": 30_000, "lift+gradient": 200, "lift": 0}


@dataclass
class LangConfig:
    method: str = "lift"
    iterations: int | None = None  # None: DEFAULT_ITERATIONS[method]
    levels: tuple[str, ...] = LEVELS
    lr: float = 0.0025
    cos_weight: float = 0.1
    init_norm: float = 0.1  # gradient: random initial latents this long, 0 = zeros (see GradientFitter)
    min_coverage: float = 0.5
    prune_unseen: bool = False
    seed: int = 0
    backend: str = "auto"

    def check(self) -> None:
        if self.method not in METHODS:
            raise GenlsError(f"--method {self.method}: expected one of {', '.join(METHODS)}")
        bad = [lv for lv in self.levels if lv not in LEVELS]
        if bad or not self.levels or len(set(self.levels)) != len(self.levels):
            raise GenlsError(f"--levels {','.join(self.levels)}: expected distinct levels among s, m, l (e.g. s,m,l)")
        if self.iterations is not None and self.iterations < 0:
            raise GenlsError(f"--iterations {self.iterations}: expected >= 0")
        if not 0.0 <= self.min_coverage <= 1.0:
            raise GenlsError(f"--min-coverage {self.min_coverage}: expected a number in [0, 1]")
        if not self.lr > 0:
            raise GenlsError(f"--lr {self.lr}: expected a positive number")
        if not self.cos_weight >= 0:
            raise GenlsError(f"--cos-weight {self.cos_weight}: expected a number >= 0")

    @property
    def gradient_iterations(self) -> int:
        if self.method == "lift":
            return 0
        return DEFAULT_ITERATIONS[self.method] if self.iterations is None else self.iterations
