"""What fit-lang fits against: each view's target latents (the frozen autoencoder's latents of its
mask features, docs/design.md "Language fields"), the frozen geometry the language passes render
with, and the fit error of rendered latents against the targets."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from genls_cli.errors import GenlsError
from genls_cli.formats.features import FEATURE_LEVELS, feature_path, read_features
from genls_cli.scenes import Camera
from genls_cli.splats import Gaussians

EPS = 1e-9  # the smallest norm a latent is divided by

Progress = Callable[[str, int, int], None]  # (stage, done, total)


@dataclass
class ViewTargets:
    """One view's targets: the encoder latents of its masks and, per level, which mask covers a pixel."""

    camera: Camera
    latents: torch.Tensor  # (M, k) float32
    seg: torch.Tensor  # (L, H, W) int32: a row of ``latents`` or -1 (no mask at that level)

    @property
    def k(self) -> int:
        return int(self.latents.shape[1])

    def dense(self) -> tuple[torch.Tensor, torch.Tensor]:
        """targets (H, W, L·k), zero where uncovered, and mask (H, W, L) in {0, 1}."""
        seg = self.seg.long()
        covered = seg >= 0
        t = self.latents[seg.clamp_min(0)] * covered[..., None]  # (L, H, W, k)
        L, H, W = seg.shape
        return t.permute(1, 2, 0, 3).reshape(H, W, L * self.k), covered.permute(1, 2, 0).to(self.latents.dtype)


def missing_feature_files(scene_dir: str | Path, cameras: Sequence[Camera]) -> list[Camera]:
    return [c for c in cameras if not feature_path(scene_dir, c.stem).is_file()]


def missing_features_message(scene_dir: str | Path, missing: Sequence[Camera], total: int) -> str:
    names = ", ".join(c.stem for c in missing[:5]) + (", …" if len(missing) > 5 else "")
    return (
        f"{scene_dir}: {len(missing)} of {total} training views have no language features "
        f"(language_features/<stem>.npz missing for {names}); make them with `genls preprocess {scene_dir}`"
    )


def load_targets(
    scene_dir: str | Path, cameras: Sequence[Camera], model, levels: Sequence[str], device: str | torch.device = "cpu"
) -> list[ViewTargets]:
    """Read each camera's feature file and encode its masks with the frozen autoencoder.

    Segmentation maps of another size than the camera (features made at another resolution)
    are resized with nearest-neighbour sampling when the aspect ratio agrees.
    """
    from genls_cli.models.autoencoder import encode

    rows = [FEATURE_LEVELS.index(lv) for lv in levels]
    out = []
    for cam in cameras:
        path = feature_path(scene_dir, cam.stem)
        feats = read_features(path)
        seg = feats.seg_maps[rows]
        h, w = seg.shape[1:]
        if (h, w) != (cam.height, cam.width):
            if abs(w / h - cam.width / cam.height) > 0.02:
                raise GenlsError(
                    f"{path}: segmentation maps are {w}x{h} but the image is {cam.width}x{cam.height} "
                    "(a different aspect ratio: were they made for this scene?)"
                )
            seg = _resize_nearest(seg, cam.width, cam.height)
        x = feats.features.astype(np.float32)
        if x.shape[1] != model.in_dim:
            raise GenlsError(f"{path}: features are {x.shape[1]}-d but the autoencoder takes {model.in_dim}-d input")
        z = encode(model, x) if len(x) else np.zeros((0, model.latent_dim), np.float32)
        seg_t = torch.from_numpy(np.ascontiguousarray(seg)).to(device)
        out.append(ViewTargets(cam, torch.from_numpy(z).to(device), seg_t))
    return out


def _resize_nearest(seg: np.ndarray, width: int, height: int) -> np.ndarray:
    h, w = seg.shape[1:]
    rows = np.minimum(((np.arange(height) + 0.5) * h / height).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * w / width).astype(np.int64), w - 1)
    return seg[:, rows][:, :, cols]


class FrozenGeometry:
    """The frozen (detached) Gaussians the language passes render with, and the backend they use."""

    def __init__(self, g: Gaussians, backend: str = "auto"):
        self.gaussians = g.detached()
        self.backend = backend
        self.num = g.num
        self.device = g.device

    def render(self, features: torch.Tensor, cam: Camera):
        return self.gaussians.render(cam, features, backend=self.backend)


@torch.no_grad()
def fit_error(
    geom: FrozenGeometry, latents: torch.Tensor, views: Sequence[ViewTargets], levels: Sequence[str]
) -> dict[str, dict[str, float]]:
    """Per level over the covered pixels of ``views``: mean L1 (per channel) and mean cosine
    between the rendered latent, normalised per pixel, and the target; plus the pixel count."""
    L, k = len(levels), latents.shape[-1]
    feats = latents.reshape(geom.num, L * k)
    sums = torch.zeros(L, 3, dtype=torch.float64)
    for view in views:
        out = geom.render(feats, view.camera)
        targets, mask = view.dense()
        H, W = mask.shape[:2]
        r = out.image.reshape(H, W, L, k)
        r = r / r.norm(dim=-1, keepdim=True).clamp_min(EPS)
        t = targets.reshape(H, W, L, k)
        m = mask.double()
        sums[:, 0] += ((r - t).abs().mean(-1).double() * m).sum((0, 1)).cpu()
        sums[:, 1] += ((r * t).sum(-1).double() * m).sum((0, 1)).cpu()
        sums[:, 2] += m.sum((0, 1)).cpu()
    out = {}
    for i, lv in enumerate(levels):
        n = float(sums[i, 2])
        out[lv] = {
            "l1": float(sums[i, 0]) / n if n else None,
            "cosine": float(sums[i, 1]) / n if n else None,
            "pixels": int(n),
        }
    return out
