"""Smooth procedural solid textures, evaluated at 3D points in an object's own frame.

A texture mixes two colours by a pattern weight w in [0, 1]: albedo = c1 + amount * w * (c2 - c1).
Patterns are deliberately low-frequency and soft-edged (tanh of a sine, a few long cosine waves)
so that a small Gaussian model can fit them: they give the fitting something to do without
aliasing. Being solid (a function of 3D position, not of a surface parametrisation) they need no
UV maps and stay continuous across the primitives of one object.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from genls_cli.synth.primitives import rot_z

PATTERNS = ("plain", "stripes", "checker", "noise", "wood", "cloth")


@dataclass
class Texture:
    pattern: str
    color: np.ndarray  # main colour, RGB in [0, 1]
    color2: np.ndarray  # second colour
    amount: float = 0.5  # how far the pattern moves from color towards color2
    period: float = 0.1  # world units per cycle
    sharpness: float = 3.0  # tanh gain: higher = crisper edges
    phase: float = 0.0
    waves: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # (K, 4): wave vector, phase
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float = 0.0

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise ValueError(f"unknown texture pattern {self.pattern!r}")
        self.color = np.asarray(self.color, np.float64)
        self.color2 = np.asarray(self.color2, np.float64)
        self.waves = np.asarray(self.waves, np.float64).reshape(-1, 4)
        self.origin = np.asarray(self.origin, np.float64)

    def moved(self, offset, yaw: float = 0.0) -> Texture:
        """The texture carried along when its object is turned by ``yaw`` and moved by ``offset``."""
        origin = rot_z(yaw) @ self.origin + np.asarray(offset, np.float64)
        return Texture(
            self.pattern,
            self.color,
            self.color2,
            self.amount,
            self.period,
            self.sharpness,
            self.phase,
            self.waves,
            origin,
            self.yaw + yaw,
        )

    def _noise(self, q: np.ndarray) -> np.ndarray:
        """Sum of long cosine waves, scaled to [-1, 1]."""
        if len(self.waves) == 0:
            return np.zeros(len(q))
        arg = q @ self.waves[:, :3].T + self.waves[:, 3]
        return np.cos(arg).sum(axis=1) / len(self.waves)

    def weight(self, p: np.ndarray) -> np.ndarray:
        """Pattern weight in [0, 1] at world points ``p`` (N, 3)."""
        q = (p - self.origin) @ rot_z(self.yaw)  # into the texture's own frame
        w2 = 2.0 * np.pi / self.period
        g = self.sharpness
        if self.pattern == "plain":
            return 0.5 + 0.5 * self._noise(q)
        if self.pattern == "stripes":  # horizontal bands, slightly wavy
            s = np.sin(w2 * q[:, 2] + self.phase + 0.6 * self._noise(q))
            return 0.5 + 0.5 * np.tanh(g * s)
        if self.pattern == "checker":
            s = np.sin(w2 * q[:, 0] + self.phase) * np.sin(w2 * q[:, 1]) * np.sin(w2 * q[:, 2] + 0.5 * self.phase)
            return 0.5 + 0.5 * np.tanh(2.0 * g * s)
        if self.pattern == "noise":
            return 0.5 + 0.5 * np.tanh(g * self._noise(q))
        if self.pattern == "wood":  # grain along x: bands in y bent by long waves
            grain = (
                q[:, 1] + 0.35 * self.period * self._noise(q) + 0.25 * self.period * np.sin(0.9 * q[:, 0] + self.phase)
            )
            return (0.5 + 0.5 * np.sin(w2 * grain)) ** 2
        # cloth: a soft checker in the table plane
        s = np.sin(w2 * q[:, 0] + self.phase) * np.sin(w2 * q[:, 1])
        return 0.5 + 0.5 * np.tanh(g * s)

    def albedo(self, p: np.ndarray) -> np.ndarray:
        w = self.amount * self.weight(p)
        return self.color + w[:, None] * (self.color2 - self.color)


def random_waves(rng: np.random.Generator, period: float, count: int = 4) -> np.ndarray:
    """``count`` cosine waves with random directions, wavelengths 1-2x ``period`` and phases."""
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    length = 2.0 * np.pi / (period * rng.uniform(1.0, 2.0, size=(count, 1)))
    return np.hstack([direction * length, rng.uniform(0.0, 2.0 * np.pi, size=(count, 1))])
