"""Depth metrics: hand-computed cases, Monodepth2's pipeline order, properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dsdtool.metrics import (
    DEPTH_KEYS,
    STEREO_SCALE_FACTOR,
    DepthAccumulator,
    crop_mask,
    depth_metrics,
)


def reference_compute_errors(gt, pred):
    """An independent transcription of the textbook definitions (not the module under test)."""
    out = {}
    ratio = np.maximum(gt / pred, pred / gt)
    out["abs_rel"] = np.mean(np.abs(gt - pred) / gt)
    out["sq_rel"] = np.mean(((gt - pred) ** 2) / gt)
    out["rmse"] = np.sqrt(np.mean((gt - pred) ** 2))
    out["rmse_log"] = np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))
    for i, k in enumerate(("a1", "a2", "a3")):
        out[k] = np.mean(ratio < 1.25 ** (i + 1))
    return out


def test_perfect_prediction():
    gt = np.full((8, 8), 12.0)
    m = depth_metrics(gt, gt.copy())
    assert tuple(m) == DEPTH_KEYS
    assert m["abs_rel"] == m["sq_rel"] == m["rmse"] == m["rmse_log"] == 0.0
    assert m["a1"] == m["a2"] == m["a3"] == 1.0


def test_hand_computed():
    gt = np.array([[10.0, 20.0]])
    pred = np.array([[12.0, 20.0]])
    m = depth_metrics(gt, pred)
    assert m["abs_rel"] == pytest.approx(0.1)
    assert m["sq_rel"] == pytest.approx(0.2)
    assert m["rmse"] == pytest.approx(np.sqrt(2.0))
    assert m["a1"] == 1.0


def test_delta_threshold_is_strict():
    gt = np.array([[10.0, 10.0]])
    pred = np.array([[12.5, 10.0]])  # ratio exactly 1.25 is not < 1.25
    assert depth_metrics(gt, pred)["a1"] == 0.5


def test_invalid_pixels_excluded():
    gt = np.array([[0.0, 10.0, 90.0]])  # 0 = no GT, 90 > max_depth
    pred = np.array([[50.0, 10.0, 1.0]])
    m = depth_metrics(gt, pred)
    assert m["abs_rel"] == 0.0


def test_median_scaling_and_clamp_order():
    gt = np.array([[10.0, 20.0, 40.0]])
    pred = gt / 7.0
    assert depth_metrics(gt, pred, median_scaling=True)["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    # Clamp after scaling: a huge prediction is clamped to max_depth.
    m = depth_metrics(np.array([[70.0]]), np.array([[1000.0]]))
    assert m["abs_rel"] == pytest.approx(10.0 / 70.0)


def test_stereo_factor():
    gt = np.array([[5.4, 10.8]])
    pred = gt / STEREO_SCALE_FACTOR
    assert depth_metrics(gt, pred, scale_factor=STEREO_SCALE_FACTOR)["abs_rel"] == pytest.approx(0.0, abs=1e-12)


def test_garg_crop_window_kitti():
    m = crop_mask((375, 1242), "garg")
    rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == (153, 371, 44, 1197)


def test_crop_excludes_pixels():
    gt = np.full((375, 1242), 10.0)
    pred = gt.copy()
    pred[:100] = 1.0  # wrong only above the crop
    assert depth_metrics(gt, pred, crop="garg")["abs_rel"] == 0.0
    assert depth_metrics(gt, pred)["abs_rel"] > 0.0


def test_matches_reference_on_random():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 79, (30, 40))
    pred = gt * rng.uniform(0.7, 1.4, gt.shape)
    # Monodepth2 clamps the prediction to [1e-3, 80] before the errors.
    ref = reference_compute_errors(gt.ravel(), np.clip(pred.ravel(), 1e-3, 80.0))
    m = depth_metrics(gt, pred)
    for k in DEPTH_KEYS:
        assert m[k] == pytest.approx(ref[k], rel=1e-12)


@pytest.mark.parametrize(
    "gt, pred, match",
    [
        (np.zeros((4, 4)), np.ones((4, 4)), "no valid ground-truth"),
        (np.ones((4, 4)), np.ones((4, 5)), "shape"),
        (np.full((4, 4), np.nan), np.ones((4, 4)), "NaN"),
        (np.ones((4, 4)), np.full((4, 4), np.inf), "NaN"),
    ],
)
def test_bad_input(gt, pred, match):
    with pytest.raises(ValueError, match=match):
        depth_metrics(gt, pred)


def test_accumulator_is_per_image_mean():
    rng = np.random.default_rng(1)
    acc = DepthAccumulator(options={"median_scaling": True})
    rows = []
    for _ in range(4):
        gt = rng.uniform(2, 60, (6, 9))
        pred = gt * rng.uniform(0.8, 1.2, gt.shape) / 3.0
        rows.append(depth_metrics(gt, pred, median_scaling=True))
        acc.update(gt, pred)
    mean = acc.compute()
    for k in DEPTH_KEYS:
        assert mean[k] == pytest.approx(np.mean([r[k] for r in rows]))
    assert len(acc.ratios) == 4 and all(2.0 < r < 4.5 for r in acc.ratios)


@settings(max_examples=40, deadline=None)
@given(st.floats(0.05, 20.0))
def test_property_median_scaling_removes_global_scale(c):
    rng = np.random.default_rng(5)
    gt = rng.uniform(1, 70, (5, 7))
    pred = gt * rng.uniform(0.9, 1.1, gt.shape)
    a = depth_metrics(gt, pred, median_scaling=True)
    b = depth_metrics(gt, pred * c, median_scaling=True)
    for k in DEPTH_KEYS:
        assert a[k] == pytest.approx(b[k], rel=1e-6, abs=1e-9)
