"""``--device auto|cpu|cuda`` resolution, shared by every command that computes."""

from __future__ import annotations

from genls_cli.errors import GenlsError

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(device: str = "auto") -> str:
    """'auto' is cuda when a GPU is usable, else cpu; asking for cuda without one is an error."""
    import torch

    device = (device or "auto").lower()
    if device not in DEVICES and not device.startswith("cuda:"):
        raise GenlsError(f"--device {device}: expected auto, cpu or cuda")
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise GenlsError(f"--device {device}: no CUDA GPU is available on this machine")
    return device
