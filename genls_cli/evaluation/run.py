"""One scene's benchmark run: labelled frames -> relevancy maps -> scores -> a result document.

Nothing is ever scored as a silent 0: a frame whose image is not in the scene is an error (or,
when asked, a reported skip), and a pair that cannot be scored — a LERF label with a non-finite
box value or polygon vertex (neither scored), a label whose polygons cover no pixel (IoU not
scored), a 3D-OVS class without a mask PNG in a view, or whose mask is empty there — is listed
under ``skipped`` with its reason (LERF entries also name the label ``file``). A run with nothing
left to score is an error.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from genls_cli.errors import GenlsError
from genls_cli.evaluation import lerf as lerf_metrics
from genls_cli.evaluation import ovs as ovs_metrics
from genls_cli.evaluation.scorer import FieldScorer
from genls_cli.evaluation.frames import match_frames
from genls_cli.formats.labels import LabelFrame, OvsLabels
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

    def describe(self, protocol: str) -> dict:
        d = asdict(self)
        if protocol == "lerf":
            return {k: d[k] for k in ("mean_filter", "smooth_filter", "mask_threshold")}
        out = {"smooth_filter": self.smooth_filter}
        if self.ovs_threshold is None:
            out.update(threshold="dynamic (Occam's LGS)", stability=self.stability, min_area=self.min_area,
                       max_area=self.max_area)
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
        raise GenlsError(f"{frame.source or frame.name}: label image is {frame.width}x{frame.height} but camera "
                         f"{cam.name} is {cam.width}x{cam.height} (a different aspect ratio: wrong image?)")
    return sx, sy


def evaluate_lerf(scorer: FieldScorer, frames: Sequence[LabelFrame], cameras: Sequence[Camera],
                  protocol: Protocol = Protocol(), skip_missing: bool = False, vis_dir: Path | None = None,
                  progress: Progress | None = None) -> dict:
    """LERF-OVS localization accuracy and IoU over every (frame, label) pair."""
    from genls_cli.evaluation import vis

    if not frames:
        raise GenlsError("no LERF-OVS label frames to evaluate")
    matched, missing = match_frames([f.name for f in frames], cameras, skip_missing, "label")
    by_name = {f.name: f for f in frames}

    def skip(frame: LabelFrame, label: str | None, reason: str) -> None:
        skipped.append({"frame": frame.name, "file": str(frame.source) if frame.source else None, "label": label,
                        "reason": reason})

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
            row = {"frame": name, "camera": cam.name, "label": cat, "hit": loc.hit, "loc_level": levels[loc.level],
                   "loc_score": round(loc.score, 6), "argmax_pixels": int(len(loc.points)),
                   "point": [int(v) for v in loc.points[0].tolist()] if len(loc.points) else None,
                   "boxes": len(boxes), "iou": None, "iou_level": None}
            if gt.any():
                res = lerf_metrics.lerf_iou(rel[:, q], gt, protocol.mean_filter, protocol.mask_threshold,
                                            protocol.smooth_filter)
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
    summary = {"frames": len({p["frame"] for p in pairs}), "pairs": len(pairs), "hits": hits,
               "localization": hits / len(pairs), "iou_pairs": len(ious),
               "iou": float(np.mean(ious)) if ious else None, "skipped": len(skipped),
               "levels_loc": dict(Counter(p["loc_level"] for p in pairs)),
               "levels_iou": dict(Counter(p["iou_level"] for p in pairs if p["iou_level"]))}
    return {"protocol": "lerf", "params": protocol.describe("lerf"), "levels": list(levels), "summary": summary,
            "pairs": pairs, "skipped": skipped}


def evaluate_ovs(scorer: FieldScorer, labels: OvsLabels, cameras: Sequence[Camera],
                 protocol: Protocol = Protocol(), skip_missing: bool = False, vis_dir: Path | None = None,
                 progress: Progress | None = None) -> dict:
    """3D-OVS mIoU over every (view, class) pair that has a non-empty mask."""
    import cv2

    from genls_cli.evaluation import vis

    matched, missing = match_frames(list(labels.views), cameras, skip_missing, "3D-OVS view")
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
            res = ovs_metrics.ovs_iou(rel[:, q], gt, protocol.ovs_threshold, protocol.smooth_filter,
                                      protocol.stability, protocol.min_area, protocol.max_area)
            stable = res.curves[res.level].run is not None if res.curves else None
            pairs.append({"frame": view, "camera": cam.name, "label": cls, "iou": round(res.iou, 6),
                          "level": levels[res.level], "threshold": round(res.threshold, 6),
                          "stable_run": stable})
            if vis_dir is not None:
                vis.save_heat_and_mask(vis_dir, view, cls, res.normalized, res.mask, gt, image)
    if progress:
        progress(len(matched), len(matched), "")
    if not pairs:
        raise GenlsError("no (view, class) pair could be scored: " + _why(skipped))
    ious = [p["iou"] for p in pairs]
    per_class = {c: float(np.mean([p["iou"] for p in pairs if p["label"] == c]))
                 for c in labels.classes if any(p["label"] == c for p in pairs)}
    summary = {"frames": len({p["frame"] for p in pairs}), "pairs": len(pairs), "miou": float(np.mean(ious)),
               "per_class": per_class, "skipped": len(skipped),
               "no_stable_run": sum(1 for p in pairs if p["stable_run"] is False),
               "levels": dict(Counter(p["level"] for p in pairs))}
    return {"protocol": "3dovs", "params": protocol.describe("3dovs"), "levels": list(levels), "summary": summary,
            "pairs": pairs, "skipped": skipped}


def _why(skipped: list[dict]) -> str:
    if not skipped:
        return "the labels hold nothing"
    reasons = Counter(s["reason"] for s in skipped)
    return "; ".join(f"{n} x {r}" for r, n in reasons.most_common())
