"""``--device auto|cpu|cuda`` resolution, shared by every command that computes."""

from __future__ import annotations

import glob
import os
import sys

from genls_cli.errors import GenlsError

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(device: str = "auto") -> str:
    """'auto' is cuda when a GPU is usable, else cpu; asking for cuda without one is an error.
    "cpu", and "auto" on a machine that has no GPU device at all, resolve without importing
    torch (a 3D query does not otherwise need it)."""
    device = (device or "auto").lower()
    if device not in DEVICES and not device.startswith("cuda:"):
        raise GenlsError(f"--device {device}: expected auto, cpu or cuda")
    if device == "cpu" or (device == "auto" and not may_have_gpu()):
        return "cpu"
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if not torch.cuda.is_available():
        raise GenlsError(f"--device {device}: no CUDA GPU is available on this machine")
    return device


def may_have_gpu() -> bool:
    """False only where torch cannot see a CUDA (or ROCm) GPU for certain: on Linux without any
    GPU device node (/dev/nvidia0.., WSL's /dev/dxg, ROCm's /dev/kfd), or with
    CUDA_VISIBLE_DEVICES empty or -1. Elsewhere torch is asked."""
    if os.environ.get("CUDA_VISIBLE_DEVICES") in ("", "-1"):
        return False
    if sys.platform.startswith("linux"):
        return bool(glob.glob("/dev/nvidia[0-9]*")) or os.path.exists("/dev/dxg") or os.path.exists("/dev/kfd")
    return True
