"""The tie rules (genls_cli/ties.py) on ties built on purpose: equal pixels, equal levels, slopes
closer than their tolerance, and values one float32 step apart. Every case has one answer, the
first in the fixed order, whatever the CPU."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from genls_cli.evaluation.lerf import localize
from genls_cli.evaluation.ovs import dynamic_threshold, ovs_iou, slope_tolerance
from genls_cli.query.map_filters import tie_tolerance
from genls_cli.query.outputs import localization_point
from genls_cli.query.selection import select
from genls_cli.ties import first_best, sum_tolerance, tied

pytestmark = pytest.mark.numeric


def test_the_rule_first_within_tolerance():
    assert first_best([0.2, 0.5, 0.5, 0.1], 0.0) == 1  # exact tie: the first
    assert first_best([0.2, 0.5 - 1e-9, 0.5, 0.1], 1e-8) == 1  # a near-tie: still the first
    assert first_best([0.2, 0.5 - 1e-6, 0.5, 0.1], 1e-8) == 2  # beyond the tolerance: the best
    assert first_best([3.0, 1.0, 1.0 + 1e-12], 1e-9, lowest=True) == 1
    assert tied([1.0, np.nan, 1.0], 0.0).tolist() == [True, False, True]
    assert sum_tolerance(900, 1.0) == pytest.approx(900 * 2**-24 / (1 - 900 * 2**-24))


def test_localization_ties_equal_pixels_and_levels():
    rel = torch.zeros(3, 40, 50)
    rel[1, 10, 30] = rel[1, 25, 5] = 1.0  # two equal peaks on level m
    rel[2, 10, 30] = 1.0
    rel[2, 25, 5] = 1.0 - 2**-23  # level l: the same but one float32 step lower at one peak
    loc = localize(rel, [(29, 9, 31, 11)], mean_size=1)
    assert loc.level == 1  # m and l tie (within the tolerance): the first
    assert sorted(map(tuple, loc.points.tolist())) == [(5, 25), (30, 10)]  # both peaks: x, y
    assert loc.hit
    # 2D query point: among tied pixels the first in row-major order
    out = localization_point({"s": rel[0].numpy(), "m": rel[1].numpy(), "l": rel[2].numpy()}, size=1)
    assert out["level"] == "m" and out["point"] == [30.5, 10.5] and out["ties"] == 2
    # a real difference beyond the tolerance is not a tie
    rel[2, 25, 5] = 1.0 + 10 * tie_tolerance(1)
    assert localize(rel, [], mean_size=1).level == 2


def test_3dovs_level_ties_go_to_the_first_level():
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:60, :80]
    blob = np.exp(-((yy - 30) ** 2 + (xx - 40) ** 2) / 200.0).astype(np.float32)
    base = blob + 0.01 * rng.random((60, 80)).astype(np.float32)
    rel = torch.from_numpy(np.stack([base * 0.1, base, base]))  # m and l identical
    level, thr, curves = dynamic_threshold(rel)
    assert curves[1].slope == curves[2].slope and level in (0, 1)
    assert level == int(
        np.flatnonzero(np.array([c.slope for c in curves]) <= min(c.slope for c in curves) + slope_tolerance())[0]
    )
    res = ovs_iou(rel, torch.from_numpy(blob > 0.5), threshold=0.5)
    assert res.level == 1  # fixed threshold: the highest maximum, m and l tied: m


def test_3d_best_level_ties_go_to_the_larger_selection_then_the_first():
    n = 10
    a = np.zeros((n, 1), np.float32)
    a[:4, 0] = [0.9, 0.8, 0.7, 0.6]
    b = a.copy()
    b[4, 0] = 0.65  # same maximum, selects one more
    sel = select({"s": a, "m": b, "l": a.copy()}, ["q"], 0.55)[0]
    assert sel.level == "m" and len(sel.index) == 5
    sel = select({"s": a, "m": a.copy(), "l": a.copy()}, ["q"], 0.55)[0]
    assert sel.level == "s"  # equal maxima and counts: the first level
