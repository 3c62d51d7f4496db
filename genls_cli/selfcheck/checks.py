"""The agreement checks of the self-check: a kernel module (the CUDA one, or any module with the
same five functions) against the CPU kernel, stage by stage from identical inputs, and against
the torch reference, end to end with gradients; hand-computed pixels; empty views; bad inputs.

Each check returns a short detail string, raises AssertionError on a disagreement and
:class:`genls_cli.selfcheck.table.Skip` when it does not apply.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from genls_cli.ops import kernels, rasterize, torch_backend
from genls_cli.selfcheck.table import Skip
from genls_cli.selfcheck.workloads import random_scene
from genls_cli.selfcheck.workloads import test_camera as camera

FUNCTIONS = ("project_forward", "project_backward", "bin_tiles", "rasterize_forward", "rasterize_backward")


def rel_err(ref, got) -> tuple[float, float]:
    """(normwise relative error, max abs error relative to the largest |ref|)."""
    ref, got = ref.double().cpu(), got.double().cpu()
    scale = ref.abs().max().item()
    if scale == 0:
        return (0.0 if got.abs().max().item() == 0 else math.inf), got.abs().max().item()
    return ((ref - got).norm() / ref.norm()).item(), (ref - got).abs().max().item() / scale


def assert_grads(refs, gots, names, rtol=1e-3) -> float:
    worst = 0.0
    for name, a, b in zip(names, refs, gots):
        if a is None and b is None:
            continue
        assert b is not None and a is not None, f"{name}: gradient missing"
        assert bool(torch.isfinite(b).all()), f"{name}: non-finite gradient"
        l2, mx = rel_err(a, b)
        assert l2 < rtol and mx <= rtol, f"{name}: rel L2 {l2:.2e}, max {mx:.2e} (limit {rtol:g})"
        worst = max(worst, l2, mx)
    return worst


class Kernels:
    """The module under test and how to reach it: the CUDA module through rasterize(backend='cuda')
    (``via_rasterize``), or any module with the same functions called directly on ``device`` (the
    test suite passes its host build of the CUDA sources, tests/cuda_emu, to check these checks)."""

    def __init__(self, mod, device: str, via_rasterize: bool):
        missing = [f for f in FUNCTIONS if not callable(getattr(mod, f, None))]
        assert not missing, f"the kernel module lacks {missing}"
        self.mod, self.device, self.via_rasterize = mod, device, via_rasterize

    def render(self, scene, viewmat, K, width, height, background=None, antialias=False):
        if self.via_rasterize:
            return rasterize(
                *scene, viewmat, K, width, height, background=background, backend="cuda", antialias=antialias
            )
        m2d, con, dep, rad, op = kernels.project(self.mod, *scene[:4], viewmat, K, width, height, antialias)
        image, alpha = kernels.rasterize_pixels(self.mod, m2d, con, op, scene[4], background, rad, dep, width, height)
        return image, alpha, rad


def render_and_grads(render, scene, viewmat, K, width, height, device, background=None, antialias=False, seed=1):
    """Image, alpha, radii and the gradients of a seeded random loss, all on the CPU."""
    ins = [t.detach().clone().to(device).requires_grad_(True) for t in scene]
    bg = background.detach().clone().to(device).requires_grad_(True) if background is not None else None
    out = render(ins, viewmat.to(device), K.to(device), width, height, bg, antialias)
    image, alpha, radii = (out.image, out.alpha, out.radii) if hasattr(out, "image") else out
    g = torch.Generator().manual_seed(seed)
    w_img = torch.randn(image.shape, generator=g).to(device)
    w_alpha = torch.randn(alpha.shape, generator=g).to(device)
    ((image * w_img).sum() + (alpha * w_alpha).sum()).backward()
    grads = [t.grad for t in ins] + ([bg.grad] if bg is not None else [])
    return (image.detach().cpu(), alpha.detach().cpu(), radii.cpu(), [None if t is None else t.cpu() for t in grads])


def torch_render(ins, viewmat, K, width, height, bg, antialias):
    return rasterize(*ins, viewmat, K, width, height, background=bg, backend="torch", antialias=antialias)


def cpu_render(ins, viewmat, K, width, height, bg, antialias):
    return rasterize(*ins, viewmat, K, width, height, background=bg, backend="cpu", antialias=antialias)


def check_stagewise(kern: Kernels, cpu, scene, viewmat, K, width, height, background):
    """Projection, binning, compositing fwd/bwd of the module against the CPU kernel and the torch reference."""
    dev = kern.device
    on = lambda t: t.detach().clone().contiguous().to(dev)  # noqa: E731
    means, quats, scales, opac, feats = scene
    notes = []
    # projection: the same header and rounding as the CPU kernel (logf aside: it only sets radii)
    p_cpu = cpu.project_forward(means, quats, scales, opac, viewmat, K, width, height, False)
    p_mod = [
        t.cpu()
        for t in kern.mod.project_forward(*map(on, (means, quats, scales, opac, viewmat, K)), width, height, False)
    ]
    same_radii = (p_mod[3] == p_cpu[3]).all(1).float().mean().item()
    assert same_radii > 0.9999, f"radii agree for only {same_radii:.5f} of the Gaussians"
    vis = (p_cpu[3] > 0).all(1) & (p_mod[3] == p_cpu[3]).all(1)
    diffs = [(p_mod[i][vis] - p_cpu[i][vis]).abs().max().item() if vis.any() else 0.0 for i in (0, 1, 2, 4)]
    assert max(diffs) < 1e-3 and diffs[1] < 1e-5, f"projection differs from the CPU kernel: {diffs}"
    bitwise = all(torch.equal(p_mod[i][vis], p_cpu[i][vis]) for i in (0, 1, 2, 4))
    notes.append(f"proj radii {same_radii:.5f} {'bitwise' if bitwise else f'max|d| {max(diffs):.1e}'}")

    # binning from the reference projection: the CPU kernel's lists element for element
    ref = torch_backend.project(means, quats, scales, opac, viewmat, K, width, height)
    m2d, con, op, dep = [t.detach().contiguous() for t in (ref.means2d, ref.conics, ref.opacities, ref.depths)]
    rad = ref.radii
    b_cpu = cpu.bin_tiles(m2d, rad, dep, width, height)
    b_mod = [t.cpu() for t in kern.mod.bin_tiles(on(m2d), on(rad), on(dep), width, height)]
    for name, a, b in zip(["tile_offsets", "gauss_ids", "key_slot", "gauss_offsets"], b_cpu, b_mod):
        assert torch.equal(a, b), f"bin_tiles {name} differs from the CPU kernel"
    notes.append(f"bins exact ({b_cpu[1].numel()} keys)")

    # compositing from identical inputs: identical decisions
    bgk = background if background is not None else feats.new_zeros(0)
    f_cpu = cpu.rasterize_forward(m2d, con, op, feats, bgk, rad, b_cpu[0], b_cpu[1], width, height)
    f_mod = [
        t.cpu()
        for t in kern.mod.rasterize_forward(
            *map(on, (m2d, con, op, feats, bgk, rad, b_cpu[0], b_cpu[1])), width, height
        )
    ]
    assert torch.equal(f_mod[2], f_cpu[2]), f"last differs at {(f_mod[2] != f_cpu[2]).sum().item()} pixels"
    assert torch.equal(f_mod[1], f_cpu[1]), f"t_final differs at {(f_mod[1] != f_cpu[1]).sum().item()} pixels"
    d_img = (f_mod[0] - f_cpu[0]).abs().max().item()
    assert d_img <= 1e-6, f"image differs from the CPU kernel by {d_img:.2e}"
    notes.append(f"fwd t_final/last exact, img |d| {d_img:.0e}")

    # forward and backward against the torch reference (autograd)
    a = [t.clone().requires_grad_(True) for t in (m2d, con, op, feats)]
    b = [on(t).requires_grad_(True) for t in (m2d, con, op, feats)]
    img_t, alpha_t = torch_backend.rasterize_pixels(*a, background, rad, dep, width, height)
    img_m, alpha_m = kernels.rasterize_pixels(
        kern.mod, *b, None if background is None else on(background), on(rad), on(dep), width, height
    )
    d_ref = max(
        (img_t - img_m.detach().cpu()).abs().max().item(), (alpha_t - alpha_m.detach().cpu()).abs().max().item()
    )
    assert d_ref < 1e-5, f"image/alpha differ from the torch reference by {d_ref:.2e}"
    g = torch.Generator().manual_seed(3)
    w_img, w_alpha = torch.randn(img_t.shape, generator=g), torch.randn(alpha_t.shape, generator=g)
    ((img_t * w_img).sum() + (alpha_t * w_alpha).sum()).backward()
    ((img_m * w_img.to(dev)).sum() + (alpha_m * w_alpha.to(dev)).sum()).backward()
    worst = assert_grads(
        [t.grad for t in a], [t.grad.cpu() for t in b], ["v_means2d", "v_conics", "v_opac", "v_features"]
    )
    notes.append(f"vs torch img {d_ref:.0e} grads {worst:.0e}")
    return "; ".join(notes)


def compare_end_to_end(render, device, scene, viewmat, K, width, height, background, antialias=False):
    """``render`` (see :func:`render_and_grads`) on ``device`` against the torch reference on the CPU:
    the same radii, image and alpha to 1e-5, every gradient to 1e-3."""
    ref = render_and_grads(torch_render, scene, viewmat, K, width, height, "cpu", background, antialias)
    got = render_and_grads(render, scene, viewmat, K, width, height, device, background, antialias)
    assert torch.equal(ref[2], got[2]), f"radii differ for {(ref[2] != got[2]).any(1).sum().item()} Gaussians"
    d = max((ref[0] - got[0]).abs().max().item(), (ref[1] - got[1]).abs().max().item())
    assert d < 1e-5, f"image/alpha differ from the torch reference by {d:.2e}"
    names = ["means", "quats", "scales", "opacities", "features", "background"]
    worst = assert_grads(ref[3], got[3], names)
    return f"img {d:.0e}, grads {worst:.0e}"


def check_end_to_end(kern: Kernels, scene, viewmat, K, width, height, background, antialias=False):
    return compare_end_to_end(kern_render(kern), kern.device, scene, viewmat, K, width, height, background, antialias)


def kern_render(kern: Kernels):
    return lambda ins, vm, K, w, h, bg, aa: kern.render(ins, vm, K, w, h, bg, aa)


def check_hand_pixels(kern: Kernels):
    """Gaussians centred on one pixel centre, alpha = opacity there: clamp, stop and skip rules by hand."""
    cases = {
        "clamp": ([1.0], [[1.0, 0.0]]),
        "stop": ([0.99, 0.99, 0.5], [[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]]),
        "skip": ([0.6, 0.0038, 0.5], [[0.2, 0.4], [50.0, 50.0], [1.0, 0.0]]),
    }
    bg = torch.tensor([0.25, 0.75])
    for name, (opac, cols) in cases.items():
        n = len(opac)
        K = torch.tensor([[10.0, 0, 1.5], [0, 10.0, 1.5], [0, 0, 1]])
        depth = torch.arange(1, n + 1, dtype=torch.float32) * 2.0
        means = torch.stack([torch.zeros(n), torch.zeros(n), depth], 1)
        scene = [
            means,
            torch.tensor([[1.0, 0, 0, 0]] * n),
            torch.full((n, 3), 0.05) * depth[:, None],
            torch.tensor(opac),
            torch.tensor(cols),
        ]
        image, alpha, _, _ = render_and_grads(kern_render(kern), scene, torch.eye(4), K, 3, 3, kern.device, bg)
        T, out = 1.0, np.zeros(2)
        for a, c in zip(opac, cols):
            a = min(np.float32(0.99), np.float32(a))
            if a < np.float32(1 / 255):
                continue
            if T * float(np.float32(1) - a) <= 1e-4:
                break
            out += np.asarray(c) * float(a) * T
            T *= float(np.float32(1) - a)
        expected = out + T * bg.numpy()
        assert np.allclose(image[1, 1].numpy(), expected, rtol=1e-6, atol=1e-6), f"{name}: {image[1, 1]} vs {expected}"
        assert abs(alpha[1, 1, 0].item() - (1 - T)) < 1e-6, f"{name}: alpha"
    return "clamp, stop, skip"


def check_empty(kern: Kernels):
    viewmat, K = camera(20, 12)
    scene = random_scene(n=30, channels=3)
    scene[0][:, 2] = -5.0
    bg = torch.tensor([0.1, 0.2, 0.3])
    image, alpha, radii, grads = render_and_grads(kern_render(kern), scene, viewmat, K, 20, 12, kern.device, bg)
    assert (radii == 0).all() and (alpha == 0).all(), "an all-behind view drew something"
    assert torch.allclose(image, bg.expand(12, 20, 3)), "an empty view is not the background"
    assert all(g is None or (g == 0).all() for g in grads[:-1]), "an empty view has non-zero gradients"
    empty = [torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 2)]
    image, alpha, _, _ = render_and_grads(kern_render(kern), empty, viewmat, K, 10, 10, kern.device)
    assert image.shape == (10, 10, 2) and (image == 0).all() and (alpha == 0).all(), "zero Gaussians"
    return "all-behind view and zero Gaussians"


def check_bad_inputs(kern: Kernels):
    if not kern.via_rasterize:
        raise Skip("checks the CUDA backend's refusals; this module is called directly")
    viewmat, K = camera(10, 10)
    means, quats, scales, opac, feats = random_scene(n=5)
    try:
        kern.mod.project_forward(means, quats, scales, opac, viewmat, K, 10, 10, False)
    except RuntimeError as e:
        assert "CUDA tensor" in str(e), str(e)
    else:
        raise AssertionError("host tensors were accepted")
    try:
        rasterize(
            *[t.cuda().double() for t in (means, quats, scales, opac, feats)],
            viewmat.cuda(),
            K.cuda(),
            10,
            10,
            backend="cuda",
        )
    except ValueError as e:
        assert "float32" in str(e), str(e)
    else:
        raise AssertionError("float64 was accepted by backend 'cuda'")
    return "host tensors and float64 refused"


def check_scene_stagewise(kern: Kernels, scene, viewmat, K, width, height):
    """A large scene (the garden): compositing of the reference projection against the torch reference
    (fwd, bwd), and end to end against the CPU kernel (projection ulps may flip a decision)."""
    means, quats, scales, opac, feats = scene
    dev = kern.device
    on = lambda t: t.detach().clone().contiguous().to(dev)  # noqa: E731
    ref = torch_backend.project(means, quats, scales, opac, viewmat, K, width, height)
    rad = kern.mod.project_forward(*map(on, scene[:4]), on(viewmat), on(K), width, height, False)[3].cpu()
    same = (rad == ref.radii).all(1).float().mean().item()
    assert same > 0.9999, f"radii agree for only {same:.5f}"
    inputs = [t.detach().clone() for t in (ref.means2d, ref.conics, ref.opacities, feats)]
    a = [t.clone().requires_grad_(True) for t in inputs]
    b = [on(t).requires_grad_(True) for t in inputs]
    img_t, alpha_t = torch_backend.rasterize_pixels(*a, None, ref.radii, ref.depths.detach(), width, height)
    img_m, alpha_m = kernels.rasterize_pixels(kern.mod, *b, None, on(ref.radii), on(ref.depths), width, height)
    d = max((img_t - img_m.detach().cpu()).abs().max().item(), (alpha_t - alpha_m.detach().cpu()).abs().max().item())
    assert d < 1e-5, f"stage-wise image differs from the torch reference by {d:.2e}"
    w = torch.rand(img_t.shape, generator=torch.Generator().manual_seed(3))
    (img_t * w).sum().backward()
    (img_m * w.to(dev)).sum().backward()
    worst = assert_grads(
        [t.grad for t in a], [t.grad.cpu() for t in b], ["v_means2d", "v_conics", "v_opac", "v_features"]
    )
    r_cpu = render_and_grads(cpu_render, scene, viewmat, K, width, height, "cpu")
    r_mod = render_and_grads(kern_render(kern), scene, viewmat, K, width, height, dev)
    diff = (r_cpu[0] - r_mod[0]).abs()
    frac = (diff < 1e-5).float().mean().item()
    assert frac > 0.999 and diff.max().item() < 0.05, (
        f"end to end: {frac:.5f} of pixels within 1e-5, max {diff.max():.2e}"
    )
    rels = [((x - y).norm() / x.norm()).item() for x, y in zip(r_cpu[3], r_mod[3])]
    assert max(rels) < 1e-3, f"end-to-end gradients differ from the CPU kernel's: {rels}"
    return (
        f"{width}x{height} radii {same:.5f}; stage img {d:.0e} grads {worst:.0e}; "
        f"e2e vs cpu {frac:.5f} px, grads {max(rels):.0e}"
    )


def check_cpu_vs_torch(scene, viewmat, K, width, height, background):
    """The CPU kernel against the torch reference (the part that runs without a GPU)."""
    return compare_end_to_end(cpu_render, "cpu", scene, viewmat, K, width, height, background)


def check_gsplat_projection(scene, viewmat, K, width, height):
    """genls's torch projection against gsplat's pure-torch reference (``gsplat.cuda._torch_impl``,
    runs on the CPU), with the inputs converted to gsplat's conventions: means2d, depths and conics
    of every Gaussian genls keeps agree to float32 rounding, genls keeps no Gaussian gsplat culls,
    and genls's opacity-aware radii are at most gsplat's fixed 3.33-sigma ones."""
    from genls_cli.selfcheck import gsplat_compare

    g = gsplat_compare.to_gsplat(scene, viewmat, K)
    back = gsplat_compare.from_gsplat(g)
    same = all(torch.equal(a, b) for a, b in zip([*back[0], back[1], back[2]], [*scene, viewmat, K]))
    assert same and back[3] is None, "to_gsplat / from_gsplat do not round-trip"
    assert g["viewmats"].shape == (1, 4, 4) and g["Ks"].shape == (1, 3, 3), "gsplat takes batched cameras"
    radii, means2d, depths, conics = gsplat_compare.torch_projection(g, width, height)
    ref = torch_backend.project(*scene[:4], viewmat, K, width, height)
    vis = (ref.radii > 0).all(1)
    assert vis.any(), "nothing visible"
    extra = int((vis & ~(radii > 0).all(1)).sum())
    assert extra == 0, f"genls keeps {extra} Gaussians that gsplat culls"
    assert bool((ref.radii[vis] <= radii[vis]).all()), "genls's radii exceed gsplat's 3.33-sigma bound"
    d_m = (ref.means2d[vis] - means2d[vis]).abs().max().item()
    d_z = (ref.depths[vis] - depths[vis]).abs().max().item()
    c_scale = conics[vis].abs().amax(1, keepdim=True)
    d_c = ((ref.conics[vis] - conics[vis]).abs() / c_scale).max().item()
    assert d_m < 1e-3 and d_z < 1e-5 and d_c < 1e-4, f"means2d {d_m:.1e}, depths {d_z:.1e}, conics (rel) {d_c:.1e}"
    return f"{int(vis.sum())} Gaussians: means2d {d_m:.0e} px, depths {d_z:.0e}, conics {d_c:.0e} rel"
