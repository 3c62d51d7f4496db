"""Build (once, cached) and load the C++ and CUDA kernels with torch.utils.cpp_extension + ninja.

The build directory is ``$GENLS_CACHE/kernels`` (default ``~/.cache/genls/kernels``), one
folder per kernel, torch version and source hash, so a changed source or a new torch rebuilds
and an unchanged one loads in milliseconds. When no compiler is found the loaders return None and
the op layer falls back to the torch backend.
"""

from __future__ import annotations

import glob
import hashlib
import os
import shutil
import warnings
from contextlib import contextmanager
from functools import cache
from pathlib import Path

CSRC = Path(__file__).with_name("csrc")
HEADERS = ("genls_constants.h", "genls_math.h", "genls_camera.h")


class KernelBuildError(RuntimeError):
    pass


def cache_root() -> Path:
    """The kernels' build root (see :mod:`genls_cli.cache_root`)."""
    from genls_cli.cache_root import cache_dir

    return cache_dir("kernels")


def _source_hash(sources: list[Path], extra: str) -> str:
    h = hashlib.sha256(extra.encode())
    for p in sorted(sources + [CSRC / name for name in HEADERS]):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def _cpp_extension():
    """torch.utils.cpp_extension, imported without its "No CUDA runtime is found" warning, which
    every CPU-only machine with nvcc installed would otherwise print on every command."""
    import logging

    log = logging.getLogger("torch.utils.cpp_extension")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        from torch.utils import cpp_extension
    finally:
        log.setLevel(level)
    return cpp_extension


def _build(name: str, sources: list[Path], cuda: bool, verbose: bool = False):
    import torch

    cpp_extension = _cpp_extension()

    cflags = ["-O3", "-ffp-contract=off", "-fopenmp", "-Wno-psabi"]
    ldflags = ["-fopenmp"]
    # --fmad=false: nvcc would otherwise contract a*b+c into one FMA (a single rounding), while
    # the CPU kernel (-ffp-contract=off) and the torch reference round every operation. genls_exp's
    # round-to-integer trick and the sigma/alpha/transmittance steps must round the same way for the
    # skip/stop decisions to agree bit for bit, and one flag covers all of genls_math.h (projection
    # included) without spelling every product as __fmul_rn/__fadd_rn. The cost is a few more
    # instructions in the inner loops.
    cuda_flags = ["-O3", "--fmad=false"] if cuda else None
    # the target architectures are part of the build: a cache built for one GPU must not be
    # loaded for another
    arch = ""
    if cuda:
        arch = os.environ.get("TORCH_CUDA_ARCH_LIST", "")
        if not arch and torch.cuda.is_available():  # torch then builds for the visible GPU
            arch = "{}.{}".format(*torch.cuda.get_device_capability())
    # The source folder is part of the key: ninja's build file names absolute paths, so two
    # checkouts sharing one cache would otherwise rebuild each other's kernel on every run.
    tag = _source_hash(sources, f"{torch.__version__}|{cflags}|{cuda_flags}|{arch}|{CSRC.resolve()}")
    build_dir = cache_root() / f"{name}_{tag}"
    build_dir.mkdir(parents=True, exist_ok=True)
    kwargs = dict(
        name=name,
        sources=[str(s) for s in sources],
        extra_cflags=cflags,
        extra_ldflags=ldflags,
        extra_include_paths=[str(CSRC)],
        build_directory=str(build_dir),
        verbose=verbose,
    )
    if cuda:
        kwargs["extra_cuda_cflags"] = cuda_flags
    return cpp_extension.load(**kwargs)


def compiler_available() -> bool:
    return shutil.which(os.environ.get("CXX", "c++")) is not None or shutil.which("g++") is not None


@cache
def load_cpu_kernels(required: bool = False):
    """The compiled CPU module, or None (with one warning) when it cannot be built."""
    try:
        if not compiler_available():
            raise KernelBuildError("no C++ compiler found (install g++ or set CXX)")
        return _build("genls_cpu", [CSRC / "cpu_raster.cpp"], cuda=False)
    except Exception as e:  # compiler errors surface as RuntimeError/subprocess errors
        if required:
            raise KernelBuildError(f"building the CPU kernel failed: {e}") from e
        warnings.warn(
            f"genls: the C++ CPU kernel is unavailable ({str(e).splitlines()[0]}); using the slower torch backend",
            RuntimeWarning,
            stacklevel=3,
        )
        return None


def cuda_toolkit_root() -> str | None:
    """A CUDA toolkit root holding both bin/nvcc and include/cuda_runtime_api.h, or None.

    torch guesses CUDA_HOME from the nvcc on PATH, which goes wrong when that nvcc is a wrapper
    script (``/usr/local/bin/nvcc`` gives ``/usr/local``, where the headers are not): so the
    candidates are checked for the headers too, the usual install places last.
    """
    cpp_extension = _cpp_extension()
    candidates = [
        os.environ.get("CUDA_HOME"),
        os.environ.get("CUDA_PATH"),
        cpp_extension.CUDA_HOME,
        "/usr/local/cuda",
        *sorted(glob.glob("/usr/local/cuda-*"), reverse=True),
    ]
    for root in candidates:
        if root and (Path(root) / "bin" / "nvcc").exists() and (Path(root) / "include" / "cuda_runtime_api.h").exists():
            return root
    return None


def nvcc_available() -> bool:
    return cuda_toolkit_root() is not None


@contextmanager
def _arch_list(arch: str | None):
    """TORCH_CUDA_ARCH_LIST set to ``arch`` (None: left as it is) for one build only, not for the
    rest of the process (a later build, of gsplat say, detects its own)."""
    if arch is None:
        yield
        return
    os.environ["TORCH_CUDA_ARCH_LIST"] = arch
    try:
        yield
    finally:
        os.environ.pop("TORCH_CUDA_ARCH_LIST", None)


@cache
def load_cuda_kernels(required: bool = False):
    """The compiled CUDA module, or None when nvcc or a CUDA build of torch is missing."""
    import torch

    try:
        if torch.version.cuda is None:
            raise KernelBuildError("this torch build has no CUDA support")
        root = cuda_toolkit_root()
        if root is None:
            raise KernelBuildError("no CUDA toolkit found (nvcc and cuda_runtime_api.h; set CUDA_HOME)")
        cpp_extension = _cpp_extension()
        cpp_extension.CUDA_HOME = root  # the include, library and nvcc paths of the build use it
        arch = None
        if "TORCH_CUDA_ARCH_LIST" not in os.environ and not torch.cuda.is_available():
            arch = "8.0+PTX"  # no GPU to detect: Ampere, with PTX that newer GPUs JIT-compile
        with _arch_list(arch):
            return _build("genls_cuda", [CSRC / "cuda_raster.cpp", CSRC / "cuda_raster.cu"], cuda=True)
    except Exception as e:
        if required:
            raise KernelBuildError(f"building the CUDA kernel failed: {e}") from e
        return None
