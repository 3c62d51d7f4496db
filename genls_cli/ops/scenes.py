"""Test and benchmark scenes of the op layer, shared by tests/test_ops.py, the GPU self-test and
benchmarks/bench_rasterize.py: a test camera, random Gaussians with hard cases mixed in, and
gsplat's garden profiling setup."""

from __future__ import annotations

import math
from pathlib import Path

import torch

GARDEN = Path(__file__).resolve().parents[2] / "tests" / "data" / "test_garden.npz"


def test_camera(width: int, height: int, f: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(viewmat, K): a slightly rotated and shifted camera with an off-centre principal point."""
    f = f or 0.9 * max(width, height)
    K = torch.tensor([[f, 0.0, width / 2 + 0.3], [0.0, f * 1.05, height / 2 - 0.2], [0.0, 0.0, 1.0]])
    a = 0.1
    R = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    viewmat = torch.eye(4)
    viewmat[:3, :3] = R
    viewmat[:3, 3] = torch.tensor([0.1, -0.05, 0.2])
    return viewmat, K


def random_scene(n: int = 200, channels: int = 3, seed: int = 0, dtype=torch.float32, mix: bool = True) -> list:
    """[means, quats, scales, opacities, features]: Gaussians in front of the camera, plus (with
    ``mix``) a tenth each behind it, huge, tiny and far off-screen."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([1.0, 0.7, 0.8]) + torch.tensor([0.0, 0.0, 4.0])
    scales = torch.rand(n, 3, generator=g) * 0.25 + 0.02
    if mix:
        k = n // 10
        means[:k, 2] = -torch.rand(k, generator=g) * 3 - 0.5  # behind the camera
        scales[k:2 * k] = torch.rand(k, 3, generator=g) * 3 + 2  # huge
        scales[2 * k:3 * k] = torch.rand(k, 3, generator=g) * 1e-3 + 1e-5  # tiny
        means[3 * k:4 * k, 0] += 40.0  # far off-screen to the right
    quats = torch.randn(n, 4, generator=g)
    opac = torch.rand(n, generator=g) * 0.95 + 0.04
    feats = torch.randn(n, channels, generator=g)
    return [t.to(dtype) for t in (means, quats, scales, opac, feats)]


def garden_scene(path: str | Path = GARDEN, scale: float = 1.0, channels: int = 3):
    """gsplat's profiling setup: the garden points cropped to [-2, 2]^3 (111,785 of them), scales
    uniform in [1e-4, 0.02], quaternions normalised standard normals, opacities uniform in
    [0, 1] (seed 0), camera 0 at 648x420 times ``scale``.

    Returns ([means, quats, scales, opacities, features], viewmat, K, width, height)."""
    import numpy as np

    d = np.load(path)
    means = torch.from_numpy(d["means3d"]).float()
    means = means[(means.abs() <= 2).all(1)].contiguous()
    n = means.shape[0]
    g = torch.Generator().manual_seed(0)
    scales = torch.rand(n, 3, generator=g) * (0.02 - 1e-4) + 1e-4
    quats = torch.randn(n, 4, generator=g)
    quats = quats / quats.norm(dim=1, keepdim=True)
    opac = torch.rand(n, generator=g)
    feats = torch.rand(n, channels, generator=g)
    viewmat = torch.from_numpy(d["viewmats"][0]).float()
    K = torch.from_numpy(d["Ks"][0]).float().clone()
    K[:2] *= scale
    width, height = int(int(d["width"]) * scale), int(int(d["height"]) * scale)
    return [means, quats, scales, opac, feats], viewmat, K, width, height
