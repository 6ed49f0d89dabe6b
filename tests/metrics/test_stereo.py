"""Stereo metrics: threshold edges, masks, per-image vs pooled aggregation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dsdtool.metrics import STEREO_KEYS, StereoAccumulator, stereo_metrics


def test_perfect_prediction():
    gt = np.full((5, 5), 40.0)
    m = stereo_metrics(gt, gt.copy())
    assert tuple(m) == STEREO_KEYS
    assert all(v == 0.0 for v in m.values())


def test_exactly_3px_is_not_a_d1_outlier():
    gt = np.full((1, 4), 100.0)
    pred = gt + np.array([[3.0, 3.0001, 5.0, 0.0]])
    m = stereo_metrics(gt, pred)
    # e = 3 is not > 3; e = 5 on d* = 100 is not > 5 %; only 3.0001 is... not > 5 % either.
    assert m["D1"] == 0.0
    assert m["Thres3"] == pytest.approx(2 / 4)
    assert m["Thres1"] == pytest.approx(3 / 4)


def test_exactly_3px_decides_d1_where_5_percent_does_not():
    # On d* = 10 every error here is above 5 % of d*, so the 3 px edge alone decides D1: an
    # error of exactly 3 px is not an outlier (a `>=` slip makes D1 2/3), 3.0001 px is.
    gt = np.full((1, 3), 10.0)
    pred = gt - np.array([[3.0, 3.0001, 2.0]])
    m = stereo_metrics(gt, pred)
    assert m["D1"] == pytest.approx(1 / 3)
    assert m["Thres3"] == pytest.approx(1 / 3)


def test_d1_needs_both_conditions():
    gt = np.array([[10.0, 100.0, 100.0]])
    pred = np.array([[14.0, 104.0, 106.0]])
    # 4 px on 10 -> 40 % & > 3 px: outlier; 4 px on 100 -> 4 %: no; 6 px on 100 -> 6 %: outlier.
    assert stereo_metrics(gt, pred)["D1"] == pytest.approx(2 / 3)


def test_relative_edge_exactly_5_percent():
    gt = np.array([[80.0]])
    pred = np.array([[84.0]])  # 4 px > 3 px, 4/80 = 5 % exactly: not > 5 %
    assert stereo_metrics(gt, pred)["D1"] == 0.0


def test_invalid_gt_excluded_and_valid_mask():
    gt = np.array([[0.0, 50.0, 50.0]])
    pred = np.array([[99.0, 50.0, 80.0]])
    assert stereo_metrics(gt, pred)["EPE"] == pytest.approx(15.0)
    assert stereo_metrics(gt, pred, valid=np.array([[True, True, False]]))["EPE"] == 0.0


def test_max_disp_excludes_large_gt():
    gt = np.array([[50.0, 200.0]])
    pred = np.array([[50.0, 100.0]])
    assert stereo_metrics(gt, pred, max_disp=192)["EPE"] == 0.0


def test_fg_bg_split():
    gt = np.full((2, 2), 50.0)
    pred = gt.copy()
    pred[0, 0] = 60.0
    fg = np.array([[True, False], [False, False]])
    m = stereo_metrics(gt, pred, fg_mask=fg)
    assert m["D1_fg"] == 1.0 and m["D1_bg"] == 0.0 and m["D1"] == 0.25


def test_pooled_vs_per_image_mean():
    acc = StereoAccumulator()
    # Image A: 1 pixel, outlier. Image B: 3 pixels, no outlier.
    acc.update(np.array([[50.0]]), np.array([[60.0]]))
    acc.update(np.full((1, 3), 50.0), np.full((1, 3), 50.0))
    assert acc.per_image_mean()["D1"] == pytest.approx(0.5)
    assert acc.pooled()["D1"] == pytest.approx(0.25)


@pytest.mark.parametrize(
    "gt, pred, match",
    [
        (np.zeros((3, 3)), np.ones((3, 3)), "no valid"),
        (np.ones((3, 3)), np.ones((3, 4)), "shape"),
        (np.ones((3, 3)), np.full((3, 3), np.nan), "NaN"),
    ],
)
def test_bad_input(gt, pred, match):
    with pytest.raises(ValueError, match=match):
        stereo_metrics(gt, pred)


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 6), st.integers(1, 6), st.integers(0, 10_000))
def test_property_batchwise_equals_one_pass(h, w, seed):
    rng = np.random.default_rng(seed)
    gts = [rng.uniform(1, 150, (h, w)) for _ in range(3)]
    preds = [g + rng.normal(0, 4, g.shape) for g in gts]
    acc = StereoAccumulator()
    for g, p in zip(gts, preds, strict=True):
        acc.update(g, p)
    one = stereo_metrics(np.hstack(gts), np.hstack(preds))
    pooled = acc.pooled()
    for k in STEREO_KEYS:
        assert pooled[k] == pytest.approx(one[k], rel=1e-9, abs=1e-12)
