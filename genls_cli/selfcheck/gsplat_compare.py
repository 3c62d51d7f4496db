"""genls's rasterizer beside gsplat's (nerfstudio-project/gsplat, the optional extra
``genls[gpu-compare]``), on the same inputs and the same settings.

gsplat's conventions, as its ``rasterization()`` passes them to the three stages called here
(``fully_fused_projection`` -> ``isect_tiles`` / ``isect_offset_encode`` -> ``rasterize_to_pixels``):
quaternions wxyz, normalised inside (as genls); linear scales (as genls); opacities in [0, 1], not
logits (as genls); one camera as ``viewmats`` (1, 4, 4) world-to-camera and ``Ks`` (1, 3, 3); colours
(N, C) rendered as features (no spherical harmonics); ``backgrounds`` (1, C). Settings: 16x16 tiles,
eps2d 0.3, near 0.01, far 1e10, no radius clip, not packed, no antialiasing compensation, and
``opacities`` passed to the projection so its screen bound is opacity-aware like genls's.

Known differences that remain (so images agree closely, not bit for bit): gsplat clamps alpha at
0.999 (genls at 0.99, as 3DGS), evaluates exp with ``__expf`` under ``-use_fast_math`` (genls with
an exact float32 polynomial), and keeps transmittance in float32 (genls decides the stop in double).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys

import torch

from genls_cli.ops import constants as C

INSTALL_HINT = "gsplat not installed: pip install genls[gpu-compare]"


def gsplat_version() -> str | None:
    """The installed gsplat's version, or None (without importing it: its import is slow)."""
    from importlib import metadata

    try:
        return metadata.version("gsplat")
    except metadata.PackageNotFoundError:
        return None


def to_gsplat(scene, viewmat, K, background=None) -> dict:
    """genls inputs ([means, quats, scales, opacities, features], viewmat, K, background) as the
    tensors gsplat's API takes."""
    means, quats, scales, opacities, features = scene
    g = {
        "means": means,
        "quats": quats,
        "scales": scales,
        "opacities": opacities,
        "colors": features,
        "viewmats": viewmat[None],
        "Ks": K[None],
    }
    g["backgrounds"] = None if background is None else background[None]
    return g


def from_gsplat(g: dict):
    """The inverse of :func:`to_gsplat`: (scene, viewmat, K, background)."""
    scene = [g["means"], g["quats"], g["scales"], g["opacities"], g["colors"]]
    bg = None if g["backgrounds"] is None else g["backgrounds"][0]
    return scene, g["viewmats"][0], g["Ks"][0], bg


def render(g: dict, width: int, height: int):
    """gsplat's CUDA rasterizer, stage by stage as ``rasterization()`` runs it for one camera:
    (image (H, W, C), alpha (H, W, 1), radii (N, 2))."""
    from gsplat import fully_fused_projection, isect_offset_encode, isect_tiles, rasterize_to_pixels

    ts = C.TILE_SIZE
    radii, means2d, depths, conics, _ = fully_fused_projection(
        g["means"],
        None,
        g["quats"],
        g["scales"],
        g["viewmats"],
        g["Ks"],
        width,
        height,
        eps2d=C.EPS2D,
        near_plane=C.NEAR_PLANE,
        far_plane=C.FAR_PLANE,
        radius_clip=0.0,
        packed=False,
        calc_compensations=False,
        opacities=g["opacities"],
    )
    tile_w, tile_h = math.ceil(width / ts), math.ceil(height / ts)
    _, isect_ids, flatten_ids = isect_tiles(means2d, radii, depths, ts, tile_w, tile_h, packed=False, n_images=1)
    offsets = isect_offset_encode(isect_ids, 1, tile_w, tile_h).reshape(1, tile_h, tile_w)
    opac = torch.broadcast_to(g["opacities"][None, :], (1, g["opacities"].shape[0]))
    image, alpha = rasterize_to_pixels(
        means2d,
        conics,
        g["colors"][None],
        opac,
        width,
        height,
        ts,
        offsets,
        flatten_ids,
        backgrounds=g["backgrounds"],
        packed=False,
    )
    return image[0], alpha[0], radii[0]


def torch_projection(g: dict, width: int, height: int):
    """gsplat's pure-PyTorch projection reference (``gsplat.cuda._torch_impl``, runs on the CPU):
    (radii (N, 2), means2d (N, 2), depths (N,), conics (N, 3)). Its radii use a fixed 3.33 sigmas,
    not the opacity-aware bound of its CUDA kernel and of genls."""
    from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci

    covars, _ = _quat_scale_to_covar_preci(g["quats"], g["scales"], compute_covar=True, compute_preci=False)
    radii, means2d, depths, conics, _ = _fully_fused_projection(
        g["means"],
        covars,
        g["viewmats"],
        g["Ks"],
        width,
        height,
        eps2d=C.EPS2D,
        near_plane=C.NEAR_PLANE,
        far_plane=C.FAR_PLANE,
    )
    return radii[0], means2d[0], depths[0], conics[0]


def start_build(arch_list: str | None, cache_dir: str) -> subprocess.Popen:
    """Compile gsplat's CUDA extension in a second process (its first import builds it, minutes),
    so that it overlaps genls's own build and checks; ``cache_dir`` (TORCH_EXTENSIONS_DIR) keeps
    the result for a rerun."""
    env = dict(
        os.environ, TORCH_EXTENSIONS_DIR=cache_dir, MAX_JOBS=os.environ.get("MAX_JOBS", str(os.cpu_count() or 4))
    )
    if arch_list:
        env["TORCH_CUDA_ARCH_LIST"] = arch_list
    code = "from gsplat.cuda._backend import _C\nassert _C is not None, 'gsplat found no CUDA toolkit'"
    return subprocess.Popen(
        [sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
