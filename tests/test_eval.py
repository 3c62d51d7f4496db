"""The benchmark metrics on hand-made relevancy maps with known answers, frame matching by name,
and the paper-table aggregator. References are closed forms, OpenCV, numpy, or literal
transcriptions of the published rules written here (never the code under test)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from genls_cli.errors import GenlsError
from genls_cli.evaluation.frames import match_frames
from genls_cli.evaluation.lerf import lerf_iou, localize
from genls_cli.evaluation.ovs import dynamic_threshold, gradient, last_stable_run, median5, ovs_iou, thresholds
from genls_cli.evaluation.paper import aggregate, load_results, render_markdown
from genls_cli.formats.labels import LabelFrame, LabelObject
from genls_cli.query.map_filters import majority_filter, mean_filter
from genls_cli.scenes import Camera

T = torch.from_numpy


# ---------------------------------------------------------------------------- filters


@pytest.mark.parametrize("h,w,k", [(40, 50, 30), (17, 13, 30), (5, 7, 4), (48, 64, 5), (3, 2, 30), (1, 9, 3)])
def test_mean_filter_matches_opencv_filter2d(h, w, k):
    a = np.random.default_rng(h * w + k).random((h, w)).astype(np.float32)
    ref = cv2.filter2D(a, -1, np.ones((k, k)) / (k * k))  # LangSplat's call, default border
    np.testing.assert_allclose(mean_filter(T(a), k).numpy(), ref, rtol=0, atol=3e-7)


def test_mean_filter_plateau_gives_exact_ties_in_closed_form_count():
    # a 50x60 plateau of 0.9 on 0.05: the 30x30 window (rows i-15..i+14) lies inside the plateau
    # for i in [r0+15, r1-14], j in [c0+15, c1-14]: (50-29) x (60-29) pixels, all bit-equal maxima
    a = np.full((120, 160), 0.05, np.float32)
    a[20:70, 30:90] = 0.95
    f = mean_filter(T(a), 30)
    top = f == f.max()
    assert float(f.max()) == np.float32(0.95)
    assert int(top.sum()) == (50 - 29) * (60 - 29)
    rows, cols = torch.nonzero(top, as_tuple=True)
    assert (int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max())) == (35, 55, 45, 75)


def smooth_reference(mask: np.ndarray, scale: int = 3) -> np.ndarray:
    """LangSplat's smooth(): argmax(bincount) over mask[max(0,i-s):min(i+s+1,h-1), ...]."""
    h, w = mask.shape
    out = mask.copy()
    for i in range(h):
        for j in range(w):
            sq = mask[max(0, i - scale) : min(i + scale + 1, h - 1), max(0, j - scale) : min(j + scale + 1, w - 1)]
            out[i, j] = np.argmax(np.bincount(sq.reshape(-1), minlength=1)) if sq.size else 0
    return out


@pytest.mark.parametrize("h,w,p", [(30, 41, 0.5), (12, 9, 0.6), (7, 8, 0.45), (2, 5, 0.5)])
def test_majority_filter_matches_langsplat_smooth(h, w, p):
    m = (np.random.default_rng(h + w).random((h, w)) < p).astype(np.uint8)
    np.testing.assert_array_equal(majority_filter(T(m), 7).numpy(), smooth_reference(m).astype(bool))


def test_majority_filter_ties_go_to_zero_and_last_row_col_are_never_counted():
    # top-left pixel's window is rows 0..3 x cols 0..3 = 16 cells: 8 ones is a tie -> 0, 9 -> 1
    m = np.zeros((20, 20), np.uint8)
    m[0:2, 0:4] = 1
    assert not majority_filter(T(m), 7)[0, 0]
    m[2, 0] = 1
    assert majority_filter(T(m), 7)[0, 0]
    # only the last row and column set: never inside any window -> all zero
    e = np.zeros((15, 15), np.uint8)
    e[-1, :] = 1
    e[:, -1] = 1
    assert not majority_filter(T(e), 7).any()


def test_majority_filter_on_a_square_erodes_the_corners_in_closed_form():
    m = np.zeros((40, 40), np.uint8)
    m[10:30, 10:30] = 1
    out = majority_filter(T(m), 7).numpy()
    # corner (10,10): 4x4=16 of 49 -> 0; (11,11): 5x5=25 > 24.5 -> 1; (10,12): 4x6=24 -> 0; (10,13): 4x7 -> 1
    assert (out[10, 10], out[11, 11], out[10, 12], out[10, 13]) == (False, True, False, True)
    assert out[13:27, 13:27].all() and not out[:9].any()


# ---------------------------------------------------------------------------- LERF localization


def blob_map(h=120, w=160, peaks=(), base=0.5):
    """(h, w) map: ``base`` plus constant squares (row, col, size, value)."""
    a = np.full((h, w), base, np.float32)
    for r, c, s, v in peaks:
        a[r : r + s, c : c + s] = v
    return a


def test_localization_hit_and_miss():
    rel = T(blob_map(peaks=[(40, 60, 40, 0.9)]))[None]
    box_in = (60, 40, 100, 80)  # x1, y1, x2, y2 around the blob
    assert localize(rel, [box_in]).hit
    assert not localize(rel, [(0, 0, 30, 30)]).hit
    # any of several boxes
    assert localize(rel, [(0, 0, 30, 30), box_in]).hit


def test_localization_ties_between_argmax_pixels_any_inside_hits():
    # two identical blobs: the filtered maximum is reached on both; the label's box covers one
    rel = T(blob_map(peaks=[(10, 10, 40, 0.9), (70, 110, 40, 0.9)]))[None]
    loc = localize(rel, [(110, 70, 149, 109)])
    xs = loc.points[:, 0]
    assert (xs < 60).any() and (xs > 100).any()  # argmax pixels on both blobs
    assert loc.hit and len(loc.points) == 2 * (40 - 29) ** 2
    assert not localize(rel, [(60, 0, 100, 119)]).hit


def test_localization_boxes_are_inclusive_on_every_side():
    # a single bright pixel: with a 1x1 "filter" the argmax is exactly (x=50, y=30)
    a = np.zeros((60, 80), np.float32)
    a[30, 50] = 1.0
    rel = T(a)[None]
    assert localize(rel, [(50, 30, 50, 30)], mean_size=1).hit
    assert localize(rel, [(40, 20, 50, 30)], mean_size=1).hit  # on the x2/y2 corner
    assert localize(rel, [(50, 30, 60, 40)], mean_size=1).hit  # on the x1/y1 corner
    assert localize(rel, [(60, 40, 50, 30)], mean_size=1).hit  # corners in either order
    assert not localize(rel, [(51, 30, 60, 40)], mean_size=1).hit
    assert not localize(rel, [(40, 20, 49.9, 30)], mean_size=1).hit


def test_localization_takes_the_level_with_the_highest_filtered_maximum():
    low = blob_map(peaks=[(10, 10, 40, 0.8)])  # level 0: blob top left
    high = blob_map(peaks=[(70, 110, 40, 0.9)])  # level 1: stronger blob bottom right
    rel = T(np.stack([low, high]))
    loc = localize(rel, [(10, 10, 49, 49)])
    assert loc.level == 1 and not loc.hit
    assert localize(rel, [(110, 70, 149, 109)]).hit
    # equal maxima: the first level (s before m before l)
    tie = T(np.stack([high, high]))
    assert localize(tie, [(110, 70, 149, 109)]).level == 0


# ---------------------------------------------------------------------------- LERF IoU


def test_iou_label_with_two_polygons_is_scored_against_their_union():
    frame = LabelFrame(
        "frame_00001.jpg",
        100,
        80,
        [
            LabelObject("mug", (10, 10, 29, 29), np.array([[10, 10], [29, 10], [29, 29], [10, 29]], float)),
            LabelObject("mug", (60, 40, 79, 59), np.array([[60, 40], [79, 40], [79, 59], [60, 59]], float)),
            LabelObject("cup", (40, 60, 49, 69), np.array([[40, 60], [49, 60], [49, 69], [40, 69]], float)),
        ],
    )
    gt = T(frame.mask("mug"))
    assert int(gt.sum()) == 2 * 20 * 20
    one = np.zeros((80, 100), np.float32)
    one[10:30, 10:30] = 1.0
    both = one.copy()
    both[40:60, 60:80] = 1.0
    # mean filter and majority filter off: the mask is exactly the bright squares
    assert lerf_iou(T(both)[None], gt, mean_size=1, smooth_size=0).iou == 1.0
    assert lerf_iou(T(one)[None], gt, mean_size=1, smooth_size=0).iou == 0.5


def lerf_iou_reference(raw: np.ndarray, gt: np.ndarray, thresh=0.4) -> float:
    """LangSplat's activate_stream steps for one level, with OpenCV and the smooth() loop."""
    avg = cv2.filter2D(raw, -1, np.ones((30, 30)) / 900)
    x = 0.5 * (avg + raw)
    x = x - x.min()
    x = x / (x.max() + 1e-9)
    x = np.clip(x * 2.0 - 1.0, 0, 1)
    pred = smooth_reference((x > thresh).astype(np.uint8))
    return float(np.logical_and(gt, pred).sum() / np.logical_or(gt, pred).sum())


def test_iou_default_protocol_matches_a_langsplat_transcription():
    yy, xx = np.mgrid[0:90, 0:120]
    raw = (0.5 + 0.45 * np.exp(-((yy - 40) ** 2 + (xx - 70) ** 2) / 300.0)).astype(np.float32)
    gt = (yy - 40) ** 2 + (xx - 70) ** 2 < 18**2
    res = lerf_iou(T(raw)[None], T(gt))
    assert res.iou == pytest.approx(lerf_iou_reference(raw, gt), abs=2e-3)
    assert 0.3 < res.iou < 1.0


def test_iou_level_is_the_one_with_the_highest_smoothed_maximum_not_the_best_iou():
    gt = np.zeros((80, 100), bool)
    gt[10:50, 10:50] = True
    good = blob_map(80, 100, peaks=[(10, 10, 40, 0.8)])  # matches the label
    bad = blob_map(80, 100, peaks=[(30, 55, 40, 0.95)])  # brighter, elsewhere
    res = lerf_iou(T(np.stack([good, bad])), T(gt))
    assert res.level == 1 and res.iou < 0.1
    assert lerf_iou(T(np.stack([good, good * 0 + 0.5])), T(gt)).iou > 0.8


# ---------------------------------------------------------------------------- 3D-OVS


def test_gradient_and_median_helpers():
    t = thresholds()
    assert len(t) == 99 and t[0] == 0.01 and abs(t[-1] - 0.99) < 1e-12
    f = np.random.default_rng(0).random(99)
    np.testing.assert_allclose(gradient(f, t), np.gradient(f, t), rtol=0, atol=1e-9)
    # zero-padded window of 5, as scipy.signal.medfilt
    np.testing.assert_array_equal(median5(np.array([5.0, 1, 4, 2, 3, 9])), [1, 2, 3, 3, 3, 2])


def test_last_stable_run_uses_occams_end_index():
    s = np.zeros(20, bool)
    s[1:7] = True  # run of 6 -> (1, 7): e is the first unstable index
    s[9:14] = True  # run of 5 -> (9, 14)
    s[16:19] = True  # run of 3: too short
    assert last_stable_run(s) == (9, 14)
    s2 = np.zeros(12, bool)
    s2[7:] = True  # 5 long, to the end -> (7, 11): e is the last index
    assert last_stable_run(s2) == (7, 11)
    assert last_stable_run(np.ones(4, bool)) is None


def ramp_map(object_frac=0.2, ramp_values=60, per_value=0.01, n=10_000):
    """Values: object pixels at 1.0, a ramp of ``ramp_values`` values 0.005, 0.015, ... each on
    ``per_value`` of the image, the rest 0. Already min-max normalised."""
    v = np.zeros(n, np.float32)
    k = int(object_frac * n)
    v[:k] = 1.0
    c = int(per_value * n)
    for i in range(ramp_values):
        v[k + i * c : k + (i + 1) * c] = 0.005 + 0.01 * i
    return v.reshape(100, 100)


def test_dynamic_threshold_on_a_crafted_curve():
    # area falls by 0.01 per 0.01 of threshold (|slope| 1 > 0.4) up to t = 0.60, then stays at
    # 0.2 with score 1: thresholds 0.61..0.99 are stable (the median window keeps 0.60 out),
    # the run reaches the end, so threshold = (0.61 + 0.99) / 2 = 0.80 and slope = 0
    x = ramp_map()
    level, thr, curves = dynamic_threshold(T(x)[None])
    c = curves[0]
    assert c.run == (60, 98) and thr == pytest.approx(0.80) and c.slope == pytest.approx(0.0)
    assert not c.stable[:60].any() and c.stable[60:].all()
    # a second level whose object values spread over (0.9, 1]: the score keeps rising with the
    # threshold (positive slope) and the area changes too fast near the top: level 0 wins
    y = x.copy()
    obj = y == 1.0
    y[obj] = np.linspace(0.9, 1.0, obj.sum(), dtype=np.float32)
    level2, thr2, curves2 = dynamic_threshold(T(np.stack([y, x])))
    assert level2 == 1 and thr2 == pytest.approx(0.80)
    assert curves2[0].slope > curves2[1].slope


def test_dynamic_threshold_without_any_valid_area_falls_back_to_half():
    x = np.zeros((100, 100), np.float32)
    x[0, :10] = 1.0  # 0.1 % of the image: below the 0.5 % minimum area at every threshold
    level, thr, curves = dynamic_threshold(T(x)[None])
    assert (level, thr, curves[0].run, curves[0].slope) == (0, 0.5, None, 999.0)


def test_ovs_iou_uses_the_queried_class_alone_and_a_fixed_threshold_option():
    gt = np.zeros((100, 100), bool)
    gt[20:60, 30:70] = True
    rel = np.full((100, 100), 0.5, np.float32)
    rel[20:60, 30:70] = 0.9  # 16 % of the image: area and score flat between the two values
    res = ovs_iou(T(rel)[None], T(gt), smooth_size=0)
    assert res.iou == pytest.approx(1.0) and res.curves[0].run is not None
    # fixed threshold: level = highest raw maximum
    other = np.full((100, 100), 0.5, np.float32)
    other[70:90, 0:20] = 0.95
    fixed = ovs_iou(T(np.stack([rel, other])), T(gt), threshold=0.5, smooth_size=0)
    assert fixed.level == 1 and fixed.iou == 0.0 and fixed.curves == []
    assert ovs_iou(T(rel)[None], T(gt), threshold=0.5, smooth_size=7).iou > 0.95


# ---------------------------------------------------------------------------- frame matching


def cams(*names):
    return [Camera(n, Path(n), np.eye(4), np.eye(3), 10, 10) for n in names]


def test_frames_are_matched_by_name_not_by_sorted_position():
    cs = cams("frame_00001.jpg", "frame_00002.jpg", "frame_00007.jpg")
    found, missing = match_frames(["frame_00007.jpg", "frame_00002.png", "images/frame_00001.jpg"], cs)
    assert [(n, c.name) for n, c in found] == [
        ("frame_00007.jpg", "frame_00007.jpg"),
        ("frame_00002.png", "frame_00002.jpg"),
        ("images/frame_00001.jpg", "frame_00001.jpg"),
    ]
    ovs = cams("00.jpg", "12.jpg")
    found, _ = match_frames(["12", "0"], ovs)  # view folder names; numeric fallback for "0"
    assert [c.name for _, c in found] == ["12.jpg", "00.jpg"]


def test_missing_frames_are_an_error_or_a_reported_skip():
    cs = cams("frame_00001.jpg", "frame_00002.jpg", "frame_00003.jpg")
    with pytest.raises(GenlsError, match="frame_00042.jpg.*--skip-missing"):
        match_frames(["frame_00001.jpg", "frame_00042.jpg"], cs)
    found, missing = match_frames(["frame_00001.jpg", "frame_00042.jpg"], cs, skip_missing=True)
    assert missing == ["frame_00042.jpg"] and len(found) == 1
    with pytest.raises(GenlsError, match="several cameras"):
        match_frames(["a"], cams("x/a.jpg", "y/a.png"))


# ---------------------------------------------------------------------------- paper tables


def test_aggregator_puts_results_beside_the_paper(tmp_path):
    lerf = {"ramen": (0.70, 0.50), "figurines": (0.80, 0.40), "teatime": (0.90, 0.60), "waldo_kitchen": (1.0, 0.5)}
    paths = []
    for scene, (loc, iou) in lerf.items():
        p = tmp_path / f"{scene}.json"
        p.write_text(json.dumps({"scene": scene, "protocol": "lerf", "summary": {"localization": loc, "iou": iou}}))
        paths.append(p)
    for scene, miou in {"bed": 0.9, "lawn": 0.95}.items():
        p = tmp_path / f"ovs_{scene}.json"
        p.write_text(json.dumps({"scene": scene, "protocol": "3dovs", "summary": {"miou": miou}}))
        paths.append(p)
    agg = aggregate(load_results(paths))
    loc = agg["lerf"]["tables"]["localization"]
    assert [r["scene"] for r in loc] == ["ramen", "figurines", "teatime", "waldo_kitchen", "mean", "pooled"]
    assert loc[-2]["genls"] == pytest.approx(85.0) and loc[-2]["Gen-LangSplat"] == 84.4
    assert loc[-1]["genls"] is None and loc[-1]["queries"] is None  # these results do not count their queries
    assert loc[0]["LangSplat"] == 73.2 and agg["lerf"]["complete"]
    iou = agg["lerf"]["tables"]["iou"]
    assert iou[-2]["genls"] == pytest.approx(50.0) and iou[-2]["Gen-LangSplat"] == 51.6
    ovs = agg["3dovs"]
    assert not ovs["complete"] and ovs["missing"] == ["bench", "room", "sofa"]
    assert ovs["tables"]["miou"][-2]["genls"] == pytest.approx(92.5)
    assert ovs["tables"]["miou"][-2]["Gen-LangSplat"] == 93.3
    md = render_markdown(agg)
    assert "| mean | 85.0 | 84.3 | 84.4 |" in md and "missing: bench, room, sofa" in md
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(GenlsError, match="not a `genls eval --json` result"):
        load_results([bad])
    with pytest.raises(GenlsError, match="twice"):
        aggregate(load_results([paths[0], paths[0]]))


def test_paper_tables_script_prints_and_writes_the_tables(tmp_path):
    import subprocess
    import sys

    from conftest import ROOT

    p = tmp_path / "teatime.json"
    p.write_text(json.dumps({"scene": "teatime", "protocol": "lerf", "summary": {"localization": 0.9, "iou": 0.6}}))
    md = tmp_path / "tables.md"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "paper_tables.py"), str(p), "--markdown", str(md)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert "| teatime | 90.0 | 88.1 | 88.9 |" in proc.stdout and md.read_text().strip() == proc.stdout.strip()
    assert "missing: ramen, figurines, waldo_kitchen" in proc.stdout
    bad = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "paper_tables.py"), str(tmp_path / "nope.json")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "unreadable eval result" in bad.stderr
