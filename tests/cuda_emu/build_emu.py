"""Build tests/cuda_emu: the CUDA backend's own sources (bindings and kernels) compiled for the host
against an emulation of the CUDA runtime, exposing the five kernel functions on CPU tensors.

It checks the kernels' logic (indexing, barriers, warp reductions, the skip/stop rules, binning)
where no GPU is available; it says nothing about GPU-only behaviour (see cuda_runtime.h).
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

HERE = Path(__file__).resolve().parent
CSRC = HERE.parents[1] / "genls_cli" / "ops" / "csrc"


@cache
def load_emulated_cuda():
    import hashlib

    import torch
    from torch.utils import cpp_extension

    from genls_cli.ops.build import cache_root

    files = (
        sorted(HERE.rglob("*.h"))
        + sorted(HERE.glob("*.cpp"))
        + sorted(CSRC.glob("*.h"))
        + [CSRC / "cuda_raster.cpp", CSRC / "cuda_raster.cu"]
    )
    h = hashlib.sha256(torch.__version__.encode())
    for p in files:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    build_dir = cache_root() / f"genls_cuda_emu_{h.hexdigest()[:12]}"
    build_dir.mkdir(parents=True, exist_ok=True)
    # -ffp-contract=off: the host counterpart of the CUDA build's --fmad=false
    return cpp_extension.load(
        name="genls_cuda_emu",
        sources=[str(HERE / "emu_bindings.cpp"), str(HERE / "emu_kernels.cpp")],
        extra_cflags=["-O2", "-ffp-contract=off", "-Wno-psabi"],
        extra_include_paths=[str(HERE), str(CSRC)],
        build_directory=str(build_dir),
        verbose=False,
    )
