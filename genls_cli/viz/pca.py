"""A picture of the language field: the per-Gaussian features projected on their first three
principal components, shown as RGB.

Features (one level at a time): ``latent`` = the Gaussian's k-d latent, L2-normalised as it is
before blending; ``decoded`` = the autoencoder's 512-d decoding of that latent.

* Fit: ONE PCA for the whole scene (so a colour means the same feature in every view): the mean
  and the top three eigenvectors of the covariance (float32 products, float64 eigendecomposition)
  of a random subset of at most ``sample`` Gaussians
  (all of them when fewer; drawn with ``seed``). A component's sign is fixed so that its largest
  loading (in absolute value) is positive, so reruns give the same colours.
* Colours: every Gaussian is projected (decoded in batches of ``batch`` when ``decoded``); each
  component is mapped to [0, 1] linearly between its ``lo`` and ``hi`` percentiles (1 and 99) over
  the subset and clipped, component 1 -> red, 2 -> green, 3 -> blue. Percentiles rather than min
  and max keep a few outliers from washing the picture out.

Cost: decoding is the only heavy step, one MLP pass per Gaussian, whatever the subset; the fit
itself runs on the subset only (an SVD of at most ``sample`` x 512).

:func:`run_pca_viz` is the whole of ``genls pca-viz``: per level a coloured PLY and, with a
scene, one PNG render per view, all written together at the end or not at all.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from genls_cli.choices import Space
from genls_cli.errors import GenlsError
from genls_cli.formats.ply import GaussianCloud, rgb_to_sh_dc

SPACES = tuple(s.value for s in Space)
DEFAULT_SAMPLE = 200_000
DEFAULT_BATCH = 65_536


@dataclass
class PCA:
    mean: torch.Tensor  # (D,)
    components: torch.Tensor  # (3, D), rows unit and orthogonal
    explained: list[float]  # fraction of the subset's variance per component
    lo: torch.Tensor  # (3,) lower percentile of each component over the subset
    hi: torch.Tensor  # (3,) upper percentile

    def project(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) @ self.components.T

    def colors(self, x: torch.Tensor) -> torch.Tensor:
        span = (self.hi - self.lo).clamp_min(1e-12)
        return ((self.project(x) - self.lo) / span).clamp(0.0, 1.0)


def unit_latents(z: torch.Tensor) -> torch.Tensor:
    return z / z.norm(dim=-1, keepdim=True).clamp_min(1e-9)


def features(latents: torch.Tensor, space: str, ae=None, batch: int = DEFAULT_BATCH) -> torch.Tensor:
    """Per-Gaussian features of ``space`` for (n, k) latents."""
    from genls_cli.models.autoencoder import decode

    if space not in SPACES:
        raise GenlsError(f"--space {space}: expected decoded or latent")
    z = unit_latents(latents.float())
    if space == "latent":
        return z
    if ae is None:
        raise GenlsError("--space decoded needs --ae (the autoencoder the latents were fitted with)")
    return decode(ae, z, batch_size=batch).float()


def fit_pca(x: torch.Tensor, lo: float = 1.0, hi: float = 99.0, n: int = 3) -> PCA:
    """PCA of the rows of ``x`` (the subset) with sign convention and percentile ranges."""
    if x.shape[0] < 2:
        raise GenlsError(f"PCA needs at least 2 Gaussians, got {x.shape[0]}")
    mean = x.double().mean(0)
    xc = x.float() - mean.float()
    cov = (xc.T @ xc).double() / (x.shape[0] - 1)  # D x D: cheap next to an SVD of the n x D subset
    evals, evecs = torch.linalg.eigh(cov)  # ascending
    order = torch.argsort(evals, descending=True)
    evals, comps = evals[order].clamp_min(0.0), evecs[:, order].T[:n]
    big = comps.abs().argmax(dim=1)
    signs = torch.sign(comps[torch.arange(comps.shape[0]), big])
    comps = comps * torch.where(signs == 0, torch.ones_like(signs), signs)[:, None]
    total = float(evals.sum())
    explained = [float(v) / total if total > 0 else 0.0 for v in evals[:n]]
    if comps.shape[0] < n:  # fewer dims than components: zero rows give a constant colour
        comps = torch.cat([comps, torch.zeros(n - comps.shape[0], x.shape[1], dtype=comps.dtype, device=x.device)])
        explained += [0.0] * (n - len(explained))
    xc = xc.double()
    proj = xc @ comps.T
    q = torch.tensor([lo / 100.0, hi / 100.0], dtype=proj.dtype, device=x.device)
    lo_v, hi_v = torch.quantile(proj, q, dim=0)
    return PCA(mean.float(), comps.float(), explained[:n], lo_v.float(), hi_v.float())


def pca_colors(
    latents: torch.Tensor,
    space: str,
    ae=None,
    sample: int = DEFAULT_SAMPLE,
    seed: int = 0,
    batch: int = DEFAULT_BATCH,
    lo: float = 1.0,
    hi: float = 99.0,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[torch.Tensor, PCA, int]:
    """(N, 3) colours in [0, 1] of every Gaussian, the PCA, and the subset size."""
    n = latents.shape[0]
    if not 0.0 <= lo < hi <= 100.0:
        raise GenlsError(f"--percentiles {lo},{hi}: expected 0 <= low < high <= 100")
    gen = torch.Generator().manual_seed(seed)
    subset = torch.randperm(n, generator=gen)[:sample].sort().values if n > sample else torch.arange(n)
    subset = subset.to(latents.device)
    pca = fit_pca(features(latents[subset], space, ae, batch), lo, hi)
    out = torch.empty((n, 3), dtype=torch.float32, device=latents.device)
    for start in range(0, n, batch):
        out[start : start + batch] = pca.colors(features(latents[start : start + batch], space, ae, batch))
        if progress:
            progress(min(start + batch, n), n)
    return out, pca, int(subset.numel())


def colored_cloud(cloud: GaussianCloud, colors: np.ndarray) -> GaussianCloud:
    """The same Gaussians (geometry, opacity, SH degree kept), SH DC = the colour, the other SH
    coefficients zero, no latents and no metadata: loads in any 3DGS viewer."""
    sh = np.zeros_like(cloud.sh)
    sh[:, 0, :] = rgb_to_sh_dc(np.asarray(colors, np.float32))
    return GaussianCloud(
        means=cloud.means, sh=sh, opacity_logits=cloud.opacity_logits, log_scales=cloud.log_scales, quats=cloud.quats
    )


def render_colors(g, colors: torch.Tensor, cam, background=(0.0, 0.0, 0.0), backend: str = "auto") -> np.ndarray:
    """(H, W, 3) float image in [0, 1] of the Gaussians ``g`` painted with ``colors``."""
    bg = torch.tensor(background, dtype=torch.float32, device=g.device)
    out = g.render(cam, colors.to(g.device).float().contiguous(), bg, backend)
    return out.image.clamp(0.0, 1.0).detach().cpu().numpy()


# --------------------------------------------------------------------------- genls pca-viz


@dataclass
class PcaVizSettings:
    """One ``genls pca-viz`` run (the fields are its flags)."""

    ply: Path  # the language field
    output: Path  # the output folder
    ae: Path | None = None  # needed for space "decoded"
    space: str = "decoded"
    level: str | None = None  # None: every level in the PLY
    scene: Path | None = None  # cameras to render PNGs from
    views: list[str] | None = None  # image names or stems; None: every view of the scene
    resolution: int | None = None
    sample: int = DEFAULT_SAMPLE
    percentiles: tuple[float, float] = (1.0, 99.0)
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    batch_size: int = DEFAULT_BATCH
    force: bool = False  # use ``ae`` even when the PLY records another one
    backend: str = "auto"
    device: str = "auto"
    seed: int = 0

    def check(self) -> None:
        """The flags and input files, before anything is read."""
        from genls_cli.errors import require_dir, require_file

        require_file(self.ply, "PLY file")
        if self.space == "decoded" and self.ae is None:
            raise GenlsError("--space decoded needs --ae (or use --space latent)")
        if self.ae is not None:
            require_file(self.ae, "autoencoder")
        if self.scene is not None:
            require_dir(self.scene, "scene directory")
        elif self.views is not None:
            raise GenlsError(f"--views {','.join(self.views)}: renders need --scene (the cameras)")
        if Path(self.output).exists() and not Path(self.output).is_dir():
            raise GenlsError(f"{self.output}: exists and is not a directory")


def _levels(s: PcaVizSettings, cloud: GaussianCloud) -> tuple[str, ...]:
    from genls_cli.choices import LEVELS

    if s.level is None:
        return cloud.levels
    if s.level not in LEVELS:
        raise GenlsError(f"--level {s.level}: expected s, m or l")
    if s.level not in cloud.lang:
        raise GenlsError(f"--level {s.level}: {s.ply} has latents for {', '.join(cloud.levels)} only")
    return (str(s.level),)


def run_pca_viz(
    settings: PcaVizSettings,
    log: Callable[[str], None] = lambda m: None,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict:
    """``genls pca-viz``: OUT/pca_<level>.ply and, with a scene, OUT/<level>/<view>.png, for
    every chosen level; returns the result document. ``log`` gets one line per level and any
    warning, ``progress`` (what, done, total) the colouring's progress."""
    from genls_cli.device import resolve_device
    from genls_cli.formats.atomic import StagedFiles
    from genls_cli.formats.images import encode_png
    from genls_cli.formats.ply import write_ply
    from genls_cli.output_guard import check_outputs
    from genls_cli.query.field import open_language_field

    s, start, out = settings, time.perf_counter(), Path(settings.output)
    s.check()
    dev = resolve_device(s.device)
    field = open_language_field(s.ply, s.ae, dev, s.force, warn=lambda m: log(f"warning: {m}"), torch_module=True)
    cloud, model = field.cloud, field.ae
    levels = _levels(s, cloud)
    check_outputs(
        files=[out / f"pca_{lv}.ply" for lv in levels],
        dirs=[out, *([out / lv for lv in levels] if s.scene is not None else [])],
        reads=[s.ply, s.ae],
    )
    cams = []
    if s.scene is not None:
        from genls_cli.scenes import load_scene

        cams = load_scene(s.scene, s.resolution).select(s.views)
    g = field.gaussians
    lo, hi = s.percentiles
    result = {"ply": str(s.ply), "space": s.space, "device": dev, "gaussians": cloud.num, "levels": {}}
    with StagedFiles() as staged, torch.no_grad():  # every level's files appear at the end, or none
        for lv in levels:
            what = f"pca {lv} ({s.space})"
            tell = None if progress is None else (lambda done, total, what=what: progress(what, done, total))
            colors, pca, used = pca_colors(g.lang[lv], s.space, model, s.sample, s.seed, s.batch_size, lo, hi, tell)
            ply_out = out / f"pca_{lv}.ply"
            write_ply(staged.path(ply_out), colored_cloud(cloud, colors.cpu().numpy()))
            pngs = []
            for cam in cams:
                png = out / lv / cam.output_name(".png")
                staged.path(png).write_bytes(
                    encode_png(render_colors(g, colors, cam, s.background, s.backend), name=png)
                )
                pngs.append(str(png))
            result["levels"][lv] = {
                "ply": str(ply_out),
                "pngs": pngs,
                "fitted_on": used,
                "explained_variance": [round(v, 6) for v in pca.explained],
                "percentiles": {"low": lo, "high": hi, "low_values": pca.lo.tolist(), "high_values": pca.hi.tolist()},
            }
            ev = ", ".join(f"{100 * v:.1f}%" for v in pca.explained)
            log(
                f"level {lv}: PCA on {used} of {cloud.num} Gaussians explains {ev}; wrote {ply_out}"
                + (f" and {len(pngs)} PNGs in {out / lv}" if pngs else "")
            )
        staged.commit()
    result["seconds"] = round(time.perf_counter() - start, 2)
    return result
