"""The vectorised mask filter keeps exactly the masks LangSplat's mask_nms rule keeps.

The reference below is LangSplat's rule as docs/design.md ("Deliberate differences") describes it,
written as a plain loop over mask pairs with numpy counts: independent of the matrix-product code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from genls_cli.preprocess.mask_filter import mask_filter, pair_intersections


def reference_keep(masks: np.ndarray, scores, iou_thr=0.8, score_thr=0.7, inner_thr=0.5) -> list[int]:
    n = len(masks)
    if n == 0:
        return []
    scores = [float(s) for s in scores]
    rank_order = sorted(range(n), key=lambda i: (-scores[i], i))  # ties: original order
    rank = {idx: r for r, idx in enumerate(rank_order)}
    area = [int(m.sum()) for m in masks]

    passes_score = [scores[i] > score_thr for i in range(n)]
    if not any(passes_score):
        for i in rank_order[:3]:
            passes_score[i] = True

    def ratio(num, den):
        return num / den if den else math.nan

    kept = []
    for a in range(n):
        ok = passes_score[a]
        for b in range(n):
            if b == a:
                continue
            inter = int(np.logical_and(masks[a], masks[b]).sum())
            if rank[b] < rank[a]:
                iou = ratio(inter, area[a] + area[b] - inter)
                if not iou <= iou_thr:  # NaN (two empty masks) counts as a duplicate
                    ok = False
            r_a, r_b = ratio(inter, area[a]), ratio(inter, area[b])
            if r_a >= 0.85 and r_b < 0.5 and 1 - r_a * r_b > 1 - inner_thr:
                ok = False
        if ok:
            kept.append(a)
    return kept


def run(masks: np.ndarray, scores, method="auto", **kw) -> list[int]:
    keep = mask_filter(
        torch.from_numpy(np.asarray(masks, bool)), torch.tensor(scores, dtype=torch.float64), method=method, **kw
    )
    assert keep.dtype == torch.int64
    return keep.tolist()


# ---------------------------------------------------------------------------- hand-made cases


def rect(h, w, y0, y1, x0, x1):
    m = np.zeros((h, w), bool)
    m[y0:y1, x0:x1] = True
    return m


def test_duplicate_keeps_the_higher_scored_one():
    a = rect(10, 10, 0, 5, 0, 5)
    b = rect(10, 10, 0, 5, 0, 5)
    b[4, 4] = False  # IoU 24/25 = 0.96 > 0.8
    c = rect(10, 10, 6, 10, 6, 10)
    assert run(np.stack([a, b, c]), [0.8, 0.9, 0.75]) == [1, 2]


def test_iou_exactly_at_threshold_is_kept():
    a = rect(1, 10, 0, 1, 0, 10)  # area 10
    b = rect(1, 10, 0, 1, 0, 8)  # inside a: IoU 8/10 = 0.8, not > 0.8; r_b = 1, r_a = 0.8 < 0.85
    assert run(np.stack([a, b]), [0.9, 0.8]) == [0, 1]


def test_small_mask_inside_a_large_one_is_dropped_whatever_its_rank():
    big = rect(20, 20, 0, 20, 0, 20)  # 400 px
    small = rect(20, 20, 2, 8, 2, 8)  # 36 px, fully inside: r_small = 1, r_big = 0.09
    assert run(np.stack([big, small]), [0.8, 0.95]) == [0]
    assert run(np.stack([big, small]), [0.95, 0.8]) == [0]


def test_inside_ratio_boundary_085():
    part = rect(20, 20, 16, 20, 0, 5)  # 20 px
    covers_17 = np.ones((20, 20), bool)
    covers_17[16, 0:3] = False  # 17 of part's 20 px: r_part = 0.85 -> part is dropped
    covers_16 = np.ones((20, 20), bool)
    covers_16[16, 0:4] = False  # 16 of 20: r_part = 0.8 -> both stay
    assert run(np.stack([covers_17, part]), [0.9, 0.9]) == [0]
    assert run(np.stack([covers_16, part]), [0.9, 0.9]) == [0, 1]
    # the container must be more than twice the overlap: 17 px inside a 34 px mask is kept
    half = rect(20, 20, 16, 20, 0, 5)
    half[16, 0:3] = False
    container = half.copy()
    container[0:4, 10:14] = True
    container[4, 10] = True  # 17 + 17 = 34 px, r_container = 0.5, not < 0.5
    assert run(np.stack([container, part]), [0.9, 0.8]) == [0, 1]


def test_score_rule_and_top3_fallback():
    masks = np.stack([rect(30, 30, 0, 5, 5 * i, 5 * i + 5) for i in range(5)])  # disjoint
    assert run(masks, [0.71, 0.7, 0.9, 0.1, 0.75]) == [0, 2, 4]  # 0.7 is not > 0.7
    # none above 0.7: the three best by score pass the score rule (ties broken by index)
    assert run(masks, [0.3, 0.6, 0.5, 0.6, 0.1]) == [1, 2, 3]
    assert run(masks[:2], [0.3, 0.6]) == [0, 1]


def test_empty_masks():
    e = np.zeros((6, 6), bool)
    a = rect(6, 6, 0, 3, 0, 3)
    # one empty mask is kept (nothing to compare with), a second empty one is a duplicate
    assert run(np.stack([e, a, e]), [0.9, 0.8, 0.85]) == [0, 1]
    assert run(np.zeros((0, 6, 6), bool), []) == []


def test_survivors_keep_original_order_and_work_on_other_image_shapes():
    rng = np.random.default_rng(3)
    masks = rng.random((12, 5, 300)) < 0.5
    scores = rng.random(12)
    assert run(masks, scores) == sorted(run(masks, scores))
    assert run(masks, scores) == reference_keep(masks, scores)


def test_counts_are_exact_on_both_paths():
    rng = np.random.default_rng(0)
    flat = torch.from_numpy(rng.random((37, 4099)) < 0.6)
    ref = flat.double() @ flat.double().T
    for method in ("auto", "float"):
        got = pair_intersections(flat, method=method)
        assert got.dtype == torch.int64
        assert torch.equal(got.double(), ref)
    # tiles of an image, edge tiles partial, masks that touch few tiles
    img = torch.from_numpy(rng.random((23, 150, 201)) < 0.02)
    img[:, :70] = False
    ref = img.reshape(23, -1).double() @ img.reshape(23, -1).double().T
    assert torch.equal(pair_intersections(img).double(), ref)


def test_blob_masks_like_sam_output():
    """Disks and boxes, many nested or duplicated, at a size where the counts are in the thousands."""
    rng = np.random.default_rng(7)
    h, w = 60, 80
    yy, xx = np.mgrid[:h, :w]
    masks = []
    for _ in range(45):
        kind = rng.integers(4)
        if kind == 0 or not masks:
            cy, cx, r = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(3, 30)
            masks.append((yy - cy) ** 2 + (xx - cx) ** 2 < r * r)
        elif kind == 1:
            y0, x0 = rng.integers(0, h - 2), rng.integers(0, w - 2)
            masks.append(rect(h, w, y0, y0 + rng.integers(2, h), x0, x0 + rng.integers(2, w)))
        elif kind == 2:  # near-duplicate of an earlier mask
            m = masks[rng.integers(len(masks))].copy()
            m &= rng.random((h, w)) < 0.97
            masks.append(m)
        else:  # part of an earlier mask
            m = masks[rng.integers(len(masks))] & (rng.random((h, w)) < 0.4)
            masks.append(m)
    masks = np.stack(masks)
    for scores in (rng.uniform(0.6, 1.0, len(masks)), rng.uniform(0.0, 0.7, len(masks))):
        expected = reference_keep(masks, scores)
        assert run(masks, scores) == expected
        assert run(masks, scores, method="float") == expected
    assert 0 < len(expected) < len(masks)


# ---------------------------------------------------------------------------- property test


@st.composite
def mask_sets(draw):
    h, w = draw(st.integers(1, 8)), draw(st.integers(1, 8))
    n = draw(st.integers(0, 12))
    masks: list[np.ndarray] = []
    for _ in range(n):
        kinds = ["rect", "bits", "empty", "full"] + (["dup", "subset", "superset", "minus"] if masks else [])
        kind = draw(st.sampled_from(kinds))
        bits = np.array(draw(st.lists(st.booleans(), min_size=h * w, max_size=h * w)), bool).reshape(h, w)
        if kind == "rect":
            y0, x0 = draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1))
            m = rect(h, w, y0, draw(st.integers(y0 + 1, h)), x0, draw(st.integers(x0 + 1, w)))
        elif kind == "bits":
            m = bits
        elif kind == "empty":
            m = np.zeros((h, w), bool)
        elif kind == "full":
            m = np.ones((h, w), bool)
        else:
            base = masks[draw(st.integers(0, len(masks) - 1))]
            m = {"dup": base.copy(), "subset": base & bits, "superset": base | bits, "minus": base & ~bits}[kind]
        masks.append(m)
    score = st.one_of(st.sampled_from([0.0, 0.5, 0.7, 0.71, 0.9, 1.0]), st.floats(0.0, 1.0))
    scores = draw(st.lists(score, min_size=n, max_size=n))
    stack = np.stack(masks) if masks else np.zeros((0, h, w), bool)
    return stack, scores


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mask_sets(), st.sampled_from([None, (0.5, 0.5, 0.3), (0.95, 0.2, 0.8)]), st.sampled_from(["auto", "float"]))
def test_matches_reference_rule(case, thresholds, method):
    masks, scores = case
    kw = {} if thresholds is None else dict(zip(("iou_thr", "score_thr", "inner_thr"), thresholds))
    assert run(masks, scores, method=method, **kw) == reference_keep(masks, scores, **kw)


def test_rejects_score_count_mismatch():
    with pytest.raises(ValueError):
        mask_filter(torch.zeros(3, 2, 2, dtype=torch.bool), torch.zeros(2))
