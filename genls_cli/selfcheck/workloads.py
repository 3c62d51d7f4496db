"""The scenes of the self-check, built from a seed (nothing is read from disk unless a path is
given): a test camera, random Gaussians with the hard cases mixed in, a garden-like scene with
gsplat's profiling attributes, and a large random scene for the 1080p benchmark.

A scene is ``([means, quats, scales, opacities, features], viewmat, K, width, height)`` in genls's
conventions (docs/design.md, "Rasterizer numerics"): wxyz quaternions, linear scales, opacities in
[0, 1], world-to-camera viewmat with OpenCV axes, K in pixels. tests/ and benchmarks/ use these
builders too, so that the self-check and the test suite check the same cases.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

# gsplat's garden profiling setup (nerfstudio-project/gsplat, profiling of assets/test_garden.npz):
# the points cropped to [-2, 2]^3, camera 0 at 648x420.
GARDEN_POINTS = 111_785
GARDEN_SIZE = (648, 420)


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


test_camera.__test__ = False  # a builder, not a pytest test


def random_scene(n: int = 200, channels: int = 3, seed: int = 0, dtype=torch.float32, mix: bool = True) -> list:
    """[means, quats, scales, opacities, features]: Gaussians in front of :func:`test_camera`, plus
    (with ``mix``) a tenth each behind it, huge, tiny and far off-screen."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([1.0, 0.7, 0.8]) + torch.tensor([0.0, 0.0, 4.0])
    scales = torch.rand(n, 3, generator=g) * 0.25 + 0.02
    if mix:
        k = n // 10
        means[:k, 2] = -torch.rand(k, generator=g) * 3 - 0.5  # behind the camera
        scales[k : 2 * k] = torch.rand(k, 3, generator=g) * 3 + 2  # huge
        scales[2 * k : 3 * k] = torch.rand(k, 3, generator=g) * 1e-3 + 1e-5  # tiny
        means[3 * k : 4 * k, 0] += 40.0  # far off-screen to the right
    quats = torch.randn(n, 4, generator=g)
    opac = torch.rand(n, generator=g) * 0.95 + 0.04
    feats = torch.randn(n, channels, generator=g)
    return [t.to(dtype) for t in (means, quats, scales, opac, feats)]


def profile_attributes(means: torch.Tensor, channels: int, seed: int = 0) -> list:
    """gsplat's profiling attributes for given points: scales uniform in [1e-4, 0.02], quaternions
    normalised standard normals, opacities uniform in [0, 1], features uniform in [0, 1]."""
    n = means.shape[0]
    g = torch.Generator().manual_seed(seed)
    scales = torch.rand(n, 3, generator=g) * (0.02 - 1e-4) + 1e-4
    quats = torch.randn(n, 4, generator=g)
    quats = quats / quats.norm(dim=1, keepdim=True)
    opac = torch.rand(n, generator=g)
    feats = torch.rand(n, channels, generator=g)
    return [means.float().contiguous(), quats, scales, opac, feats]


def look_at(eye, forward, up=(0.0, 0.0, 1.0)) -> torch.Tensor:
    """World-to-camera (4, 4), OpenCV axes (x right, y down, z along ``forward``), world ``up``."""
    eye, z = torch.tensor(eye, dtype=torch.float64), torch.tensor(forward, dtype=torch.float64)
    z = z / z.norm()
    x = torch.linalg.cross(z, torch.tensor(up, dtype=torch.float64))
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])
    viewmat = torch.eye(4, dtype=torch.float64)
    viewmat[:3, :3] = R
    viewmat[:3, 3] = -R @ eye
    return viewmat.float()


def _scaled(K: torch.Tensor, width: int, height: int, scale: float):
    K = K.clone()
    K[:2] *= scale
    return K, max(1, int(width * scale)), max(1, int(height * scale))


def garden_like(channels: int = 3, scale: float = 1.0, n: int = GARDEN_POINTS, seed: int = 0):
    """A generated stand-in for gsplat's garden profiling scene, sized and laid out like it: points
    in [-2, 2]^3, 60% on a thin ground slab, 30% in a central object up to 0.45 high, 10% clutter;
    camera 0's pose and intrinsics (648x420, f = 481, 61% of the points in view), times ``scale``.

    Returns ([means, quats, scales, opacities, features], viewmat, K, width, height)."""
    g = torch.Generator().manual_seed(seed + 1000)
    n_ground, n_object = int(0.6 * n), int(0.3 * n)
    n_clutter = n - n_ground - n_object
    ground = torch.randn(n_ground, 3, generator=g) * torch.tensor([0.9, 0.9, 0.015]) + torch.tensor([0.1, 0.0, -0.05])
    obj = torch.randn(n_object, 3, generator=g) * torch.tensor([0.35, 0.35, 0.0])
    obj[:, 2] = torch.rand(n_object, generator=g) * 0.45
    clutter = (torch.rand(n_clutter, 3, generator=g) * 2 - 1) * torch.tensor([2.0, 2.0, 0.35]) + torch.tensor(
        [0, 0, 0.25]
    )
    means = torch.cat([ground, obj, clutter]).clamp(-2.0, 2.0)
    means = means[torch.randperm(n, generator=g)]
    viewmat = look_at((-1.066, -0.332, 0.484), (0.938, 0.269, -0.220))
    K = torch.tensor([[480.61, 0.0, 324.19], [0.0, 481.54, 210.06], [0.0, 0.0, 1.0]])
    K, width, height = _scaled(K, *GARDEN_SIZE, scale)
    return profile_attributes(means, channels, seed), viewmat, K, width, height


def garden_npz(path: str | Path, channels: int = 3, scale: float = 1.0, seed: int = 0):
    """gsplat's exact garden profiling setup from its asset (``assets/test_garden.npz``: means3d,
    viewmats, Ks, width, height): the points cropped to [-2, 2]^3, camera 0, times ``scale``."""
    import numpy as np

    d = np.load(path)
    means = torch.from_numpy(d["means3d"]).float()
    means = means[(means.abs() <= 2).all(1)].contiguous()
    viewmat = torch.from_numpy(d["viewmats"][0]).float()
    K, width, height = _scaled(torch.from_numpy(d["Ks"][0]).float(), int(d["width"]), int(d["height"]), scale)
    return profile_attributes(means, channels, seed), viewmat, K, width, height


def random_gaussians(n: int = 1_000_000, channels: int = 3, width: int = 1920, height: int = 1080, seed: int = 0):
    """``n`` random Gaussians filling the view of a 62-degree camera at width x height: centres
    uniform in a box 2 to 8 units deep, log-uniform scales in [1e-3, 3e-2], opacities in [0.05, 1]."""
    g = torch.Generator().manual_seed(seed)
    f = 0.8 * width
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    z = torch.rand(n, generator=g) * 6 + 2
    x = (torch.rand(n, generator=g) * 2 - 1) * z * (width / 2) / f
    y = (torch.rand(n, generator=g) * 2 - 1) * z * (height / 2) / f
    means = torch.stack([x, y, z], 1)
    scales = torch.exp(torch.rand(n, 3, generator=g) * math.log(30.0) + math.log(1e-3))
    quats = torch.randn(n, 4, generator=g)
    quats = quats / quats.norm(dim=1, keepdim=True)
    opac = torch.rand(n, generator=g) * 0.95 + 0.05
    feats = torch.rand(n, channels, generator=g)
    return [means, quats, scales, opac, feats], torch.eye(4), K, width, height
