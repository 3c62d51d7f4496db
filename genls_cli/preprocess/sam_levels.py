"""SAM's automatic masks at LangSplat's four levels, from the official package without a fork.

LangSplat's SAM fork returns four mask lists per image: s, m and l are the decoder's multimask
outputs 0, 1 and 2, and default is the three together. Each list goes through the whole of SAM's
automatic-mask pipeline on its own: predicted-IoU threshold, stability score, crop-edge boxes,
box NMS per crop, NMS across crops and the small-region postprocess.

:class:`HierarchicalMaskGenerator` does the same with ``segment_anything``'s own ``SamPredictor``
and ``utils.amg``: the image embedding is computed once per crop, each point batch runs the
decoder once with ``multimask_output=True``, and the per-mask filters (which do not depend on the
other masks) run once for all three outputs. Only the steps that compare masks (the NMS passes and
the small-region postprocess, whose per-mask work is cached) run per level. Masks keep the order
the official generator gives them, so the level lists match the fork's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from genls_cli.formats.features import FEATURE_LEVELS
from genls_cli.preprocess.run_config import GeneratorSettings

LEVELS = FEATURE_LEVELS  # the feature files' level order: default, s, m, l


@dataclass
class LevelMasks:
    """One level's masks, in SAM's output order."""

    rles: list[dict]  # uncompressed RLE in SAM's column-major convention
    boxes: np.ndarray  # (n, 4) int64 XYXY, max inclusive (SAM's batched_mask_to_box)
    predicted_iou: np.ndarray  # (n,) float32
    stability_score: np.ndarray  # (n,) float32
    size: tuple[int, int] = (0, 0)  # (H, W)
    uids: list[int] = field(default_factory=list)  # identity across levels (same mask, same uid)

    def __len__(self) -> int:
        return len(self.rles)

    def masks(self) -> np.ndarray:
        """(n, H, W) bool."""
        from segment_anything.utils.amg import rle_to_mask

        if not self.rles:
            return np.zeros((0, *self.size), bool)
        return np.stack([rle_to_mask(r) for r in self.rles])

    def scores(self) -> np.ndarray:
        """LangSplat's ranking score: stability x predicted IoU (float64, as LangSplat has it)."""
        return self.stability_score.astype(np.float64) * self.predicted_iou.astype(np.float64)


class _Pool:
    """Masks of one level during generation: parallel lists, concatenated once at the end."""

    def __init__(self):
        self.rles: list[dict] = []
        self.boxes: list = []
        self.iou: list = []
        self.stab: list = []
        self.uids: list = []
        self.crop_boxes: list = []

    def add(self, rles, boxes, iou, stab, uids, crop_box):
        self.rles += rles
        self.boxes.append(boxes)
        self.iou.append(iou)
        self.stab.append(stab)
        self.uids.append(uids)
        self.crop_boxes += [crop_box] * len(rles)

    def tensors(self):
        import torch

        if not self.rles:
            z = torch.zeros(0)
            return torch.zeros(0, 4, dtype=torch.int64), z, z, torch.zeros(0, dtype=torch.int64)
        return (torch.cat(self.boxes), torch.cat(self.iou), torch.cat(self.stab), torch.cat(self.uids))


class HierarchicalMaskGenerator:
    def __init__(self, sam, settings: GeneratorSettings | None = None):
        from segment_anything import SamPredictor
        from segment_anything.utils.amg import build_all_layer_point_grids

        self.settings = s = settings or GeneratorSettings()
        if s.points_per_side < 1 or s.points_per_batch < 1:
            raise ValueError("points_per_side and points_per_batch must be positive")
        self.predictor = SamPredictor(sam)
        self.point_grids = build_all_layer_point_grids(
            s.points_per_side, s.crop_n_layers, s.crop_n_points_downscale_factor
        )

    # ------------------------------------------------------------------ public
    def generate(self, image: np.ndarray) -> dict[str, LevelMasks]:
        """Masks of an (H, W, 3) uint8 RGB image for each level in LEVELS."""
        import torch
        from segment_anything.utils.amg import generate_crop_boxes

        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an (H, W, 3) uint8 image, got {image.shape} {image.dtype}")
        s = self.settings
        h, w = image.shape[:2]
        crop_boxes, layer_idxs = generate_crop_boxes((h, w), s.crop_n_layers, s.crop_overlap_ratio)
        pools = {level: _Pool() for level in LEVELS}
        self._next_uid = 0
        with torch.inference_mode():
            for crop_box, layer_idx in zip(crop_boxes, layer_idxs):
                self._process_crop(image, crop_box, layer_idx, (h, w), pools)
        out = {}
        cache: dict[int, tuple] = {}
        for level, pool in pools.items():
            data = self._merge_crops(pool, multiple_crops=len(crop_boxes) > 1)
            if s.min_mask_region_area > 0:
                data = self._postprocess_small_regions(data, cache)
            rles, boxes, iou, stab, uids = data
            out[level] = LevelMasks(
                rles=rles,
                boxes=boxes.numpy().astype(np.int64),
                predicted_iou=iou.numpy().astype(np.float32),
                stability_score=stab.numpy().astype(np.float32),
                size=(h, w),
                uids=uids.tolist(),
            )
        return out

    # ------------------------------------------------------------------ per crop
    def _process_crop(self, image, crop_box, layer_idx, orig_size, pools):
        import torch
        from segment_anything.utils.amg import batch_iterator, uncrop_boxes_xyxy
        from torchvision.ops.boxes import batched_nms

        x0, y0, x1, y1 = crop_box
        cropped = image[y0:y1, x0:x1, :]
        crop_size = cropped.shape[:2]
        self.predictor.set_image(cropped)
        points = self.point_grids[layer_idx] * np.array(crop_size)[None, ::-1]

        batches = [
            self._process_batch(pts, crop_size, crop_box, orig_size)
            for (pts,) in batch_iterator(self.settings.points_per_batch, points)
        ]
        self.predictor.reset_image()
        rles = [r for b in batches for r in b["rles"]]
        boxes = torch.cat([b["boxes"] for b in batches])
        iou = torch.cat([b["iou"] for b in batches])
        stab = torch.cat([b["stab"] for b in batches])
        level = torch.cat([b["level"] for b in batches])
        uids = torch.arange(self._next_uid, self._next_uid + len(rles))
        self._next_uid += len(rles)

        for li, name in enumerate(LEVELS):
            sel = torch.ones_like(level, dtype=torch.bool) if name == "default" else level == li - 1
            idx = torch.nonzero(sel).flatten()
            if len(idx) == 0:
                continue
            # duplicates within this crop (SAM: box NMS scored by predicted IoU)
            keep = idx[
                batched_nms(
                    boxes[idx].float(), iou[idx], torch.zeros(len(idx)), iou_threshold=self.settings.box_nms_thresh
                )
            ]
            pools[name].add(
                [rles[i] for i in keep.tolist()],
                uncrop_boxes_xyxy(boxes[keep], crop_box),
                iou[keep],
                stab[keep],
                uids[keep],
                crop_box,
            )

    def _process_batch(self, points, crop_size, crop_box, orig_size):
        import torch
        from segment_anything.utils.amg import (
            batched_mask_to_box,
            calculate_stability_score,
            is_box_near_crop_edge,
            mask_to_rle_pytorch,
            uncrop_masks,
        )

        s = self.settings
        orig_h, orig_w = orig_size
        pred = self.predictor
        coords = torch.as_tensor(pred.transform.apply_coords(points, crop_size), device=pred.device)
        labels = torch.ones(coords.shape[0], dtype=torch.int, device=pred.device)
        logits, iou, _ = pred.predict_torch(
            coords[:, None, :], labels[:, None], multimask_output=True, return_logits=True
        )
        n_out = logits.shape[1]  # 3 multimask outputs per point: levels s, m, l
        logits = logits.flatten(0, 1)
        iou = iou.flatten(0, 1)
        level = torch.arange(n_out, device=logits.device).repeat(len(points))

        if s.pred_iou_thresh > 0.0:  # first, so that the stability score runs on fewer masks
            keep = iou > s.pred_iou_thresh
            logits, iou, level = logits[keep], iou[keep], level[keep]
        stab = calculate_stability_score(logits, pred.model.mask_threshold, s.stability_score_offset)
        if s.stability_score_thresh > 0.0:
            keep = stab >= s.stability_score_thresh
            logits, iou, stab, level = logits[keep], iou[keep], stab[keep], level[keep]
        masks = logits > pred.model.mask_threshold
        boxes = batched_mask_to_box(masks)
        inner = ~is_box_near_crop_edge(boxes, crop_box, [0, 0, orig_w, orig_h])
        masks, iou, stab, level, boxes = masks[inner], iou[inner], stab[inner], level[inner], boxes[inner]
        rles = mask_to_rle_pytorch(uncrop_masks(masks, crop_box, orig_h, orig_w)) if len(masks) else []
        return {
            "rles": rles,
            "boxes": boxes.cpu().to(torch.int64),
            "iou": iou.float().cpu(),
            "stab": stab.float().cpu(),
            "level": level.cpu(),
        }

    # ------------------------------------------------------------------ per level
    def _merge_crops(self, pool: _Pool, multiple_crops: bool):
        import torch
        from torchvision.ops.boxes import batched_nms, box_area

        boxes, iou, stab, uids = pool.tensors()
        rles = pool.rles
        if multiple_crops and rles:
            # duplicates between crops: prefer masks from smaller crops (SAM's rule)
            crop_boxes = torch.tensor(pool.crop_boxes, dtype=torch.float32)
            keep = batched_nms(
                boxes.float(),
                1 / box_area(crop_boxes),
                torch.zeros(len(boxes)),
                iou_threshold=self.settings.crop_nms_thresh,
            )
            rles = [rles[i] for i in keep.tolist()]
            boxes, iou, stab, uids = boxes[keep], iou[keep], stab[keep], uids[keep]
        return rles, boxes, iou, stab, uids

    def _postprocess_small_regions(self, data, cache):
        """SAM's hole/island removal and re-NMS; the per-mask part is shared between levels."""
        import torch
        from segment_anything.utils.amg import (
            batched_mask_to_box,
            mask_to_rle_pytorch,
            remove_small_regions,
            rle_to_mask,
        )
        from torchvision.ops.boxes import batched_nms

        rles, boxes, iou, stab, uids = data
        if not rles:
            return data
        area = self.settings.min_mask_region_area
        new_rles, new_boxes, unchanged = [], [], []
        for uid, rle in zip(uids.tolist(), rles):
            if uid not in cache:
                mask = rle_to_mask(rle)
                mask, holes = remove_small_regions(mask, area, mode="holes")
                mask, islands = remove_small_regions(mask, area, mode="islands")
                changed = holes or islands
                t = torch.as_tensor(mask)[None]
                cache[uid] = (
                    mask_to_rle_pytorch(t)[0] if changed else rle,
                    batched_mask_to_box(t)[0].to(torch.int64),
                    not changed,
                )
            r, b, u = cache[uid]
            new_rles.append(r)
            new_boxes.append(b)
            unchanged.append(float(u))
        new_boxes = torch.stack(new_boxes)
        nms = max(self.settings.box_nms_thresh, self.settings.crop_nms_thresh)
        keep = batched_nms(
            new_boxes.float(), torch.as_tensor(unchanged), torch.zeros(len(new_boxes)), iou_threshold=nms
        )
        return ([new_rles[i] for i in keep.tolist()], new_boxes[keep], iou[keep], stab[keep], uids[keep])
