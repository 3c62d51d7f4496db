"""Image metrics: PSNR and SSIM (Wang et al. 2004, the 11x11 Gaussian window 3DGS uses)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    """PSNR in dB of images in [0, 1] (any shape)."""
    mse = torch.mean((a.float() - b.float()) ** 2).item()
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def _window(channels: int, device, dtype) -> torch.Tensor:
    x = torch.arange(SSIM_WINDOW, device=device, dtype=dtype) - SSIM_WINDOW // 2
    g = torch.exp(-(x**2) / (2 * SSIM_SIGMA**2))
    g = g / g.sum()
    w = g[:, None] * g[None, :]
    return w.expand(channels, 1, SSIM_WINDOW, SSIM_WINDOW).contiguous()


def ssim_map(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM of two (H, W, C) images, zero padding at the borders (as 3DGS)."""
    x = a.permute(2, 0, 1)[None]
    y = b.permute(2, 0, 1)[None]
    c = x.shape[1]
    w = _window(c, x.device, x.dtype)
    pad = SSIM_WINDOW // 2
    mu_x = F.conv2d(x, w, padding=pad, groups=c)
    mu_y = F.conv2d(y, w, padding=pad, groups=c)
    sxx = F.conv2d(x * x, w, padding=pad, groups=c) - mu_x**2
    syy = F.conv2d(y * y, w, padding=pad, groups=c) - mu_y**2
    sxy = F.conv2d(x * y, w, padding=pad, groups=c) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sxy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sxx + syy + SSIM_C2)
    return (num / den)[0].permute(1, 2, 0)


def ssim(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return ssim_map(a, b).mean()


def view_metrics(image: torch.Tensor, photo: torch.Tensor, lpips=None) -> dict[str, float]:
    """The metrics of one rendered view against its photo, both (H, W, 3) in [0, 1]: what
    fit-rgb --eval and genls render report (the photo as fitting sees it: 8-bit, ImageCache)."""
    out = {"psnr": psnr(image, photo), "ssim": float(ssim(image, photo))}
    if lpips is not None:
        out["lpips"] = lpips(image, photo)
    return out


def lpips_fn(device):
    """An LPIPS function if the ``lpips`` package (and its weights) is installed, else None."""
    try:
        import lpips  # type: ignore
    except ImportError:
        return None
    try:
        net = lpips.LPIPS(net="vgg", verbose=False).to(device).eval()
    except Exception:  # weights missing and no internet
        return None

    def fn(a: torch.Tensor, b: torch.Tensor) -> float:
        with torch.no_grad():
            return float(net(a.permute(2, 0, 1)[None] * 2 - 1, b.permute(2, 0, 1)[None] * 2 - 1).item())

    return fn
