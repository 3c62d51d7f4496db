"""The shared op layer: a differentiable Gaussian rasterizer with three backends.

``rasterize(means, quats, scales, opacities, features, viewmat, K, width, height, background=None,
backend="auto")`` renders (N, C) features, any C >= 1, in one pass:

* ``torch``: pure PyTorch, autograd, the readable specification (docs/design.md, "Rasterizer numerics");
* ``cpu``: C++/OpenMP kernels with explicit backward (built once with ninja, cached);
* ``cuda``: CUDA kernels with the same constants header.

``auto`` picks cuda for CUDA tensors, the CPU kernel for CPU float32 tensors, and the torch
backend otherwise (with one warning when a kernel was wanted but could not be built). The CUDA
kernel, chosen or automatic, serves a run only when it builds and passes its first-use check on
the device (``ops/first_use.py``); otherwise one stderr line says why and the run uses torch.

``rasterize`` checks shapes, devices and dtypes on every call; ``check_inputs`` (same arguments)
also checks the values (NaN/inf, focal lengths, zero quaternions) and is meant for the boundary
where inputs enter, once, because it reads every element.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from genls_cli.backends import BACKENDS
from genls_cli.ops import kernels, torch_backend
from genls_cli.ops.build import load_cpu_kernels, load_cuda_kernels
from genls_cli.ops.sh import eval_sh

__all__ = ["RasterOutput", "rasterize", "check_inputs", "eval_sh", "BACKENDS"]


@dataclass
class RasterOutput:
    image: torch.Tensor  # (H, W, C)
    alpha: torch.Tensor  # (H, W, 1)
    radii: torch.Tensor  # (N, 2) int32, 0 where culled
    means2d: torch.Tensor  # (N, 2); call .retain_grad() before backward to read its gradient
    depths: torch.Tensor  # (N,)
    conics: torch.Tensor  # (N, 3)
    opacities: torch.Tensor  # (N,) as composited (antialiasing applied)
    backend: str = "torch"


def _check_shapes(means, quats, scales, opacities, features, viewmat, K, width, height, background) -> None:
    """Types, shapes, devices and dtypes: metadata only, so every ``rasterize`` call can afford it
    (no host synchronisation, no pass over the data)."""
    tensors = {
        "means": means,
        "quats": quats,
        "scales": scales,
        "opacities": opacities,
        "features": features,
        "viewmat": viewmat,
        "K": K,
    }
    for name, t in tensors.items():
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"means must have shape (N, 3), got {tuple(means.shape)}")
    n = means.shape[0]
    expected = {"quats": (n, 4), "scales": (n, 3), "opacities": (n,)}
    for name, shape in expected.items():
        if tuple(tensors[name].shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(tensors[name].shape)}")
    if features.ndim != 2 or features.shape[0] != n:
        raise ValueError(f"features must have shape (N={n}, C), got {tuple(features.shape)}")
    if features.shape[1] < 1:
        raise ValueError("features must have at least one channel (C >= 1), got C = 0")
    if tuple(viewmat.shape) != (4, 4):
        raise ValueError(f"viewmat must have shape (4, 4), got {tuple(viewmat.shape)}")
    if tuple(K.shape) != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {tuple(K.shape)}")
    if not (isinstance(width, int) and isinstance(height, int)) or width < 1 or height < 1:
        raise ValueError(f"width and height must be positive integers, got width={width}, height={height}")
    if background is not None:
        if not isinstance(background, torch.Tensor) or tuple(background.shape) != (features.shape[1],):
            shape = tuple(background.shape) if isinstance(background, torch.Tensor) else type(background).__name__
            raise ValueError(f"background must have shape (C={features.shape[1]},), got {shape}")
        tensors["background"] = background
    dev = means.device
    dtype = means.dtype
    if not dtype.is_floating_point:
        raise ValueError(f"means must be floating point, got {dtype}")
    for name, t in tensors.items():
        if t.device != dev:
            raise ValueError(f"{name} is on {t.device} but means is on {dev}")
        if name not in ("viewmat", "K") and t.dtype != dtype:
            raise ValueError(f"{name} has dtype {t.dtype} but means has {dtype}")


def check_inputs(means, quats, scales, opacities, features, viewmat, K, width, height, background=None) -> None:
    """Everything ``rasterize`` checks (shapes, devices, dtypes), and the values: no NaN or inf,
    positive focal lengths, no zero quaternion. Raises ValueError naming the argument.

    The value checks read every element and synchronise with the GPU, so ``rasterize`` does not
    run them (gsplat checks only shapes in its hot path too): call this once where the inputs
    enter, e.g. after loading a scene, not once per render."""
    _check_shapes(means, quats, scales, opacities, features, viewmat, K, width, height, background)
    named = {
        "means": means,
        "quats": quats,
        "scales": scales,
        "opacities": opacities,
        "features": features,
        "viewmat": viewmat,
        "K": K,
    }
    if background is not None:
        named["background"] = background
    for name, t in named.items():
        if not _all_finite(t):
            raise ValueError(f"{name} contains NaN or inf")
    if float(K[0, 0]) <= 0 or float(K[1, 1]) <= 0:
        raise ValueError("K must have positive focal lengths")
    if means.shape[0] and bool((quats.norm(dim=1) == 0).any()):
        raise ValueError("quats contains a zero quaternion")


def _choose_backend(backend: str, device: torch.device, dtype: torch.dtype):
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "torch":
        return "torch", None
    if backend == "cuda" or (backend == "auto" and device.type == "cuda"):
        if device.type != "cuda":
            raise ValueError("backend 'cuda' needs CUDA tensors")
        if dtype != torch.float32:
            if backend == "cuda":
                raise ValueError(f"backend 'cuda' supports float32 only, got {dtype}")
            return "torch", None
        from genls_cli.ops.first_use import usable_kernel

        # chosen or automatic alike: a kernel that fails to build, or disagrees with the torch
        # backend on its first use on this device, is said in one line and the run uses torch
        mod = usable_kernel("cuda", lambda: load_cuda_kernels(required=True), device)
        return ("cuda", mod) if mod is not None else ("torch", None)
    # cpu, or auto on CPU tensors
    if device.type != "cpu":
        raise ValueError(f"backend 'cpu' needs CPU tensors, got {device}")
    if dtype != torch.float32:
        if backend == "cpu":
            raise ValueError(f"backend 'cpu' supports float32 only, got {dtype}")
        return "torch", None
    mod = load_cpu_kernels(required=backend == "cpu")
    if mod is None:
        return "torch", None
    return "cpu", mod


def rasterize(
    means,
    quats,
    scales,
    opacities,
    features,
    viewmat,
    K,
    width,
    height,
    background=None,
    backend: str = "auto",
    antialias: bool = False,
) -> RasterOutput:
    """Render (N, C) ``features`` of N Gaussians into an (H, W, C) image.

    means (N, 3); quats (N, 4) wxyz, normalised inside; scales (N, 3) linear; opacities (N,) in
    [0, 1]; viewmat (4, 4) world-to-camera (OpenCV axes); K (3, 3) pixels; background None or (C,).
    Differentiable in means, quats, scales, opacities, features and background.

    Checks shapes, devices and dtypes only; :func:`check_inputs` checks the values too.
    """
    _check_shapes(means, quats, scales, opacities, features, viewmat, K, width, height, background)
    name, mod = _choose_backend(backend, means.device, means.dtype)
    if name == "torch":
        proj = torch_backend.project(
            means, quats, scales, opacities, viewmat.to(means.dtype), K.to(means.dtype), width, height, antialias
        )
        image, alpha = torch_backend.rasterize_pixels(
            proj.means2d, proj.conics, proj.opacities, features, background, proj.radii, proj.depths, width, height
        )
        return RasterOutput(image, alpha, proj.radii, proj.means2d, proj.depths, proj.conics, proj.opacities, name)
    c = lambda t: t.contiguous()  # noqa: E731
    vm, k = viewmat.detach().to(torch.float32), K.detach().to(torch.float32)
    means2d, conics, depths, radii, opac = kernels.project(
        mod, c(means), c(quats), c(scales), c(opacities), vm, k, width, height, antialias
    )
    bg = c(background) if background is not None else None
    image, alpha = kernels.rasterize_pixels(mod, means2d, conics, opac, c(features), bg, radii, depths, width, height)
    return RasterOutput(image, alpha, radii, means2d, depths, conics, opac, name)


def _all_finite(t: torch.Tensor) -> bool:
    """True when no element is NaN or ±inf: one min/max pass (aminmax propagates NaN), about 10x
    cheaper than isfinite(t).all() on the feature tensors of a large scene."""
    if t.numel() == 0:
        return True
    lo, hi = torch.aminmax(t.detach())
    return bool(torch.isfinite(lo) & torch.isfinite(hi))
