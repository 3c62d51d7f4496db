"""Photometric 3D Gaussian Splatting (Kerbl et al. 2023) on the genls op layer.

The recipe is 3DGS's: initialisation from the scene's points, SH degree raised every 1000
iterations, Adam with the paper's learning rates (position decayed exponentially and scaled by
the scene extent), loss (1 - λ) L1 + λ (1 - SSIM), densification from 500 to 15000 every 100
iterations (scaled down for runs under 18750 iterations: ``RGBConfig.densify_schedule``),
opacity reset every 3000. Everything the loop depends on (parameters, Adam moments,
densification statistics, the random generator, the camera order) is in the checkpoint, so a
resumed run continues to the same state as an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from genls_cli import __version__
from genls_cli.errors import GenlsError
from genls_cli.fitting import densify as D
from genls_cli.fitting.adam import Adam
from genls_cli.fitting.init_points import init_from_points
from genls_cli.fitting.metrics import psnr, ssim, view_metrics
from genls_cli.fitting.rgb_config import RGBConfig
from genls_cli.scenes import Camera, Scene
from genls_cli.scenes.points import Start, initial_points
from genls_cli.splats import PARAMS, Gaussians


def expon_lr(step: int, init: float, final: float, max_steps: int) -> float:
    """3DGS's log-linear decay from ``init`` (step 0) to ``final`` (``max_steps`` and after)."""
    if step < 0 or (init == 0 and final == 0):
        return 0.0
    t = min(max(step / max(max_steps, 1), 0.0), 1.0)
    return math.exp(math.log(init) * (1 - t) + math.log(final) * t)


class ImageCache:
    """Training images as uint8 tensors on the device (float copies would take 4x the memory),
    composited on their camera's background; with ``clear``, also the transparency (1 - alpha)
    of those with an alpha channel, so :meth:`get` can composite them on another background."""

    def __init__(self, cameras: list[Camera], device, clear: bool = False):
        self.images, self.clear, self.backgrounds = {}, {}, {}
        for cam in cameras:
            if not clear:
                self.images[cam.name] = _u8(cam.load_image(), device)
                continue
            img, transparency = cam.load_transparency()
            self.images[cam.name] = _u8(img, device)
            if transparency.max() > 0:
                self.clear[cam.name] = _u8(transparency, device)
                self.backgrounds[cam.name] = torch.tensor(cam.background, device=device)

    def get(self, cam: Camera, background: torch.Tensor | None = None) -> torch.Tensor:
        """The image; with ``background``, composited on that instead (images without alpha as they are)."""
        img = self.images[cam.name].float() / 255.0
        if background is None or cam.name not in self.clear:
            return img
        return (img + self.clear[cam.name].float() / 255.0 * (background - self.backgrounds[cam.name])).clamp(0, 1)


def _u8(img: np.ndarray, device) -> torch.Tensor:
    return torch.from_numpy(np.round(img * 255).astype(np.uint8)).to(device)


class RGBTrainer:
    def __init__(
        self,
        scene: Scene,
        cfg: RGBConfig,
        device: str = "cpu",
        eval: bool = False,
        log: Callable[[str], None] | None = None,
        start: Start | None = None,
        start_progress: Callable[[int, int, str], None] | None = None,
    ):
        """``start``: initial points to use instead of ``cfg.start``'s (benchmarks compare starts);
        ``start_progress`` hears the stages of a start that triangulates (scenes.points)."""
        self.scene, self.cfg, self.device = scene, cfg, torch.device(device)
        self.train_cams, self.test_cams = scene.split(eval=eval)
        if not self.train_cams:
            raise GenlsError(f"{scene.root}: no training images")
        self.extent = scene.extent
        # the start sees the training views only: held-out views must not shape the fit
        self.start = start or initial_points(
            scene,
            self.train_cams,
            cfg.start,
            cfg.max_points,
            seed=cfg.seed,
            threads=torch.get_num_threads(),
            log=log,
            progress=start_progress,
        )
        if len(self.start.points) == 0:
            raise GenlsError(f"{scene.root}: no points to initialise the Gaussians from")
        self.gaussians = init_from_points(self.start.points, self.start.colors, cfg.sh_degree, device=self.device)
        self.opt = Adam(self.gaussians.params(), self._lrs(0))
        self.stats = D.DensifyStats.zeros(self.gaussians.num, self.device)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.iteration = 0
        self.active_sh = 0
        self.order: list[int] = []
        self.images = ImageCache(self.train_cams, self.device, clear=cfg.random_background)
        self.test_images = ImageCache(self.test_cams, self.device) if self.test_cams else None
        self._enable_grads()

    # ------------------------------------------------------------------ helpers
    def _lrs(self, step: int) -> dict[str, float]:
        c = self.cfg
        return {
            "means": expon_lr(
                step,
                c.position_lr_init * self.extent,
                c.position_lr_final * self.extent,
                c.position_lr_max_steps or c.iterations,
            ),
            "sh_dc": c.feature_lr,
            "sh_rest": c.feature_lr / 20.0,
            "opacity_logits": c.opacity_lr,
            "log_scales": c.scaling_lr,
            "quats": c.rotation_lr,
        }

    def _enable_grads(self) -> None:
        for name in PARAMS:
            t = getattr(self.gaussians, name)
            if not t.requires_grad:
                setattr(self.gaussians, name, t.detach().requires_grad_(True))

    def _next_camera(self) -> Camera:
        if not self.order:
            self.order = torch.randperm(len(self.train_cams), generator=self.generator).tolist()
        return self.train_cams[self.order.pop()]

    def render(self, cam: Camera, background: torch.Tensor | None = None, sh_degree: int | None = None):
        g = self.gaussians
        bg = background if background is not None else torch.tensor(self.cfg.background, device=self.device)
        center = torch.as_tensor(cam.center, dtype=torch.float32, device=self.device)
        colors = g.colors(center, self.active_sh if sh_degree is None else sh_degree)
        return g.render(cam, colors, bg, self.cfg.backend)

    # ------------------------------------------------------------------ training
    def step(self, report: Callable[[int], None] | None = None) -> dict[str, float]:
        """One iteration. ``report(iteration)`` runs after the parameter update and before
        densification and the opacity reset, where 3DGS reports its test metrics."""
        c = self.cfg
        start, until, every = c.densify_schedule()
        reset = c.reset_interval()
        self.iteration += 1
        it = self.iteration
        self.opt.lrs = self._lrs(it)
        if it % c.sh_interval == 0 and self.active_sh < c.sh_degree:
            self.active_sh += 1
        cam = self._next_camera()
        if c.random_background:  # the photo's transparent pixels show the same colour
            bg = torch.rand(3, generator=self.generator).to(self.device)
            gt = self.images.get(cam, bg)
        else:
            bg = torch.tensor(c.background, device=self.device)
            gt = self.images.get(cam)
        out = self.render(cam, bg)
        out.means2d.retain_grad()
        l1 = (out.image - gt).abs().mean()
        loss = (1.0 - c.lambda_dssim) * l1 + c.lambda_dssim * (1.0 - ssim(out.image, gt))
        for p in self.gaussians.params().values():
            p.grad = None
        loss.backward()
        with torch.no_grad():
            if it < until:
                self.stats.add(out.means2d.grad, out.radii, cam.width, cam.height)
            self.opt.step(self.gaussians.params())
            info = {"loss": float(loss), "psnr": psnr(out.image.detach().clamp(0, 1), gt)}
        if report is not None:
            report(it)
        with torch.no_grad():
            if it < until:
                if it > start and it % every == 0:
                    screen = c.densify.max_screen_size if it > reset else None
                    info.update(
                        D.densify_and_prune(
                            self.gaussians, self.opt, self.stats, c.densify, self.extent, screen, self.generator
                        )
                    )
                    info["near_plane"] = self.prune_inside_near_plane()
                    self._enable_grads()
                if it % reset == 0:
                    D.reset_opacity(self.gaussians, self.opt)
                    self._enable_grads()
        return info

    def prune_inside_near_plane(self) -> int:
        """Remove the Gaussians a training camera culls at its near plane while they cover it
        (densify.inside_near_plane): at every densification and once at the end of the fit, so
        the PLY looks in every viewer as it does in genls's training views."""
        viewmats = torch.stack([c.tensors()[0] for c in self.train_cams])
        return D.prune_inside_near_plane(self.gaussians, self.opt, self.stats, viewmats)

    @torch.no_grad()
    def evaluate(self, cameras: list[Camera] | None = None) -> dict:
        cams = self.test_cams if cameras is None else cameras
        if not cams:
            return {}
        cache = self.test_images if cameras is None else ImageCache(cams, self.device)
        rows = [view_metrics(self.render(cam).image.clamp(0, 1), cache.get(cam)) for cam in cams]
        return {k: float(np.mean([r[k] for r in rows])) for k in ("psnr", "ssim")} | {"views": len(cams)}

    # ------------------------------------------------------------------ checkpoints
    def state_tensors(self) -> dict[str, torch.Tensor]:
        t = {f"param.{k}": v.detach().contiguous().cpu() for k, v in self.gaussians.params().items()}
        t.update({k: v.contiguous().cpu() for k, v in self.opt.state_tensors().items()})
        for name in ("grad_accum", "denom", "max_radii"):
            t[f"stats.{name}"] = getattr(self.stats, name).contiguous().cpu()
        t["rng"] = self.generator.get_state()
        t["order"] = torch.tensor(self.order, dtype=torch.int64)
        return t

    def save_checkpoint(self, path: Path) -> None:
        from safetensors.torch import save_file

        from genls_cli.formats.atomic import atomic_path

        meta = {
            "genls": __version__,
            "kind": "genls fit-rgb checkpoint",
            "iteration": str(self.iteration),
            "active_sh": str(self.active_sh),
            "config": json.dumps(_config_dict(self.cfg)),
            "scene": str(self.scene.root),
            "cameras": str(len(self.train_cams)),
        }
        with atomic_path(path, suffix=".safetensors") as tmp:
            save_file(self.state_tensors(), str(tmp), metadata=meta)

    def load_checkpoint(self, path: Path) -> None:
        """Continue from a checkpoint. Its header is checked first (against the file's size, and
        every tensor's shape against this run's layout with the checkpoint's Gaussian count), then
        the values: a problem is one GenlsError naming the file and the tensor."""
        from genls_cli.formats.ply import check_cloud_values
        from genls_cli.formats.tensorfile import TensorInfo, dtype_name, load_tensors, read_header

        try:
            infos, meta = read_header(path)
        except (ValueError, OSError) as e:
            raise GenlsError(f"{path}: not a readable checkpoint ({e})") from None
        if meta.get("kind") != "genls fit-rgb checkpoint":
            raise GenlsError(f"{path}: not a genls fit-rgb checkpoint")
        if _meta_int(path, meta, "cameras") != len(self.train_cams):
            raise GenlsError(
                f"{path}: checkpoint was made with {meta.get('cameras')} training images, "
                f"the scene has {len(self.train_cams)}"
            )
        iteration, active_sh = _meta_int(path, meta, "iteration"), _meta_int(path, meta, "active_sh")
        if not 0 <= active_sh <= self.cfg.sh_degree:
            raise GenlsError(f"{path}: active SH degree {active_sh} is outside 0..{self.cfg.sh_degree} (--sh-degree)")
        if "param.means" not in infos:
            raise GenlsError(f"{path}: checkpoint has no tensor param.means")
        count = infos["param.means"].shape[0] if infos["param.means"].shape else -1
        per_gaussian = ("param.", "adam.m.", "adam.v.", "stats.")
        for name, t in self.state_tensors().items():
            got = infos.get(name)
            if got is None:
                raise GenlsError(f"{path}: checkpoint has no tensor {name}")
            if name == "order":  # the cameras left in this epoch
                need = f"({len(self.train_cams)} or fewer,) I64"
                ok = got.dtype == "I64" and len(got.shape) == 1 and got.shape[0] <= len(self.train_cams)
            else:
                shape = (count, *t.shape[1:]) if name.startswith(per_gaussian) else tuple(t.shape)
                need = TensorInfo(dtype_name(t.dtype), shape).describe()
                ok = got.describe() == need
            if not ok:
                hint = f" (SH degree {self.cfg.sh_degree}: another --sh-degree?)" if name.endswith("sh_rest") else ""
                raise GenlsError(f"{path}: tensor {name} is {got.describe()}, expected {need}{hint}")
        try:
            tensors = load_tensors(path, list(self.state_tensors()))
        except ValueError as e:
            raise GenlsError(f"{path}: unreadable checkpoint tensors ({e})") from None
        for name, t in tensors.items():
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                row = int((~torch.isfinite(t.reshape(len(t), -1))).any(1).nonzero()[0, 0]) if t.ndim else 0
                raise GenlsError(f"{path}: tensor {name} holds NaN or inf (first at row {row})")
        try:
            probe = Gaussians(*(tensors[f"param.{k}"] for k in PARAMS))
            check_cloud_values(path, probe.to_cloud())  # what read_ply refuses, refused here too
        except ValueError as e:  # GaussianCloud's own shape check
            raise GenlsError(f"{path}: the checkpoint's Gaussians are inconsistent ({e})") from None
        order = tensors["order"]
        if len(order) and not bool(((order >= 0) & (order < len(self.train_cams))).all()):
            raise GenlsError(f"{path}: tensor order names a camera outside 0..{len(self.train_cams) - 1}")
        rng_before = self.generator.get_state()
        try:
            self.generator.set_state(tensors["rng"])
        except RuntimeError as e:
            self.generator.set_state(rng_before)
            raise GenlsError(f"{path}: tensor rng is not a random generator state ({e})") from None
        for k in PARAMS:
            setattr(self.gaussians, k, tensors[f"param.{k}"].to(self.device))
        self.opt.load_state_tensors(tensors, self.device)
        self.stats = D.DensifyStats(
            *(tensors[f"stats.{n}"].to(self.device) for n in ("grad_accum", "denom", "max_radii"))
        )
        self.order = order.tolist()
        self.iteration = iteration
        self.active_sh = active_sh
        self._enable_grads()

    def cloud(self):
        meta = {"genls_version": __version__}
        return self.gaussians.to_cloud(meta)


def _meta_int(path: Path, meta: dict[str, str], key: str) -> int:
    """A non-negative integer of a checkpoint's metadata."""
    value = meta.get(key)
    if value is None or not value.strip().isdigit():
        raise GenlsError(f"{path}: checkpoint metadata {key}={value!r} is not a non-negative integer")
    return int(value)


def _config_dict(cfg: RGBConfig) -> dict:
    d = asdict(cfg)
    return d


def train(
    trainer: RGBTrainer,
    until: int,
    on_step: Callable[[int, dict], None] | None = None,
    test_every: int = 0,
    on_eval: Callable[[int, dict], None] | None = None,
    save_every: int = 0,
    checkpoint: Path | None = None,
) -> float:
    """Run iterations up to ``until``; returns the seconds spent. A stop signal (Ctrl-C, SIGTERM)
    takes effect between iterations (genls_cli.signals.deferred): KeyboardInterrupt propagates with
    the trainer in the state an uninterrupted run passes through, ready to checkpoint."""
    from genls_cli import signals

    start = time.perf_counter()

    def report(it: int) -> None:
        if test_every and it % test_every == 0 and trainer.test_cams and on_eval:
            on_eval(it, trainer.evaluate())

    with signals.deferred() as stop:
        while trainer.iteration < until:
            info = trainer.step(report)
            it = trainer.iteration
            if on_step:
                on_step(it, info)
            if save_every and checkpoint is not None and it % save_every == 0:
                trainer.save_checkpoint(checkpoint)
            stop.check()
    return time.perf_counter() - start
