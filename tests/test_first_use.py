"""The first-use check of a compiled kernel (genls_cli/ops/first_use.py), run on the CPU: the C++
kernel against the torch backend is a real agreement; kernels broken on purpose (forward or
backward) disagree, are named in one stderr line, cached, and not used; a CUDA build that fails
(an architecture nvcc does not know) leaves the chosen cuda backend to torch, in one line."""

from __future__ import annotations

import json

import pytest
import torch

from genls_cli.ops import first_use
from genls_cli.ops.build import load_cpu_kernels
from genls_cli.ops.first_use import (
    disagreement,
    kernel_ok,
    kernel_renderer,
    torch_renderer,
    usable_kernel,
    verdict_path,
)

CPU = load_cpu_kernels()
needs_cpu_kernel = pytest.mark.skipif(CPU is None, reason="the C++ CPU kernel could not be built")


class Broken:
    """The CPU kernel with one function changed: ``forward`` scales the image, ``backward`` the
    features' gradient (a kernel that renders right but trains wrong)."""

    def __init__(self, where: str, factor: float = 1.01):
        self.where, self.factor, self.__file__ = where, factor, f"/nowhere/genls_broken_{where}/mod.so"

    def __getattr__(self, name):
        return getattr(CPU, name)

    def rasterize_forward(self, *args):
        image, t_final, last = CPU.rasterize_forward(*args)
        return (image * self.factor if self.where == "forward" else image), t_final, last

    def rasterize_backward(self, *args):
        v_m2d, v_con, v_opac, v_feat = CPU.rasterize_backward(*args)
        return v_m2d, v_con, v_opac, (v_feat * self.factor if self.where == "backward" else v_feat)


@needs_cpu_kernel
def test_the_cpu_kernel_agrees_with_torch_on_the_check_scene():
    assert disagreement(torch_renderer, kernel_renderer(CPU), "cpu") is None
    image, alpha, grads = first_use.render_with_grads(torch_renderer, first_use.check_scene("cpu"))
    assert 0.2 < float(alpha.mean()) < 0.95 and all(float(g.norm()) > 0 for g in grads.values())  # a real scene


@needs_cpu_kernel
@pytest.mark.parametrize("where", ["forward", "backward"])
def test_a_broken_kernel_disagrees(where):
    reason = disagreement(torch_renderer, kernel_renderer(Broken(where)), "cpu")
    assert reason is not None and ("image" in reason if where == "forward" else "features" in reason)
    # below the tolerance is agreement: rounding-level differences are not a disagreement
    assert disagreement(torch_renderer, kernel_renderer(Broken(where, 1 + 1e-7)), "cpu") is None


@needs_cpu_kernel
def test_first_use_verdict_is_cached_said_in_one_line_and_falls_back(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("GENLS_CACHE", str(tmp_path))
    monkeypatch.setattr(first_use, "_session", {})
    calls = []

    def counting(*args):
        calls.append(1)
        return torch_renderer(*args)

    broken = Broken("backward")
    assert not kernel_ok("cuda", broken, "cpu", reference=counting)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("genls: the cuda kernel disagrees") and "torch backend" in err[0]
    key = first_use.check_key("cuda", broken, "cpu")
    doc = json.loads(verdict_path(key).read_text())
    assert doc["key"] == key and "features" in doc["disagreement"]
    # a later process: the verdict is read, nothing is rendered, the line is said again
    monkeypatch.setattr(first_use, "_session", {})
    n = len(calls)
    assert not kernel_ok("cuda", broken, "cpu", reference=counting)
    assert len(calls) == n and len(capsys.readouterr().err.strip().splitlines()) == 1
    # the good kernel: checked once, silent, used
    assert kernel_ok("cuda", CPU, "cpu") and capsys.readouterr().err == ""
    # a damaged verdict file is a fresh check, never a crash
    verdict_path(key).write_text("{not json")
    monkeypatch.setattr(first_use, "_session", {})
    assert not kernel_ok("cuda", broken, "cpu")


def test_the_chosen_cuda_backend_whose_build_fails_runs_on_torch(tmp_path, monkeypatch, capsys, request):
    """--backend cuda as a user chooses it, with a build that really fails (torch refuses the
    target architecture before nvcc runs; without a toolkit or a CUDA torch it fails earlier):
    one line, the torch backend for the run, no second try, no second line."""
    from genls_cli.ops import _choose_backend
    from genls_cli.ops.build import load_cuda_kernels

    monkeypatch.setenv("GENLS_CACHE", str(tmp_path))
    monkeypatch.setenv("TORCH_CUDA_ARCH_LIST", "0.1")
    # a module built earlier in this process (test_ops builds the real one) would be served from
    # the loader's in-process cache without a build; this test needs the build to be tried
    load_cuda_kernels.cache_clear()
    request.addfinalizer(load_cuda_kernels.cache_clear)
    monkeypatch.setattr(first_use, "_build_failures", set())
    for backend in ("cuda", "auto", "cuda"):
        assert _choose_backend(backend, torch.device("cuda"), torch.float32) == ("torch", None)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("genls: building the CUDA kernel failed"), err
    assert err[0].endswith("using the torch backend for this run (docs/design.md, 'Rasterizer numerics')")
    with pytest.raises(ValueError, match="CUDA tensors"):  # what was chosen still has to make sense
        _choose_backend("cuda", torch.device("cpu"), torch.float32)


@needs_cpu_kernel
def test_a_kernel_that_builds_serves_only_when_it_agrees(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("GENLS_CACHE", str(tmp_path))
    monkeypatch.setattr(first_use, "_session", {})
    assert usable_kernel("cuda", lambda: CPU, "cpu") is CPU and capsys.readouterr().err == ""
    assert usable_kernel("cuda", lambda: Broken("forward"), "cpu") is None
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "disagrees" in err[0] and "image differs" in err[0]
