"""``genls render``: a fitted PLY seen from a scene's cameras or along a camera path.

Views (``--views test|train|all|NAMES``, default test): one PNG per view (named as its image,
sub-folders kept), and with the photos the
metrics fit-rgb --eval reports, from the same code (``fitting.metrics.view_metrics`` against the
photo as fitting sees it, ``fitting.rgb.ImageCache``): PSNR, SSIM and LPIPS (VGG) when the lpips
package and its weights are there, otherwise said to be skipped. ``--compare`` adds photo |
render | error side by side, the error being the mean absolute difference over the channels
times :data:`ERROR_GAIN`, in the turbo colours of the query heatmaps (so 0.25 is full scale).

Path (``--path orbit|spiral|interpolate``, ``genls_cli.scenes.camera_path``): ``--frames`` PNGs
and an mp4 (OpenCV's writer, ``mp4v``) at ``--fps``, fitted to the chosen cameras (default all).

Colours: the RGB of the splats (SH at the file's degree), or for a language field ``--pca`` (the
colours of ``viz.pca.pca_colors``, pca-viz's) or ``--query TEXT`` (the relevancy of
``query.maps.relevancy_maps``, the 2D query's, in ``query.outputs.heatmap_rgb`` colours laid over
the RGB render at :data:`HEAT_WEIGHT`). Every file appears at the end or none does.
"""

from __future__ import annotations

import csv
import io
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from genls_cli.errors import GenlsError
from genls_cli.models.clip import DEFAULT_CLIP_MODEL, DEFAULT_CLIP_PRETRAINED

ERROR_GAIN = 4.0
HEAT_WEIGHT = 0.6
VIEW_SETS = ("test", "train", "all")
LPIPS_SKIPPED = "skipped: the lpips package or its VGG weights are not installed"


@dataclass
class RenderSettings:
    """One ``genls render`` run (the fields are its flags)."""

    ply: Path
    scene: Path
    output: Path
    views: str | None = None  # test, train, all or a comma list of names; None: test (a path: all)
    resolution: int | None = None
    compare: bool = False
    path: str | None = None  # orbit, spiral or interpolate
    frames: int = 120
    fps: float = 30.0
    pca: bool = False
    query: str | None = None
    ae: Path | None = None
    level: str | None = None
    space: str = "decoded"
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    force: bool = False
    clip_model: str = DEFAULT_CLIP_MODEL
    clip_pretrained: str | None = DEFAULT_CLIP_PRETRAINED
    backend: str = "auto"
    device: str = "auto"
    seed: int = 0

    @property
    def mode(self) -> str:
        return "pca" if self.pca else "query" if self.query is not None else "rgb"

    def check(self) -> None:
        """The flags and input files, before anything is read."""
        from genls_cli.errors import require_dir, require_file

        require_file(self.ply, "PLY file")
        require_dir(self.scene, "scene directory")
        if self.pca and self.query is not None:
            raise GenlsError("--pca and --query: choose one colouring")
        if self.query is not None and self.ae is None:
            raise GenlsError("--query needs --ae (the autoencoder of the field's latents)")
        if self.pca and self.space == "decoded" and self.ae is None:
            raise GenlsError("--pca with --space decoded needs --ae (or use --space latent)")
        if self.ae is not None:
            require_file(self.ae, "autoencoder")
        if self.compare and (self.path is not None or self.mode != "rgb"):
            raise GenlsError("--compare puts the photo beside the RGB render: not with --path, --pca or --query")
        if self.path is not None and not (self.frames >= 1 and self.fps > 0):
            raise GenlsError(f"--frames {self.frames} --fps {self.fps}: expected at least 1 frame and fps > 0")
        if Path(self.output).exists() and not Path(self.output).is_dir():
            raise GenlsError(f"{self.output}: exists and is not a directory")


def pick_cameras(scene, views: str | None, default: str) -> list:
    """--views: test (3DGS's --eval hold-out, or the scene's own split), train, all or names."""
    from genls_cli.lang_options import parse_views

    text = (views or default).strip()
    if text.lower() in VIEW_SETS:
        train, test = scene.split(eval=True)
        cams = {"test": test, "train": train, "all": list(scene.cameras)}[text.lower()]
        if not cams:
            raise GenlsError(f"--views {text}: {scene.root} has no {text.lower()} views (try --views all)")
        return cams
    return scene.select(parse_views(text))


class Painter:
    """Colours of one render: RGB, PCA or relevancy, from a camera to an (H, W, 3) image in [0, 1]."""

    def __init__(self, s: RenderSettings, device: str, log: Callable[[str], None]):
        from genls_cli.formats.ply import read_ply
        from genls_cli.splats import Gaussians

        self.s, self.device, self.log = s, device, log
        self.bg = torch.tensor(s.background, dtype=torch.float32, device=device)
        self.level = self.queries = self.colors = None
        self.info: dict = {}
        if s.mode == "rgb":
            self.field = None
            self.gaussians = Gaussians.from_cloud(read_ply(s.ply), device)
            return
        from genls_cli.query.field import open_language_field

        self.field = open_language_field(s.ply, s.ae, device, s.force, warn=lambda m: log(f"warning: {m}"))
        self.gaussians = self.field.gaussians
        levels = self.field.check_levels((s.level,) if s.level else None)
        if s.mode == "pca":
            self._pca(levels[0])
        else:
            self._queries(levels)

    def _pca(self, level: str) -> None:
        from genls_cli.viz.pca import pca_colors

        self.level = level
        self.colors, pca, used = pca_colors(self.gaussians.lang[level], self.s.space, self.field.ae, seed=self.s.seed)
        self.info = {"level": level, "fitted_on": used, "explained_variance": [round(v, 6) for v in pca.explained]}

    def _queries(self, levels: tuple[str, ...]) -> None:
        from genls_cli.cache_root import text_store
        from genls_cli.query.relevancy import MapRules, Queries, text_encoder

        rules = self.rules = MapRules.of("genls")
        encoder = text_encoder(self.s.clip_model, self.s.clip_pretrained, self.device, rules, text_store())
        self.queries = Queries.encode(encoder, [self.s.query], (), False, rules.text_dtype)
        self.levels = levels

    def rgb(self, cam) -> torch.Tensor:
        g = self.gaussians
        center = torch.as_tensor(cam.center, dtype=torch.float32, device=g.device)
        return g.render(cam, g.colors(center, g.max_sh_degree), self.bg, self.s.backend).image.clamp(0, 1)

    @torch.no_grad()
    def __call__(self, cam) -> np.ndarray:
        if self.s.mode == "rgb":
            return self.rgb(cam).cpu().numpy()
        if self.s.mode == "pca":
            from genls_cli.viz.pca import render_colors

            return render_colors(self.gaussians, self.colors, cam, self.s.background, self.s.backend)
        return self._heat(cam)

    def _heat(self, cam) -> np.ndarray:
        from genls_cli.query.maps import relevancy_maps
        from genls_cli.query.outputs import heatmap_rgb

        r = self.rules
        maps = relevancy_maps(
            self.field,
            cam,
            self.queries,
            self.levels if self.level is None else (self.level,),
            self.s.backend,
            min_support=r.min_support,
            normalize=r.normalize_latents,
            half=r.decode_half,
        )
        if self.level is None:  # LangSplat's auto level, chosen on the first view and kept for all
            self.level = max(maps, key=lambda lv: float(maps[lv].max()))
            self.info = {"level": self.level, "query": self.queries.texts[0]}
        rel = maps[self.level][..., 0].cpu().numpy()
        heat = heatmap_rgb(rel).astype(np.float32) / 255.0
        return (1 - HEAT_WEIGHT) * self.rgb(cam).cpu().numpy() + HEAT_WEIGHT * heat


def error_rgb(image: np.ndarray, photo: np.ndarray) -> np.ndarray:
    """The error map of --compare: mean |render - photo| over channels x ERROR_GAIN, turbo colours."""
    from genls_cli.query.outputs import heatmap_rgb

    return heatmap_rgb(np.clip(np.abs(image - photo).mean(-1) * ERROR_GAIN, 0, 1)).astype(np.float32) / 255.0


def metrics_csv(rows: list[dict], mean: dict, keys: list[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["view", *keys])
    for r in [*rows, {"view": "mean", **mean}]:
        w.writerow([r["view"], *(f"{r[k]:.6f}" for k in keys)])
    return buf.getvalue()


def _png(cam) -> Path:
    """A view's PNG, by its image name (``Camera.output_name``: train/r_0 and test/r_0 stay apart)."""
    return cam.output_name(".png")


def _views(s: RenderSettings, cams, paint: Painter, staged, progress, log) -> dict:
    """One PNG per view (and its comparison) and the metrics against the photos."""
    from genls_cli.fitting.metrics import lpips_fn, view_metrics
    from genls_cli.fitting.rgb import ImageCache
    from genls_cli.formats.images import encode_png

    out = Path(s.output)
    lpips = lpips_fn(paint.device) if s.mode == "rgb" else None
    if s.mode == "rgb" and lpips is None:
        log(f"LPIPS {LPIPS_SKIPPED}")
    rows, files = [], []
    for i, cam in enumerate(cams):
        img = paint(cam)
        files.append(str(out / _png(cam)))
        staged.path(files[-1]).write_bytes(encode_png(img, name=files[-1]))
        if s.mode == "rgb":
            photo = ImageCache([cam], paint.device).get(cam)
            rows.append({"view": cam.name, **view_metrics(torch.from_numpy(img).to(photo.device), photo, lpips)})
            if s.compare:
                p = photo.cpu().numpy()
                side = np.concatenate([p, img, error_rgb(img, p)], axis=1)
                staged.path(out / "compare" / _png(cam)).write_bytes(encode_png(side, name=cam.name))
        progress(i + 1, len(cams), f"{cam.name}" + (f" PSNR {rows[-1]['psnr']:.2f}" if rows else ""))
    doc: dict = {"views": rows or [{"view": c.name} for c in cams], "pngs": files}
    if rows:
        keys = [k for k in ("psnr", "ssim", "lpips") if k in rows[0]]
        mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
        doc.update(mean=mean, lpips="computed" if lpips is not None else LPIPS_SKIPPED)
        table = {"views": rows, "mean": mean, "lpips": doc["lpips"]}
        staged.path(out / "metrics.json", suffix=".json").write_text(json.dumps(table, indent=2) + "\n")
        staged.path(out / "metrics.csv").write_text(metrics_csv(rows, mean, keys))
        log(
            f"{len(rows)} views: "
            + ", ".join(f"{k.upper()} {v:.4f}" for k, v in mean.items())
            + f"; wrote {out}/metrics.json and metrics.csv"
        )
    return doc


def _path(s: RenderSettings, cams, paint: Painter, staged, progress, log) -> dict:
    """PNG frames along the path and the mp4 made of them."""
    import cv2

    from genls_cli.formats.images import encode_png, to_uint8
    from genls_cli.scenes.camera_path import camera_path

    out = Path(s.output)
    frames = camera_path(cams, s.path, s.frames)
    w, h = frames[0].width, frames[0].height
    video = out / f"{s.path}.mp4"
    tmp = staged.path(video, suffix=".mp4")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(s.fps), (w, h))
    if not writer.isOpened():
        raise GenlsError(f"{video}: OpenCV cannot write an mp4 here (its video writer did not open)")
    try:
        for i, cam in enumerate(frames):
            img = to_uint8(paint(cam))
            staged.path(out / s.path / cam.name).write_bytes(encode_png(img, name=cam.name))
            writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            progress(i + 1, len(frames), cam.name)
    finally:
        writer.release()
    if not tmp.is_file() or tmp.stat().st_size == 0:
        raise GenlsError(f"{video}: OpenCV's video writer wrote nothing")
    log(f"{s.path}: {len(frames)} frames of {w}x{h} fitted to {len(cams)} cameras; wrote {video} ({s.fps:g} fps)")
    return {"path": s.path, "frames": len(frames), "fps": s.fps, "size": [w, h], "video": str(video)}


def run_render(
    settings: RenderSettings,
    log: Callable[[str], None] = lambda m: None,
    progress: Callable[[int, int, str], None] = lambda done, total, status: None,
) -> dict:
    """``genls render``: the views' PNGs and metrics, or a path's frames and video, in
    ``settings.output``; returns the result document."""
    from genls_cli.device import resolve_device
    from genls_cli.formats.atomic import StagedFiles
    from genls_cli.output_guard import check_outputs
    from genls_cli.scenes import load_scene

    s, t0 = settings, time.perf_counter()
    s.check()
    check_outputs(dirs=[s.output], reads=[s.ply, s.ae])
    dev = resolve_device(s.device)
    scene = load_scene(s.scene, s.resolution, background=s.background)
    cams = pick_cameras(scene, s.views, "all" if s.path else "test")
    paint = Painter(s, dev, log)
    doc = {"ply": str(s.ply), "scene": str(s.scene), "output": str(s.output), "mode": s.mode, "device": dev}
    with StagedFiles() as staged:
        doc.update((_path if s.path else _views)(s, cams, paint, staged, progress, log))
        staged.commit()
    doc.update(paint.info)
    doc["seconds"] = round(time.perf_counter() - t0, 2)
    return doc
