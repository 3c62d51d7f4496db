"""Benchmark labels: LERF-OVS frame JSONs and 3D-OVS segmentation folders.

LERF-OVS (as LangSplat distributes it): ``label/<scene>/frame_XXXXX.json`` with
``info{name, width, height}`` and ``objects[{category, bbox [x1,y1,x2,y2], segmentation
[[x,y],...]}]``. A category may appear in several objects; its mask is the union of their polygons.

Polygons are rasterised as LangSplat's ``polygon_to_mask`` does: the vertices truncated to int32
and drawn with ``cv2.fillPoly(mask, [pts], 1)`` on a uint8 image, whatever their number: two
vertices draw the segment between them, one vertex its pixel (an object with no vertex draws
nothing; LangSplat's cv2 call would stop with an assertion there). A box or vertex that is not a
finite number cannot be scored (LangSplat's cast would stop or draw garbage): such labels are
listed by :meth:`LabelFrame.unscorable` and the evaluation skips them, reported.

3D-OVS: ``segmentations/classes.txt`` (one class per line) and
``segmentations/<view>/<class>.png`` (non-zero = the class).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from genls_cli.errors import GenlsError, require_dir
from genls_cli.formats.atomic import write_text_atomic


@dataclass
class LabelObject:
    category: str
    bbox: tuple[float, float, float, float]  # x1, y1, x2, y2 in pixels
    polygon: np.ndarray  # (P, 2) x, y in pixels


@dataclass
class LabelFrame:
    name: str  # image file name as given in info.name
    width: int
    height: int
    objects: list[LabelObject] = field(default_factory=list)
    source: Path | None = None

    @property
    def stem(self) -> str:
        return Path(self.name).stem

    def categories(self) -> list[str]:
        """Distinct categories in first-appearance order."""
        return list(dict.fromkeys(o.category for o in self.objects))

    def boxes(self, category: str) -> list[tuple[float, float, float, float]]:
        return [o.bbox for o in self.objects if o.category == category]

    def unscorable(self, category: str) -> str | None:
        """Why the category's label cannot be scored (a non-finite box value or polygon vertex in
        any of its objects), or None when it can."""
        objs = [o for o in self.objects if o.category == category]
        for n, o in enumerate(objs):
            which = f"object {n + 1} of {len(objs)}" if len(objs) > 1 else "object"
            if not np.isfinite(np.asarray(o.bbox, np.float64)).all():
                return f"{which}: bbox {list(o.bbox)} is not finite"
            bad = np.flatnonzero(~np.isfinite(o.polygon).all(axis=1)) if len(o.polygon) else []
            if len(bad):
                return f"{which}: polygon vertex {int(bad[0]) + 1} {o.polygon[bad[0]].tolist()} is not finite"
        return None

    def mask(self, category: str, height: int | None = None, width: int | None = None) -> np.ndarray:
        """Union of the category's polygons as a bool (H, W) mask, rasterised as LangSplat does
        (see the module docstring: int32-truncated vertices, ``cv2.fillPoly`` for any number of
        vertices). A different output size rescales the polygons first. A non-finite vertex is a
        ValueError (check :meth:`unscorable` first)."""
        import cv2

        h, w = height or self.height, width or self.width
        sx, sy = w / self.width, h / self.height
        mask = np.zeros((h, w), np.uint8)
        for o in self.objects:
            if o.category != category or len(o.polygon) == 0:
                continue
            if not np.isfinite(o.polygon).all():
                raise ValueError(f"{self.source or self.name}: {category!r} has a non-finite polygon vertex")
            pts = (o.polygon * np.array([sx, sy])).astype(np.int32)
            cv2.fillPoly(mask, [pts], 1)
        return mask.astype(bool)


def _parse_lerf(path: Path) -> LabelFrame:
    try:
        doc = json.loads(path.read_text())
        info = doc["info"]
        frame = LabelFrame(str(info["name"]), int(info["width"]), int(info["height"]), source=path)
        for obj in doc["objects"]:
            poly = np.asarray(obj.get("segmentation", []), np.float64).reshape(-1, 2)
            x1, y1, x2, y2 = (float(v) for v in obj["bbox"])
            frame.objects.append(LabelObject(str(obj["category"]), (x1, y1, x2, y2), poly))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise GenlsError(f"{path}: unreadable label file ({e})") from None
    except (KeyError, TypeError, ValueError) as e:
        raise GenlsError(f"{path}: not a LERF-OVS label file (bad or missing field {e})") from None
    if frame.width <= 0 or frame.height <= 0:
        raise GenlsError(f"{path}: image size {frame.width}x{frame.height} is not positive")
    return frame


def read_lerf_labels(directory: str | Path) -> list[LabelFrame]:
    """All ``*.json`` label frames of one scene's label folder, sorted by file name."""
    d = require_dir(directory, "label directory")
    files = sorted(d.glob("*.json"))
    if not files:
        raise GenlsError(f"{d}: no LERF-OVS label files (*.json) found")
    return [_parse_lerf(f) for f in files]


def write_lerf_frame(path: str | Path, frame: LabelFrame) -> None:
    doc = {
        "info": {"name": frame.name, "width": frame.width, "height": frame.height},
        "objects": [
            {
                "category": o.category,
                "bbox": [float(v) for v in o.bbox],
                "segmentation": np.asarray(o.polygon, float).round(2).tolist(),
            }
            for o in frame.objects
        ],
    }
    write_text_atomic(path, json.dumps(doc, indent=1))


def mask_to_objects(category: str, mask: np.ndarray, min_area: float = 4.0) -> list[LabelObject]:
    """Polygons (one object per connected outer contour) and boxes of a binary mask."""
    import cv2

    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    objects = []
    for c in contours:
        if cv2.contourArea(c) < min_area:
            continue
        pts = c.reshape(-1, 2).astype(np.float64)
        x, y, w, h = cv2.boundingRect(c)
        objects.append(LabelObject(category, (float(x), float(y), float(x + w - 1), float(y + h - 1)), pts))
    return objects


# ---------------------------------------------------------------------------- 3D-OVS


@dataclass
class OvsLabels:
    classes: list[str]
    views: dict[str, dict[str, np.ndarray]]  # view name -> class -> bool (H, W) mask
    root: Path | None = None


def read_3dovs(directory: str | Path) -> OvsLabels:
    """Read ``segmentations/`` (or a scene folder that contains it)."""
    import cv2

    d = require_dir(directory, "3D-OVS segmentation directory")
    if (d / "segmentations").is_dir():
        d = d / "segmentations"
    classes_file = d / "classes.txt"
    if not classes_file.is_file():
        raise GenlsError(f"{d}: no classes.txt (not a 3D-OVS segmentations folder)")
    classes = [line.strip() for line in classes_file.read_text().splitlines() if line.strip()]
    if not classes:
        raise GenlsError(f"{classes_file}: lists no classes")
    views: dict[str, dict[str, np.ndarray]] = {}
    for view_dir in sorted(p for p in d.iterdir() if p.is_dir()):
        masks = {}
        for cls in classes:
            png = view_dir / f"{cls}.png"
            if png.exists():
                img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
                if img is None:
                    raise GenlsError(f"{png}: unreadable mask image")
                masks[cls] = img > 0
        views[view_dir.name] = masks
    if not views:
        raise GenlsError(f"{d}: no view folders with class masks")
    return OvsLabels(classes, views, d)


def write_3dovs(directory: str | Path, labels: OvsLabels) -> None:
    from genls_cli.formats.images import write_png

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    write_text_atomic(d / "classes.txt", "\n".join(labels.classes) + "\n")
    for view, masks in labels.views.items():
        (d / view).mkdir(exist_ok=True)
        for cls, mask in masks.items():
            write_png(d / view / f"{cls}.png", np.asarray(mask, bool))
