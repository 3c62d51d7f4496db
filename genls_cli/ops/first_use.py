"""The first use of a compiled kernel on a device is checked against the torch backend.

The CUDA kernel is tested in CI only through a host emulation of its sources (tests/cuda_emu): a
real GPU, its compiler and its driver may still build something that computes differently. So
the first time a kernel is used on a device (per device name, kernel build and torch version) a
small fixed scene is rendered forward and backward with it and with the torch backend on the
same device (:func:`disagreement`). The verdict is cached under the kernels' cache root; where
they disagree beyond the tolerance of docs/design.md ("Rasterizer numerics": image and alpha
within ``IMAGE_TOL``, every gradient within ``GRAD_TOL`` of the reference's norm), one line says
so on stderr and the run uses the torch backend. The check is a function of two renderers, so
the tests run it on the CPU with the C++ kernel (a real agreement) and with a broken one.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path

import torch

IMAGE_TOL = 1e-4  # max |image − reference| and |alpha − reference| on the check scene
GRAD_TOL = 1e-3  # |grad − reference| / |reference| for every differentiable input
WIDTH, HEIGHT, CHANNELS = 48, 32, 5

Renderer = Callable[..., tuple]  # (means, quats, scales, opacities, features, viewmat, K, w, h, bg) -> (image, alpha)


def check_scene(device) -> dict:
    """The fixed scene: 40 Gaussians in front of a pinhole camera, opacities and extents chosen
    so that no alpha sits near the 1/255 skip (a rounding-level difference there would flip a
    decision, not reveal a bug), 5 channels and a background."""
    g = torch.Generator().manual_seed(20240)
    n = 40
    means = torch.cat([(torch.rand(n, 2, generator=g) - 0.5) * 1.6, 2.5 + torch.rand(n, 1, generator=g) * 2], 1)
    scene = {
        "means": means,
        "quats": torch.randn(n, 4, generator=g),
        "scales": 0.08 + 0.12 * torch.rand(n, 3, generator=g),
        "opacities": 0.3 + 0.6 * torch.rand(n, generator=g),
        "features": torch.randn(n, CHANNELS, generator=g),
        "background": torch.rand(CHANNELS, generator=g),
        "viewmat": torch.eye(4),
        "K": torch.tensor([[40.0, 0, WIDTH / 2], [0, 40.0, HEIGHT / 2], [0, 0, 1]]),
        "w_image": torch.randn(HEIGHT, WIDTH, CHANNELS, generator=g),
        "w_alpha": torch.randn(HEIGHT, WIDTH, 1, generator=g),
    }
    return {k: v.to(device) for k, v in scene.items()}


DIFFERENTIABLE = ("means", "quats", "scales", "opacities", "features", "background")


def render_with_grads(render: Renderer, scene: dict) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """(image, alpha, {input: gradient}) of a weighted sum of image and alpha."""
    ins = {k: scene[k].detach().clone().requires_grad_(True) for k in DIFFERENTIABLE}
    image, alpha = render(
        ins["means"], ins["quats"], ins["scales"], ins["opacities"], ins["features"],
        scene["viewmat"], scene["K"], WIDTH, HEIGHT, ins["background"],
    )  # fmt: skip
    ((image * scene["w_image"]).sum() + (alpha * scene["w_alpha"]).sum()).backward()
    return image.detach(), alpha.detach(), {k: v.grad for k, v in ins.items()}


def disagreement(reference: Renderer, candidate: Renderer, device) -> str | None:
    """None when ``candidate`` renders the check scene like ``reference`` (forward and backward,
    within the tolerances), else what differs, in a few words."""
    scene = check_scene(device)
    try:
        ref = render_with_grads(reference, scene)
        got = render_with_grads(candidate, scene)
    except Exception as e:  # a kernel that crashes on the device disagrees too
        return f"it failed: {str(e).splitlines()[0] if str(e) else type(e).__name__}"
    for name, a, b in (("image", ref[0], got[0]), ("alpha", ref[1], got[1])):
        d = float((a - b).abs().max()) if torch.isfinite(b).all() else float("inf")
        if not d <= IMAGE_TOL:
            return f"{name} differs by {d:.3g} (tolerance {IMAGE_TOL:g})"
    for name in DIFFERENTIABLE:
        a, b = ref[2][name], got[2][name]
        if b is None:
            return f"no gradient for {name}"
        rel = float((a - b).norm() / a.norm().clamp_min(1e-12))
        if not rel <= GRAD_TOL:
            return f"the gradient of {name} differs by {rel:.3g} of its norm (tolerance {GRAD_TOL:g})"
    return None


def kernel_renderer(mod) -> Renderer:
    """The kernel backend of :func:`genls_cli.ops.rasterize` with the module ``mod``."""
    from genls_cli.ops import kernels

    def render(means, quats, scales, opacities, features, viewmat, K, width, height, background):
        m2d, conics, depths, radii, opac = kernels.project(
            mod, means, quats, scales, opacities, viewmat, K, width, height, False
        )
        return kernels.rasterize_pixels(mod, m2d, conics, opac, features, background, radii, depths, width, height)

    return render


def torch_renderer(means, quats, scales, opacities, features, viewmat, K, width, height, background):
    from genls_cli.ops import torch_backend

    p = torch_backend.project(means, quats, scales, opacities, viewmat, K, width, height, False)
    return torch_backend.rasterize_pixels(
        p.means2d, p.conics, p.opacities, features, background, p.radii, p.depths, width, height
    )


def check_key(name: str, mod, device) -> str:
    """Device name, kernel build (its build folder: source hash, flags, architectures) and torch."""
    device = torch.device(device)
    dev = (
        torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"cpu:{torch.backends.cpu.get_cpu_capability()}"
    )
    build = Path(getattr(mod, "__file__", "") or "").parent.name or type(mod).__name__
    return f"{name}|{dev}|{build}|torch {torch.__version__}"


def verdict_path(key: str) -> Path:
    from genls_cli.cache_root import cache_dir

    return cache_dir("kernels") / "first_use" / (hashlib.sha256(key.encode()).hexdigest()[:24] + ".json")


_session: dict[str, str | None] = {}


def kernel_ok(name: str, mod, device, reference: Renderer = torch_renderer) -> bool:
    """Whether the kernel ``mod`` may serve backend ``name`` on ``device``: the cached verdict of
    :func:`disagreement` against ``reference``, made now on first use. A failing verdict is said
    in one line on stderr (once a process)."""
    key = check_key(name, mod, device)
    if key not in _session:
        path = verdict_path(key)
        try:
            doc = json.loads(path.read_text())
            reason = doc["disagreement"] if doc.get("key") == key else _check(key, mod, device, reference, path)
        except (OSError, ValueError, KeyError):
            reason = _check(key, mod, device, reference, path)
        _session[key] = reason
        if reason is not None:
            print(
                f"genls: the {name} kernel disagrees with the torch backend on {key.split('|')[1]} ({reason}); "
                "using the torch backend (docs/design.md, 'Rasterizer numerics')",
                file=sys.stderr,
            )
    return _session[key] is None


_build_failures: set[str] = set()


def usable_kernel(name: str, build: Callable, device, reference: Renderer = torch_renderer):
    """The kernel module ``build()`` returns, when it builds and :func:`kernel_ok` passes it for
    ``device``; else None, and the caller renders with the torch backend. A build that fails is
    said in one stderr line, as a disagreement is, and not tried again in this process (every
    rasterize call asks): the run goes on."""
    if name in _build_failures:
        return None
    try:
        mod = build()
    except Exception as e:  # KernelBuildError, or whatever the compiler's wrapper raised
        _build_failures.add(name)
        line = (str(e).strip().splitlines() or [type(e).__name__])[0]  # a compiler's log: its first line
        print(
            f"genls: {line}; using the torch backend for this run (docs/design.md, 'Rasterizer numerics')",
            file=sys.stderr,
        )
        return None
    return mod if kernel_ok(name, mod, device, reference) else None


def _check(key: str, mod, device, reference: Renderer, path: Path) -> str | None:
    reason = disagreement(reference, kernel_renderer(mod), device)
    try:  # the op layer imports no formats: a temp file of this process, renamed into place
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"key": key, "disagreement": reason}))
        os.replace(tmp, path)
    except OSError:
        pass  # an unwritable cache costs the check again next run, never the run
    return reason
