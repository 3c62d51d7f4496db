"""The op layer: the C++ kernel against the torch reference, the reference against finite
differences and hand-computed cases, bad inputs, and the CUDA build."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest
import torch

from genls_cli.ops import RasterOutput, check_inputs, kernels, rasterize, torch_backend
from genls_cli.ops import constants as C
from genls_cli.ops.build import load_cpu_kernels, load_cuda_kernels, nvcc_available
from genls_cli.selfcheck.workloads import garden_npz, random_scene
from genls_cli.selfcheck.workloads import test_camera as camera

CPU = load_cpu_kernels()
needs_cpu = pytest.mark.skipif(CPU is None, reason="the C++ CPU kernel could not be built (no compiler)")


def rasterize_with(
    mod, means, quats, scales, opacities, features, viewmat, K, width, height, background=None, antialias=False
):
    """What ``rasterize`` does for a kernel backend, with the kernel module given: the host emulation of
    the CUDA sources (tests/cuda_emu) has no backend name."""
    means2d, conics, depths, radii, opac = kernels.project(
        mod, means, quats, scales, opacities, viewmat.float(), K.float(), width, height, antialias
    )
    image, alpha = kernels.rasterize_pixels(
        mod, means2d, conics, opac, features, background, radii, depths, width, height
    )
    return RasterOutput(image, alpha, radii, means2d, depths, conics, opac, "module")


def grads_of(backend, scene, viewmat, K, width, height, background=None, antialias=False, seed=1, device="cpu"):
    """Render with ``backend`` (a backend name, or a kernel module) on ``device``; the loss weights are
    drawn on the CPU, and the outputs and gradients come back on the CPU."""
    ins = [t.detach().clone().to(device).requires_grad_(True) for t in scene]
    bg = background.detach().clone().to(device).requires_grad_(True) if background is not None else None
    viewmat, K = viewmat.to(device), K.to(device)
    if isinstance(backend, str):
        out = rasterize(*ins, viewmat, K, width, height, background=bg, backend=backend, antialias=antialias)
    else:
        out = rasterize_with(backend, *ins, viewmat, K, width, height, background=bg, antialias=antialias)
    g = torch.Generator().manual_seed(seed)
    w_img = torch.randn(out.image.shape, generator=g, dtype=out.image.dtype).to(device)
    w_alpha = torch.randn(out.alpha.shape, generator=g, dtype=out.alpha.dtype).to(device)
    w_depth = torch.randn(out.depths.shape, generator=g, dtype=out.depths.dtype).to(device) * 0.01
    out.means2d.retain_grad()
    loss = (out.image * w_img).sum() + (out.alpha * w_alpha).sum()
    visible = out.radii[:, 0] > 0
    loss = loss + (out.depths * w_depth * visible).sum()
    loss.backward()
    grads = [t.grad for t in ins] + ([bg.grad] if bg is not None else [])
    if device != "cpu":
        out = RasterOutput(
            *[
                getattr(out, f).detach().cpu()
                for f in ("image", "alpha", "radii", "means2d", "depths", "conics", "opacities")
            ],
            out.backend,
        )
        grads = [None if t is None else t.cpu() for t in grads]
    return out, grads


def assert_grad_close(a, b, name, rtol=1e-3):
    """Normwise relative error, and every element within rtol of the largest."""
    scale = a.abs().max().item()
    if scale == 0:
        assert b.abs().max().item() == 0, name
        return
    assert ((a - b).norm() / a.norm()).item() < rtol, f"{name}: rel L2 {((a - b).norm() / a.norm()).item():.2e}"
    assert (a - b).abs().max().item() <= rtol * scale, (
        f"{name}: max abs {(a - b).abs().max().item():.2e} vs {scale:.2e}"
    )


# ---------------------------------------------------------------------------- cpu vs torch


@needs_cpu
# 16: channel-major buffers both ways; 19: pixel-major backward with a scalar channel tail; 37 and
# 48: pixel-major both ways, with and without a tail (cpu_raster.cpp, pixel_major)
@pytest.mark.parametrize("channels", [1, 3, 16, 19, 37, 48])
@pytest.mark.parametrize("size", [(67, 45), (17, 9)])
def test_cpu_matches_torch_random(channels, size):
    width, height = size
    viewmat, K = camera(width, height)
    scene = random_scene(n=160, channels=channels, seed=channels)
    bg = torch.linspace(0.1, 0.9, channels)
    ref, g_ref = grads_of("torch", scene, viewmat, K, width, height, background=bg)
    out, g_cpu = grads_of("cpu", scene, viewmat, K, width, height, background=bg)
    assert out.backend == "cpu" and ref.backend == "torch"
    assert torch.equal(ref.radii, out.radii)
    vis = ref.radii[:, 0] > 0
    assert 0 < int(vis.sum()) < len(vis)  # the mix really culls some Gaussians
    torch.testing.assert_close(out.means2d[vis], ref.means2d[vis], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(out.depths, ref.depths, rtol=1e-5, atol=1e-5)
    assert (out.image - ref.image).abs().max().item() < 1e-5
    assert (out.alpha - ref.alpha).abs().max().item() < 1e-5
    for name, a, b in zip(["means", "quats", "scales", "opacities", "features", "background"], g_ref, g_cpu):
        assert torch.isfinite(b).all(), name
        assert_grad_close(a, b, name)


@needs_cpu
@pytest.mark.parametrize("antialias", [False, True])
def test_cpu_matches_torch_antialiased_no_background(antialias):
    viewmat, K = camera(48, 40)
    scene = random_scene(n=120, channels=4, seed=7)
    ref, g_ref = grads_of("torch", scene, viewmat, K, 48, 40, antialias=antialias)
    out, g_cpu = grads_of("cpu", scene, viewmat, K, 48, 40, antialias=antialias)
    assert (out.image - ref.image).abs().max().item() < 1e-5
    torch.testing.assert_close(out.opacities[ref.radii[:, 0] > 0], ref.opacities[ref.radii[:, 0] > 0])
    for name, a, b in zip(["means", "quats", "scales", "opacities", "features"], g_ref, g_cpu):
        assert_grad_close(a, b, name)


@needs_cpu
def test_garden_stagewise_exact_and_end_to_end(garden_path):
    scene, viewmat, K, width, height = garden_npz(garden_path, scale=0.25)
    assert scene[0].shape[0] == 111_785
    means, quats, scales, opac, feats = scene
    # Stage 1, projection: both backends from the same inputs.
    ref = torch_backend.project(means, quats, scales, opac, viewmat, K, width, height)
    m2d, con, dep, rad, op = CPU.project_forward(means, quats, scales, opac, viewmat, K, width, height, False)
    vis = ref.radii[:, 0] > 0
    assert (rad == ref.radii).all(1).float().mean() > 0.9999
    torch.testing.assert_close(m2d[vis], ref.means2d[vis], rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(con[vis], ref.conics[vis], rtol=1e-4, atol=1e-6)
    # Stage 2, compositing: identical projected inputs give identical skip/stop decisions, so the
    # images agree to rounding everywhere.
    inputs = [t.detach().clone() for t in (ref.means2d, ref.conics, ref.opacities, feats)]
    a = [t.clone().requires_grad_(True) for t in inputs]
    b = [t.clone().requires_grad_(True) for t in inputs]
    img_t, alpha_t = torch_backend.rasterize_pixels(*a, None, ref.radii, ref.depths.detach(), width, height)
    img_c, alpha_c = kernels.rasterize_pixels(CPU, *b, None, ref.radii, ref.depths.detach().contiguous(), width, height)
    assert (img_t - img_c).abs().max().item() < 1e-5
    assert (alpha_t - alpha_c).abs().max().item() < 1e-5
    w = torch.rand(img_t.shape, generator=torch.Generator().manual_seed(3))
    (img_t * w).sum().backward()
    (img_c * w).sum().backward()
    for name, x, y in zip(["means2d", "conics", "opacities", "features"], a, b):
        assert_grad_close(x.grad, y.grad, name)
    # End to end: projection rounding differs (ulps), which can flip a skip decision at a pixel
    # whose alpha sits on the 1/255 threshold; all but a handful of pixels agree to 1e-5.
    g_ref = grads_of("torch", scene, viewmat, K, width, height)
    g_cpu = grads_of("cpu", scene, viewmat, K, width, height)
    diff = (g_ref[0].image - g_cpu[0].image).abs()
    assert (diff < 1e-5).float().mean() > 0.999
    assert diff.max().item() < 0.05
    for name, x, y in zip(["means", "quats", "scales", "opacities", "features"], g_ref[1], g_cpu[1]):
        assert ((x - y).norm() / x.norm()).item() < 1e-3, name


# ---------------------------------------------------------------------------- the reference itself


def test_torch_backend_matches_finite_differences():
    torch.manual_seed(0)
    width = height = 8
    viewmat, K = camera(width, height, f=9.0)
    viewmat, K = viewmat.double(), K.double()
    means = torch.tensor([[0.05, -0.02, 2.0], [-0.12, 0.1, 2.6], [0.15, 0.12, 3.1]], dtype=torch.float64)
    quats = torch.randn(3, 4, dtype=torch.float64)
    scales = torch.tensor([[0.12, 0.2, 0.1], [0.25, 0.15, 0.2], [0.2, 0.3, 0.1]], dtype=torch.float64)
    opac = torch.tensor([0.7, 0.5, 0.8], dtype=torch.float64)
    feats = torch.randn(3, 2, dtype=torch.float64)
    bg = torch.tensor([0.3, -0.2], dtype=torch.float64)

    def f(m, q, s, o, c, b, *, antialias):
        out = rasterize(m, q, s, o, c, viewmat, K, width, height, background=b, backend="torch", antialias=antialias)
        return out.image, out.alpha

    for antialias in (False, True):
        assert torch.autograd.gradcheck(
            partial(f, antialias=antialias),
            [t.clone().requires_grad_(True) for t in (means, quats, scales, opac, feats, bg)],
            eps=1e-6,
            atol=1e-6,
            rtol=1e-4,
        )


def composite_by_hand(alphas, colors, background):
    """One pixel, front to back, written from the rule in docs/design.md, "Rasterizer numerics"."""
    T, out = 1.0, np.zeros(len(background))  # alpha in float32, transmittance in float64
    for a, c in zip(alphas, colors):
        a = min(np.float32(C.ALPHA_MAX), np.float32(a))
        if a < np.float32(C.ALPHA_MIN):
            continue
        one_minus = float(np.float32(1) - a)
        if T * one_minus <= C.T_MIN:
            break
        out += np.asarray(c) * float(a) * T
        T *= one_minus
    return out + T * np.asarray(background), 1 - T


def stacked_at_pixel_centre(opacities, colors, dtype=torch.float32):
    """Gaussians centred on the centre of pixel (1, 1) of a 3x3 image, at increasing depths, so
    that each one's alpha at that pixel is exactly its opacity (capped at 0.99)."""
    n = len(opacities)
    K = torch.tensor([[10.0, 0, 1.5], [0, 10.0, 1.5], [0, 0, 1]], dtype=dtype)
    viewmat = torch.eye(4, dtype=dtype)
    depth = torch.arange(1, n + 1, dtype=dtype) * 2.0
    means = torch.stack([torch.zeros(n, dtype=dtype), torch.zeros(n, dtype=dtype), depth], 1)
    quats = torch.tensor([[1.0, 0, 0, 0]] * n, dtype=dtype)
    scales = torch.full((n, 3), 0.05, dtype=dtype) * depth[:, None]
    return (means, quats, scales, torch.tensor(opacities, dtype=dtype), torch.tensor(colors, dtype=dtype)), viewmat, K


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpu", marks=needs_cpu)])
@pytest.mark.parametrize("case", ["clamp", "stop", "skip"])
def test_hand_computed_pixel(backend, case):
    if case == "clamp":  # opacity 1 is clamped to alpha 0.99: 1% of the background shows through
        opac, cols = [1.0], [[1.0, 0.0]]
    elif case == "stop":  # 0.99 then 0.99: T (1 - alpha) = 1e-4 ends the pixel, the 2nd is excluded
        opac, cols = [0.99, 0.99, 0.5], [[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]]
    else:  # alpha below 1/255 is skipped without touching T; the next Gaussian still counts
        opac, cols = [0.6, 0.0038, 0.5], [[0.2, 0.4], [50.0, 50.0], [1.0, 0.0]]
    scene, viewmat, K = stacked_at_pixel_centre(opac, cols)
    bg = torch.tensor([0.25, 0.75])
    out = rasterize(*scene, viewmat, K, 3, 3, background=bg, backend=backend)
    expected, alpha = composite_by_hand([min(o, 1.0) for o in opac], cols, bg.numpy())
    np.testing.assert_allclose(out.image[1, 1].numpy(), expected, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out.alpha[1, 1, 0].item(), alpha, rtol=1e-6, atol=1e-7)
    if case == "stop":
        np.testing.assert_allclose(out.image[1, 1].numpy(), [0.99, 0.0] + 0.01 * bg.numpy(), atol=1e-6)
    if case == "clamp":
        np.testing.assert_allclose(out.image[1, 1].numpy(), [0.99 + 0.01 * 0.25, 0.01 * 0.75], atol=1e-6)


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpu", marks=needs_cpu)])
def test_empty_view_renders_background_with_zero_gradients(backend):
    viewmat, K = camera(20, 12)
    scene = random_scene(n=30, channels=3, mix=False)
    scene[0][:, 2] = -5.0  # everything behind the camera
    ins = [t.clone().requires_grad_(True) for t in scene]
    bg = torch.tensor([0.1, 0.2, 0.3], requires_grad=True)
    out = rasterize(*ins, viewmat, K, 20, 12, background=bg, backend=backend)
    assert (out.radii == 0).all()
    torch.testing.assert_close(out.image, bg.detach().expand(12, 20, 3))
    assert (out.alpha == 0).all()
    (out.image.sum() + out.alpha.sum()).backward()
    for t in ins:
        assert t.grad is None or (t.grad == 0).all()  # autograd reports an unused input as None
    torch.testing.assert_close(bg.grad, torch.full((3,), 240.0))


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpu", marks=needs_cpu)])
def test_zero_gaussians(backend):
    viewmat, K = camera(10, 10)
    empty = [torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 2)]
    out = rasterize(*empty, viewmat, K, 10, 10, backend=backend)
    assert out.image.shape == (10, 10, 2) and (out.image == 0).all() and (out.alpha == 0).all()


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpu", marks=needs_cpu)])
def test_bad_inputs_raise_value_errors_naming_the_argument(backend):
    """Shape, device and dtype errors are caught by every rasterize call; value errors (NaN, inf,
    focal lengths, zero quaternions) by check_inputs, which reads every element and so runs once
    where the inputs enter, not per render."""
    viewmat, K = camera(10, 10)
    means, quats, scales, opac, feats = random_scene(n=5, channels=3, mix=False)
    good = dict(
        means=means,
        quats=quats,
        scales=scales,
        opacities=opac,
        features=feats,
        viewmat=viewmat,
        K=K,
        width=10,
        height=10,
    )
    shape_cases = [
        (dict(quats=quats[:4]), "quats"),
        (dict(scales=scales[:, :2]), "scales"),
        (dict(features=feats[:, :0]), "C = 0"),
        (dict(features=feats[:3]), "features"),
        (dict(width=0), "width"),
        (dict(height=0), "height"),
        (dict(viewmat=viewmat[:3]), "viewmat"),
        (dict(background=torch.zeros(2)), "background"),
        (dict(opacities=opac.double()), "opacities has dtype"),
    ]
    value_cases = [
        (dict(means=means.clone().index_fill_(0, torch.tensor([1]), float("nan"))), "means"),
        (dict(opacities=opac.clone().fill_(float("inf"))), "opacities"),
        (dict(features=feats.clone().index_fill_(1, torch.tensor([2]), float("-inf"))), "features"),
        (dict(quats=torch.zeros_like(quats)), "zero quaternion"),
        (dict(K=K * torch.tensor([[0.0], [1.0], [1.0]])), "focal"),
        (dict(viewmat=viewmat.clone().fill_(float("nan"))), "viewmat"),
    ]

    def call(fn, change, **kw):
        a = {**good, **change}
        return fn(
            a["means"],
            a["quats"],
            a["scales"],
            a["opacities"],
            a["features"],
            a["viewmat"],
            a["K"],
            a["width"],
            a["height"],
            background=a.get("background"),
            **kw,
        )

    for change, needle in shape_cases:
        with pytest.raises(ValueError, match=needle):
            call(rasterize, change, backend=backend)
        with pytest.raises(ValueError, match=needle):
            call(check_inputs, change)
    for change, needle in value_cases:
        with pytest.raises(ValueError, match=needle):
            call(check_inputs, change)
    check_inputs(**good)  # the good inputs pass
    with pytest.raises(ValueError, match="backend"):
        rasterize(means, quats, scales, opac, feats, viewmat, K, 10, 10, backend="metal")


def test_auto_backend_choice():
    viewmat, K = camera(10, 10)
    scene = random_scene(n=5, channels=3, mix=False)
    out = rasterize(*scene, viewmat, K, 10, 10)
    assert out.backend == ("cpu" if CPU is not None else "torch")
    out64 = rasterize(*[t.double() for t in scene], viewmat, K, 10, 10)
    assert out64.backend == "torch" and out64.image.dtype == torch.float64
    with pytest.raises(ValueError, match="float32"):
        rasterize(*[t.double() for t in scene], viewmat, K, 10, 10, backend="cpu")


def test_constants_are_read_from_the_shared_header():
    text = C.HEADER.read_text()
    assert "#define GENLS_ALPHA_MAX 0.99f" in text and C.ALPHA_MAX == pytest.approx(0.99)
    assert C.ALPHA_MIN == pytest.approx(1 / 255) and C.T_MIN == 1e-4 and C.TILE_SIZE == 16
    assert C.EPS2D == pytest.approx(0.3) and C.EXTENT_MAX == pytest.approx(3.33)
    kernels_src = [p for p in C.HEADER.parent.iterdir() if p.suffix in (".cpp", ".cu") and "raster" in p.name]
    assert kernels_src
    for src in kernels_src:
        text = src.read_text()
        assert '#include "genls_constants.h"' in text or '#include "genls_math.h"' in text, src.name


def test_genls_exp_is_accurate():
    x = torch.linspace(-87, 0, 200_001)
    y = torch_backend._exp(x).double()
    ref = torch.exp(x.double())
    assert (((y - ref) / ref).abs().max() < 2**-23).item()
    assert torch_backend._exp(torch.zeros(1)).item() == 1.0


# ---------------------------------------------------------------------------- cuda
# The CUDA module is compared with the torch reference and, stage by stage, with the CPU kernel
# (same header, same float rounding: identical projected inputs give identical skip/stop
# decisions). The same checks run on the CUDA sources compiled for the host against an
# emulation of the CUDA runtime (tests/cuda_emu), so the kernels' logic is tested where there is
# no GPU; the real CUDA runs need a GPU, or `python -m genls_cli.selfcheck` on a GPU machine.

KERNEL_FUNCTIONS = ("project_forward", "project_backward", "bin_tiles", "rasterize_forward", "rasterize_backward")
has_gpu = torch.cuda.is_available()
needs_gpu = pytest.mark.skipif(not has_gpu, reason="no GPU: the CUDA kernel is only compiled here")


def load_emulated_cuda():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).with_name("cuda_emu") / "build_emu.py"
    spec = importlib.util.spec_from_file_location("genls_cuda_emu_build", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.load_emulated_cuda()


def cuda_interface(kind):
    """(kernel module, backend for grads_of, device) for the real CUDA module or its host emulation."""
    if kind == "cuda":
        if not has_gpu:
            pytest.skip("no GPU")
        return load_cuda_kernels(required=True), "cuda", "cuda"
    if CPU is None:
        pytest.skip("no C++ compiler")
    mod = load_emulated_cuda()
    return mod, mod, "cpu"


@pytest.mark.skipif(torch.version.cuda is None or not nvcc_available(), reason="needs nvcc and a CUDA build of torch")
def test_cuda_extension_compiles(monkeypatch):
    import os

    monkeypatch.delenv("TORCH_CUDA_ARCH_LIST", raising=False)
    load_cuda_kernels.cache_clear()  # built (or found built) here, under the arch list chosen here
    mod = load_cuda_kernels(required=True)
    for name in KERNEL_FUNCTIONS:
        assert callable(getattr(mod, name)), name
    # the arch list chosen for this build (without a GPU: 8.0+PTX) does not outlive it
    assert torch.cuda.is_available() or "TORCH_CUDA_ARCH_LIST" not in os.environ


def check_against_references(kind, channels, size, with_background):
    mod, backend, device = cuda_interface(kind)
    width, height = size
    viewmat, K = camera(width, height)
    scene = random_scene(n=160, channels=channels, seed=channels)
    means, quats, scales, opac, feats = scene
    bg = torch.linspace(0.1, 0.9, channels) if with_background else None
    on = lambda t: t.detach().clone().to(device)  # noqa: E731
    back = lambda ts: [t.cpu() for t in ts]  # noqa: E731

    # Stage 1, projection, against the CPU kernel from the same inputs.
    p_cpu = CPU.project_forward(means, quats, scales, opac, viewmat, K, width, height, False)
    p_mod = back(mod.project_forward(*map(on, (means, quats, scales, opac, viewmat, K)), width, height, False))
    assert torch.equal(p_mod[3], p_cpu[3]), "radii"
    for name, a, b in zip(["means2d", "conics", "depths", "radii", "opacities"], p_mod, p_cpu):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6, msg=name)

    # Stage 2, binning, from the reference projection: the CPU kernel's lists, element for element.
    ref = torch_backend.project(means, quats, scales, opac, viewmat, K, width, height)
    m2d, con, op, dep = [t.detach().contiguous() for t in (ref.means2d, ref.conics, ref.opacities, ref.depths)]
    rad = ref.radii
    bins_cpu = CPU.bin_tiles(m2d, rad, dep, width, height)
    bins_mod = back(mod.bin_tiles(on(m2d), on(rad), on(dep), width, height))
    for name, a, b in zip(["tile_offsets", "gauss_ids", "key_slot", "gauss_offsets"], bins_mod, bins_cpu):
        assert torch.equal(a, b), name

    # Stage 3, compositing the same inputs: the same decisions, so t_final and last are identical.
    bgk = bg if bg is not None else feats.new_zeros(0)
    f_cpu = CPU.rasterize_forward(m2d, con, op, feats, bgk, rad, bins_cpu[0], bins_cpu[1], width, height)
    f_mod = back(
        mod.rasterize_forward(*map(on, (m2d, con, op, feats, bgk, rad, bins_cpu[0], bins_cpu[1])), width, height)
    )
    assert torch.equal(f_mod[1], f_cpu[1]), "t_final"
    assert torch.equal(f_mod[2], f_cpu[2]), "last"
    assert (f_mod[0] - f_cpu[0]).abs().max().item() <= 1e-6
    # ... and against the torch reference, forward and backward through autograd.
    a = [t.clone().requires_grad_(True) for t in (m2d, con, op, feats)]
    b = [on(t).requires_grad_(True) for t in (m2d, con, op, feats)]
    img_t, alpha_t = torch_backend.rasterize_pixels(*a, bg, rad, dep, width, height)
    img_m, alpha_m = kernels.rasterize_pixels(mod, *b, None if bg is None else on(bg), on(rad), on(dep), width, height)
    assert (img_t - img_m.detach().cpu()).abs().max().item() < 1e-5
    assert (alpha_t - alpha_m.detach().cpu()).abs().max().item() < 1e-5
    g = torch.Generator().manual_seed(3)
    w_img, w_alpha = torch.randn(img_t.shape, generator=g), torch.randn(alpha_t.shape, generator=g)
    ((img_t * w_img).sum() + (alpha_t * w_alpha).sum()).backward()
    ((img_m * w_img.to(device)).sum() + (alpha_m * w_alpha.to(device)).sum()).backward()
    for name, x, y in zip(["means2d", "conics", "opacities", "features"], a, b):
        assert_grad_close(x.grad, y.grad.cpu(), name)

    # End to end, against the torch reference, as the CPU kernel is tested.
    ref_out, g_ref = grads_of("torch", scene, viewmat, K, width, height, background=bg)
    out, g_mod = grads_of(backend, scene, viewmat, K, width, height, background=bg, device=device)
    assert torch.equal(ref_out.radii, out.radii)
    assert (out.image - ref_out.image).abs().max().item() < 1e-5
    assert (out.alpha - ref_out.alpha).abs().max().item() < 1e-5
    for name, x, y in zip(["means", "quats", "scales", "opacities", "features", "background"], g_ref, g_mod):
        assert torch.isfinite(y).all(), name
        assert_grad_close(x, y, name)


@needs_gpu
@pytest.mark.parametrize("with_background", [True, False])
@pytest.mark.parametrize("size", [(67, 45), (17, 9)])
@pytest.mark.parametrize("channels", [1, 3, 16, 19, 48, 70])
def test_cuda_matches_torch(channels, size, with_background):
    check_against_references("cuda", channels, size, with_background)


# Every channel path once: exact capacities 1 and 3, 19 in the 32-capacity path, 48, the generic
# path (70); the partial edge tiles of 17x9 and 67x45; with and without background. The emulation
# runs every CUDA thread of a block on the host, slowly, so the wide image is tested once.
@needs_cpu
@pytest.mark.parametrize(
    "channels,size,with_background",
    [
        (1, (17, 9), True),
        (3, (67, 45), False),
        (16, (17, 9), False),
        (19, (17, 9), False),
        (48, (17, 9), True),
        (70, (17, 9), True),
    ],
)
def test_cuda_sources_emulated_on_host_match_torch(channels, size, with_background):
    check_against_references("emulated", channels, size, with_background)


@pytest.mark.parametrize("kind", ["emulated", pytest.param("cuda", marks=needs_gpu)])
@pytest.mark.parametrize("antialias", [False, True])
def test_cuda_interface_antialiased(kind, antialias):
    mod, backend, device = cuda_interface(kind)
    viewmat, K = camera(48, 40)
    scene = random_scene(n=120, channels=4, seed=7)
    ref, g_ref = grads_of("torch", scene, viewmat, K, 48, 40, antialias=antialias)
    out, g_mod = grads_of(backend, scene, viewmat, K, 48, 40, antialias=antialias, device=device)
    assert (out.image - ref.image).abs().max().item() < 1e-5
    vis = ref.radii[:, 0] > 0
    torch.testing.assert_close(out.opacities[vis], ref.opacities[vis].detach())
    for name, a, b in zip(["means", "quats", "scales", "opacities", "features"], g_ref, g_mod):
        assert_grad_close(a, b, name)


@pytest.mark.parametrize("kind", ["emulated", pytest.param("cuda", marks=needs_gpu)])
@pytest.mark.parametrize("case", ["clamp", "stop", "skip"])
def test_cuda_interface_hand_computed_pixel(kind, case):
    mod, backend, device = cuda_interface(kind)
    if case == "clamp":
        opac, cols = [1.0], [[1.0, 0.0]]
    elif case == "stop":
        opac, cols = [0.99, 0.99, 0.5], [[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]]
    else:
        opac, cols = [0.6, 0.0038, 0.5], [[0.2, 0.4], [50.0, 50.0], [1.0, 0.0]]
    scene, viewmat, K = stacked_at_pixel_centre(opac, cols)
    bg = torch.tensor([0.25, 0.75])
    out, _ = grads_of(backend, scene, viewmat, K, 3, 3, background=bg, device=device)
    expected, alpha = composite_by_hand([min(o, 1.0) for o in opac], cols, bg.numpy())
    np.testing.assert_allclose(out.image[1, 1].detach().numpy(), expected, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out.alpha[1, 1, 0].item(), alpha, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("kind", ["emulated", pytest.param("cuda", marks=needs_gpu)])
def test_cuda_interface_empty_view_and_zero_gaussians(kind):
    mod, backend, device = cuda_interface(kind)
    viewmat, K = camera(20, 12)
    scene = random_scene(n=30, channels=3, mix=False)
    scene[0][:, 2] = -5.0  # everything behind the camera
    bg = torch.tensor([0.1, 0.2, 0.3])
    out, grads = grads_of(backend, scene, viewmat, K, 20, 12, background=bg, device=device)
    assert (out.radii == 0).all()
    torch.testing.assert_close(out.image.detach(), bg.expand(12, 20, 3))
    assert (out.alpha == 0).all()
    for t in grads[:-1]:
        assert t is None or (t == 0).all()
    empty = [torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 2)]
    out, _ = grads_of(backend, empty, viewmat, K, 10, 10, device=device)
    assert out.image.shape == (10, 10, 2) and (out.image == 0).all() and (out.alpha == 0).all()


@needs_gpu
def test_cuda_garden_stagewise_exact_and_end_to_end(garden_path):
    mod = load_cuda_kernels(required=True)
    for channels in (3, 48):
        scene, viewmat, K, width, height = garden_npz(garden_path, channels=channels)
        means, quats, scales, opac, feats = scene
        ref = torch_backend.project(means, quats, scales, opac, viewmat, K, width, height)
        cuda = lambda t: t.detach().contiguous().cuda()  # noqa: E731
        rad = mod.project_forward(*map(cuda, scene[:4]), cuda(viewmat), cuda(K), width, height, False)[3].cpu()
        assert (rad == ref.radii).all(1).float().mean() > 0.9999
        inputs = [t.detach().clone() for t in (ref.means2d, ref.conics, ref.opacities, feats)]
        a = [t.clone().requires_grad_(True) for t in inputs]
        b = [cuda(t).requires_grad_(True) for t in inputs]
        img_t, alpha_t = torch_backend.rasterize_pixels(*a, None, ref.radii, ref.depths.detach(), width, height)
        img_c, alpha_c = kernels.rasterize_pixels(mod, *b, None, cuda(ref.radii), cuda(ref.depths), width, height)
        assert (img_t - img_c.detach().cpu()).abs().max().item() < 1e-5
        assert (alpha_t - alpha_c.detach().cpu()).abs().max().item() < 1e-5
        w = torch.rand(img_t.shape, generator=torch.Generator().manual_seed(3))
        (img_t * w).sum().backward()
        (img_c * w.cuda()).sum().backward()
        for name, x, y in zip(["means2d", "conics", "opacities", "features"], a, b):
            assert_grad_close(x.grad, y.grad.cpu(), name)
        g_ref = grads_of("torch", scene, viewmat, K, width, height)
        g_cuda = grads_of("cuda", scene, viewmat, K, width, height, device="cuda")
        diff = (g_ref[0].image - g_cuda[0].image).abs()
        assert (diff < 1e-5).float().mean() > 0.999
        assert diff.max().item() < 0.05
        for name, x, y in zip(["means", "quats", "scales", "opacities", "features"], g_ref[1], g_cuda[1]):
            assert ((x - y).norm() / x.norm()).item() < 1e-3, name


@needs_gpu
def test_cuda_rejects_host_tensors_and_wrong_dtypes():
    mod = load_cuda_kernels(required=True)
    viewmat, K = camera(10, 10)
    means, quats, scales, opac, _ = random_scene(n=5, channels=3, mix=False)
    with pytest.raises(RuntimeError, match="CUDA tensor"):
        mod.project_forward(means, quats, scales, opac, viewmat, K, 10, 10, False)
    with pytest.raises(RuntimeError, match="float32"):
        mod.project_forward(means.cuda().double(), quats.cuda(), scales.cuda(), opac.cuda(), viewmat, K, 10, 10, False)
    with pytest.raises(ValueError, match="float32"):
        rasterize(
            *[t.cuda().double() for t in random_scene(n=5, channels=3, mix=False)],
            viewmat.cuda(),
            K.cuda(),
            10,
            10,
            backend="cuda",
        )
