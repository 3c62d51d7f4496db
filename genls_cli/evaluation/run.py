"""One scene's benchmark run: labelled frames -> relevancy maps -> scores -> a result document.

Nothing is ever scored as a silent 0: a frame whose image is not in the scene is an error (or,
when asked, a reported skip), and a pair that cannot be scored — a LERF label with a non-finite
box value or polygon vertex (neither scored), a label whose polygons cover no pixel (IoU not
scored), a 3D-OVS class without a mask PNG in a view, or whose mask is empty there — is listed
under ``skipped`` with its reason (LERF entries also name the label ``file``). A run with nothing
left to score is an error.

:func:`run_eval` is the whole of ``genls eval``: flags and files checked, labels read (before any
model, so a bad label folder fails in a second), the language field loaded once, frames matched
to cameras once, CLIP loaded, every pair scored, and the result document returned (shown by
:mod:`.report` and written by :mod:`.vis`).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from genls_cli.errors import GenlsError
from genls_cli.evaluation import lerf as lerf_metrics
from genls_cli.evaluation import ovs as ovs_metrics
from genls_cli.evaluation.frames import match_frames
from genls_cli.evaluation.scorer import FieldScorer
from genls_cli.formats.labels import LabelFrame, OvsLabels
from genls_cli.models.clip import DEFAULT_CLIP_MODEL, DEFAULT_CLIP_PRETRAINED
from genls_cli.scenes import Camera

Progress = Callable[[int, int, str], None]  # (done, total, frame name)


@dataclass
class Protocol:
    """The scoring constants (defaults: the published protocols)."""

    mean_filter: int = lerf_metrics.MEAN_SIZE
    smooth_filter: int = lerf_metrics.SMOOTH_SIZE
    mask_threshold: float = lerf_metrics.MASK_THRESHOLD
    ovs_threshold: float | None = None  # None: Occam's LGS dynamic threshold
    stability: float = ovs_metrics.STABILITY
    min_area: float = ovs_metrics.MIN_AREA
    max_area: float = ovs_metrics.MAX_AREA

    def check(self) -> None:
        """One-line errors naming the ``genls eval`` flag of a bad value."""
        if self.smooth_filter and self.smooth_filter % 2 == 0:
            raise GenlsError(f"--smooth-filter {self.smooth_filter}: expected an odd size (or 0 to turn it off)")
        if self.ovs_threshold is not None and not 0.0 <= self.ovs_threshold < 1.0:
            raise GenlsError(f"--threshold {self.ovs_threshold}: expected a value in [0, 1)")
        if not 0.0 <= self.min_area < self.max_area <= 1.0:
            raise GenlsError(f"--min-area {self.min_area} / --max-area {self.max_area}: expected 0 <= min < max <= 1")

    def describe(self, protocol: str) -> dict:
        d = asdict(self)
        if protocol == "lerf":
            return {k: d[k] for k in ("mean_filter", "smooth_filter", "mask_threshold")}
        out = {"smooth_filter": self.smooth_filter}
        if self.ovs_threshold is None:
            out.update(
                threshold="dynamic (Occam's LGS)",
                stability=self.stability,
                min_area=self.min_area,
                max_area=self.max_area,
            )
        else:
            out["threshold"] = self.ovs_threshold
        return out


def _load_image(cam: Camera) -> np.ndarray | None:
    try:
        return cam.load_image()
    except (GenlsError, OSError):
        return None


def _scale_to(frame: LabelFrame, cam: Camera) -> tuple[float, float]:
    sx, sy = cam.width / frame.width, cam.height / frame.height
    if abs(sx - sy) > 0.02 * max(sx, sy):
        raise GenlsError(
            f"{frame.source or frame.name}: label image is {frame.width}x{frame.height} but camera "
            f"{cam.name} is {cam.width}x{cam.height} (a different aspect ratio: wrong image?)"
        )
    return sx, sy


Matches = tuple[list[tuple[str, Camera]], list[str]]  # match_frames's (found, missing)


def evaluate_lerf(
    scorer: FieldScorer,
    frames: Sequence[LabelFrame],
    cameras: Sequence[Camera],
    protocol: Protocol = Protocol(),
    skip_missing: bool = False,
    vis_dir: Path | None = None,
    progress: Progress | None = None,
    matches: Matches | None = None,
) -> dict:
    """LERF-OVS localization accuracy and IoU over every (frame, label) pair. ``matches``: the
    frames already matched to ``cameras`` (:func:`match_frames`), else they are matched here."""
    from genls_cli.evaluation import vis

    if not frames:
        raise GenlsError("no LERF-OVS label frames to evaluate")
    matched, missing = (
        matches if matches is not None else match_frames([f.name for f in frames], cameras, skip_missing, "label")
    )
    by_name = {f.name: f for f in frames}

    def skip(frame: LabelFrame, label: str | None, reason: str) -> None:
        skipped.append(
            {"frame": frame.name, "file": str(frame.source) if frame.source else None, "label": label, "reason": reason}
        )

    skipped: list[dict] = []
    for m in missing:
        skip(by_name[m], None, "image not in the scene")
    pairs: list[dict] = []
    levels = scorer.levels
    for n, (name, cam) in enumerate(matched):
        if progress:
            progress(n, len(matched), name)
        frame = by_name[name]
        if not frame.categories():
            skip(frame, None, "label file lists no objects")
            continue
        cats = []
        for cat in frame.categories():
            why = frame.unscorable(cat)
            if why:
                skip(frame, cat, f"unscorable label ({why}): neither localization nor IoU scored")
            else:
                cats.append(cat)
        if not cats:
            continue
        sx, sy = _scale_to(frame, cam)
        rel = scorer.relevancy(cam, cats)  # (L, Q, H, W)
        image = _load_image(cam) if vis_dir is not None else None
        for q, cat in enumerate(cats):
            boxes = [(x1 * sx, y1 * sy, x2 * sx, y2 * sy) for x1, y1, x2, y2 in frame.boxes(cat)]
            loc = lerf_metrics.localize(rel[:, q], boxes, protocol.mean_filter)
            gt = torch.from_numpy(frame.mask(cat, cam.height, cam.width))
            row = {
                "frame": name,
                "camera": cam.name,
                "label": cat,
                "hit": loc.hit,
                "loc_level": levels[loc.level],
                "loc_score": round(loc.score, 6),
                "argmax_pixels": int(len(loc.points)),
                "point": [int(v) for v in loc.points[0].tolist()] if len(loc.points) else None,
                "boxes": len(boxes),
                "iou": None,
                "iou_level": None,
            }
            if gt.any():
                res = lerf_metrics.lerf_iou(
                    rel[:, q], gt, protocol.mean_filter, protocol.mask_threshold, protocol.smooth_filter
                )
                row.update(iou=round(res.iou, 6), iou_level=levels[res.level])
                if vis_dir is not None:
                    vis.save_heat_and_mask(vis_dir, Path(name).stem, cat, res.heat, res.mask, gt, image)
            else:
                skip(frame, cat, "polygons cover no pixel: IoU not scored")
            if vis_dir is not None:
                vis.save_points(vis_dir, Path(name).stem, cat, loc.filtered, loc.points, boxes, loc.hit, image)
            pairs.append(row)
    if progress:
        progress(len(matched), len(matched), "")
    if not pairs:
        raise GenlsError("no (frame, label) pair could be scored: " + _why(skipped))
    ious = [p["iou"] for p in pairs if p["iou"] is not None]
    hits = sum(p["hit"] for p in pairs)
    summary = {
        "frames": len({p["frame"] for p in pairs}),
        "pairs": len(pairs),
        "hits": hits,
        "localization": hits / len(pairs),
        "iou_pairs": len(ious),
        "iou": float(np.mean(ious)) if ious else None,
        "skipped": len(skipped),
        "levels_loc": dict(Counter(p["loc_level"] for p in pairs)),
        "levels_iou": dict(Counter(p["iou_level"] for p in pairs if p["iou_level"])),
    }
    return {
        "protocol": "lerf",
        "params": protocol.describe("lerf"),
        "levels": list(levels),
        "summary": summary,
        "pairs": pairs,
        "skipped": skipped,
    }


def evaluate_ovs(
    scorer: FieldScorer,
    labels: OvsLabels,
    cameras: Sequence[Camera],
    protocol: Protocol = Protocol(),
    skip_missing: bool = False,
    vis_dir: Path | None = None,
    progress: Progress | None = None,
    matches: Matches | None = None,
) -> dict:
    """3D-OVS mIoU over every (view, class) pair that has a non-empty mask (``matches``: as
    :func:`evaluate_lerf`'s)."""
    import cv2

    from genls_cli.evaluation import vis

    matched, missing = (
        matches if matches is not None else match_frames(list(labels.views), cameras, skip_missing, "3D-OVS view")
    )
    skipped = [{"frame": m, "label": None, "reason": "image not in the scene"} for m in missing]
    pairs: list[dict] = []
    levels = scorer.levels
    for n, (view, cam) in enumerate(matched):
        if progress:
            progress(n, len(matched), view)
        masks = labels.views[view]
        scored = []
        for cls in labels.classes:
            if cls not in masks:
                skipped.append({"frame": view, "label": cls, "reason": "no mask PNG for this class in this view"})
                continue
            m = masks[cls]
            if m.shape != (cam.height, cam.width):
                m = cv2.resize(m.astype(np.uint8), (cam.width, cam.height), interpolation=cv2.INTER_NEAREST) > 0
            if not m.any():
                skipped.append({"frame": view, "label": cls, "reason": "mask is empty (class not visible)"})
                continue
            scored.append((cls, torch.from_numpy(np.ascontiguousarray(m))))
        if not scored:
            continue
        rel = scorer.relevancy(cam, [c for c, _ in scored])
        image = _load_image(cam) if vis_dir is not None else None
        for q, (cls, gt) in enumerate(scored):
            res = ovs_metrics.ovs_iou(
                rel[:, q],
                gt,
                protocol.ovs_threshold,
                protocol.smooth_filter,
                protocol.stability,
                protocol.min_area,
                protocol.max_area,
            )
            stable = res.curves[res.level].run is not None if res.curves else None
            pairs.append(
                {
                    "frame": view,
                    "camera": cam.name,
                    "label": cls,
                    "iou": round(res.iou, 6),
                    "level": levels[res.level],
                    "threshold": round(res.threshold, 6),
                    "stable_run": stable,
                }
            )
            if vis_dir is not None:
                vis.save_heat_and_mask(vis_dir, view, cls, res.normalized, res.mask, gt, image)
    if progress:
        progress(len(matched), len(matched), "")
    if not pairs:
        raise GenlsError("no (view, class) pair could be scored: " + _why(skipped))
    ious = [p["iou"] for p in pairs]
    per_class = {
        c: float(np.mean([p["iou"] for p in pairs if p["label"] == c]))
        for c in labels.classes
        if any(p["label"] == c for p in pairs)
    }
    summary = {
        "frames": len({p["frame"] for p in pairs}),
        "pairs": len(pairs),
        "miou": float(np.mean(ious)),
        "per_class": per_class,
        "skipped": len(skipped),
        "no_stable_run": sum(1 for p in pairs if p["stable_run"] is False),
        "levels": dict(Counter(p["level"] for p in pairs)),
    }
    return {
        "protocol": "3dovs",
        "params": protocol.describe("3dovs"),
        "levels": list(levels),
        "summary": summary,
        "pairs": pairs,
        "skipped": skipped,
    }


def _why(skipped: list[dict]) -> str:
    if not skipped:
        return "the labels hold nothing"
    reasons = Counter(s["reason"] for s in skipped)
    return "; ".join(f"{n} x {r}" for r, n in reasons.most_common())


# --------------------------------------------------------------------------- genls eval


@dataclass
class EvalSettings:
    """One ``genls eval`` run (the fields are its flags; defaults: the published protocols)."""

    ply: Path  # the language field
    scene: Path  # the scene folder with the labelled views' cameras
    ae: Path  # the autoencoder the latents were fitted with
    protocol: str = "lerf"  # "lerf" (LERF-OVS) or "3dovs"
    labels: Path | None = None  # default: SCENE/label (lerf) or SCENE/segmentations (3dovs)
    levels: str | None = None  # --levels text; None: every level in the PLY
    resolution: int | None = None
    name: str | None = None  # the scene's name in tables and JSON (default: the scene folder's)
    skip_missing: bool = False
    force: bool = False
    compete: bool = False
    maps: str = "genls"
    clip_model: str = DEFAULT_CLIP_MODEL
    clip_pretrained: str = DEFAULT_CLIP_PRETRAINED
    constants: Protocol = field(default_factory=Protocol)
    csv: Path | None = None  # the CSV the caller writes (checked here against the inputs)
    save_vis: Path | None = None
    batch_size: int = 1 << 18
    backend: str = "auto"
    device: str = "auto"

    @property
    def label_dir(self) -> Path:
        return Path(self.labels or Path(self.scene) / ("label" if self.protocol == "lerf" else "segmentations"))

    def check(self) -> None:
        """Every flag and file, before any work: one-line errors, nothing written."""
        from genls_cli.errors import require_dir, require_file
        from genls_cli.output_guard import check_outputs

        self.constants.check()
        require_file(self.ply, "PLY file")
        require_file(self.ae, "autoencoder")
        require_dir(self.scene, "scene directory")
        require_dir(self.label_dir, "label directory")
        if self.save_vis is not None and Path(self.save_vis).exists() and not Path(self.save_vis).is_dir():
            raise GenlsError(f"--save-vis {self.save_vis}: exists and is not a directory")
        check_outputs(files=[self.csv], dirs=[self.save_vis], reads=[self.ply, self.ae], protect=[self.label_dir])


def read_labels(protocol: str, label_dir: Path) -> list[LabelFrame] | OvsLabels:
    """LERF-OVS label frames (``lerf``) or the 3D-OVS segmentations (``3dovs``) of one scene."""
    from genls_cli.formats.labels import read_3dovs, read_lerf_labels

    if protocol != "lerf":
        return read_3dovs(label_dir)
    d = Path(label_dir)
    if not any(d.glob("*.json")) and any(p.is_dir() for p in d.iterdir()):
        raise GenlsError(f"{d}: holds folders but no frame_*.json; pass one scene's folder, e.g. {d}/<scene>")
    return read_lerf_labels(d)


def run_eval(
    settings: EvalSettings, log: Callable[[str], None] = lambda m: None, progress: Progress | None = None
) -> dict:
    """``genls eval``: score the language field of ``settings.ply`` on the labelled views of
    ``settings.scene``; returns the result document (:func:`evaluate_lerf`'s or
    :func:`evaluate_ovs`'s, with the run's inputs, models and timing). ``log`` gets one-line
    notes and warnings, ``progress`` (done, total, frame) the scoring's progress."""
    from genls_cli.device import resolve_device
    from genls_cli.lang_options import parse_levels
    from genls_cli.models.clip import load_clip
    from genls_cli.query.field import load_field
    from genls_cli.query.relevancy import MapRules
    from genls_cli.scenes import load_scene

    s, start = settings, time.perf_counter()
    s.check()
    levels = parse_levels(s.levels) if s.levels else None
    labels = read_labels(s.protocol, s.label_dir)  # labels before any model
    lerf = s.protocol == "lerf"
    dev = resolve_device(s.device)
    lang = load_field(s.ply, s.ae, device=dev, force=s.force, warn=lambda m: log(f"warning: {m}"), torch_module=True)
    chosen = lang.check_levels(levels)
    cameras = load_scene(s.scene, s.resolution).cameras
    names = [f.name for f in labels] if lerf else list(labels.views)
    matches = match_frames(names, cameras, s.skip_missing, "label" if lerf else "3D-OVS view")

    rules = MapRules.of(s.maps)
    clip = load_clip(s.clip_model, s.clip_pretrained, dev, precision=rules.clip_precision)
    if clip.dim != lang.ae.in_dim:
        raise GenlsError(
            f"--clip-model {s.clip_model} embeds to {clip.dim} dims but {s.ae} decodes to {lang.ae.in_dim}"
        )
    scorer = FieldScorer(lang, clip, chosen, backend=s.backend, compete=s.compete, batch_size=s.batch_size, rules=rules)
    log(
        f"eval {s.protocol}: {len(names)} labelled views, {lang.num} Gaussians, levels {','.join(chosen)}, "
        f"{rules.name} maps, device {dev}"
    )
    score = evaluate_lerf if lerf else evaluate_ovs
    with torch.no_grad():
        doc = score(scorer, labels, cameras, s.constants, s.skip_missing, s.save_vis, progress, matches)
    return {
        "scene": s.name or Path(s.scene).resolve().name,
        **doc,
        "ply": str(s.ply),
        "scene_dir": str(s.scene),
        "labels": str(s.label_dir),
        "ae": str(s.ae),
        "ae_sha256": lang.ae_sha256,
        "ply_ae_sha256": lang.cloud.meta.get("ae_sha256"),
        "clip": {"model": s.clip_model, "pretrained": s.clip_pretrained, "precision": clip.describe()["precision"]},
        "maps": rules.describe(),
        "compete": s.compete,
        "device": dev,
        "backend": s.backend,
        "seconds": round(time.perf_counter() - start, 2),
    }
