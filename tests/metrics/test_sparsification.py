"""Sparsification / AUSE / AURG: hand cases, a per-threshold reference loop, hypothesis properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from dsdtool.metrics import SPARSIFICATION_METRICS, sparsification

CURVES = ("fraction_removed", "model", "oracle", "random")


def _trapz(y, x) -> float:
    y, x = np.asarray(y, dtype=np.float64), np.asarray(x, dtype=np.float64)
    return float(np.sum(np.diff(x) * (y[1:] + y[:-1]) / 2.0))


def reference_sparsification(gt, pred, uncert, metrics=SPARSIFICATION_METRICS, intervals=50):
    """The straightforward per-threshold loop, restated (not copied) from the public code:
    mattpoggi/mono-uncertainty, evaluate.py, ``compute_aucs`` and ``compute_eigen_errors_v2``
    (Poggi et al., CVPR 2020). Inputs: 1-D arrays of the valid pixels.

    Per step t the most uncertain pixels go: keep ``-uncert >= np.percentile(-uncert, q_t)``
    (a pixel equal to the threshold is kept), metric on the kept mask, curve closed with 0;
    the oracle ranks by the per-pixel error (|g-p|/g, (g-p)^2, max(g/p, p/g)); a1 is the
    outlier fraction (ratio >= 1.25); AURG uses the full-image value as the random area.
    """

    def metric(m, mask):
        g, p = gt[mask], pred[mask]
        if m == "abs_rel":
            return np.mean(np.abs(g - p) / g)
        if m == "rmse":
            return np.sqrt(np.mean((g - p) ** 2))
        return np.mean(np.maximum(g / p, p / g) >= 1.25)

    per_pixel = {
        "abs_rel": np.abs(gt - pred) / gt,
        "rmse": (gt - pred) ** 2,
        "a1": np.maximum(gt / pred, pred / gt),
    }
    quants = [100.0 / intervals * t for t in range(intervals)]
    x = [1.0 / intervals * t for t in range(intervals + 1)]
    neg = -uncert
    masks = [neg >= np.percentile(neg, q) for q in quants]
    out = {}
    for m in metrics:
        model = [metric(m, k) for k in masks] + [0.0]
        neg_err = -per_pixel[m]
        oracle = [metric(m, neg_err >= np.percentile(neg_err, q)) for q in quants] + [0.0]
        full = metric(m, np.ones(gt.size, dtype=bool))
        out[m] = {
            "AUSE": _trapz(model, x) - _trapz(oracle, x),
            "AURG": full - _trapz(model, x),
            "fraction_removed": np.array(x),
            "model": np.array(model, dtype=np.float64),
            "oracle": np.array(oracle, dtype=np.float64),
            "random": np.full(intervals + 1, full),
        }
    return out


def _random_case(rng, h, w, levels=None, tied_errors=False, invalid=0.3):
    gt = rng.uniform(1.0, 80.0, (h, w))
    gt[rng.random((h, w)) < invalid] = 0.0
    pred = gt * rng.uniform(0.6, 1.6, (h, w)) + 0.5
    if tied_errors:
        pred = np.where(rng.random((h, w)) < 0.5, gt * 1.25, gt)  # errors take two values
    uncert = rng.random((h, w))
    if levels is not None:
        uncert = np.round(uncert * (levels - 1))  # a few levels: big tie groups
    return gt, pred, uncert


def _assert_same(ours, ref, tol=1e-9):
    assert set(ours) == set(ref)
    for m in ref:
        assert set(ours[m]) == {"AUSE", "AURG", *CURVES}
        assert ours[m]["AUSE"] == pytest.approx(ref[m]["AUSE"], rel=tol, abs=tol), m
        assert ours[m]["AURG"] == pytest.approx(ref[m]["AURG"], rel=tol, abs=tol), m
        for c in CURVES:
            np.testing.assert_allclose(ours[m][c], ref[m][c], rtol=tol, atol=tol, err_msg=f"{m} {c}")


# --- agreement with the per-threshold loop ---------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("levels", [None, 2, 3, 5])
def test_matches_reference_loop_with_ties(seed, levels):
    rng = np.random.default_rng(seed)
    h, w = rng.integers(4, 30, 2)
    gt, pred, uncert = _random_case(rng, h, w, levels=levels, tied_errors=seed % 3 == 0)
    ours = sparsification(gt, pred, uncert)
    v = gt > 0
    _assert_same(ours, reference_sparsification(gt[v], pred[v], uncert[v]))


@pytest.mark.parametrize("intervals", [1, 2, 7, 20, 50, 200])
def test_matches_reference_loop_any_intervals(intervals):
    rng = np.random.default_rng(intervals)
    gt, pred, uncert = _random_case(rng, 9, 13, levels=4)
    v = gt > 0
    ours = sparsification(gt, pred, uncert, intervals=intervals)
    _assert_same(ours, reference_sparsification(gt[v], pred[v], uncert[v], intervals=intervals))


def test_matches_reference_loop_with_valid_mask_and_subset_of_metrics():
    rng = np.random.default_rng(11)
    gt, pred, uncert = _random_case(rng, 24, 40, levels=3, invalid=0.0)
    valid = rng.random(gt.shape) < 0.4
    ours = sparsification(gt, pred, uncert, valid=valid, metrics=("a1", "rmse"))
    assert list(ours) == ["a1", "rmse"]
    ref = reference_sparsification(gt[valid], pred[valid], uncert[valid], metrics=("a1", "rmse"))
    _assert_same(ours, ref)


def test_flat_input_equals_image_input():
    rng = np.random.default_rng(3)
    gt, pred, uncert = _random_case(rng, 8, 11, levels=3)
    a = sparsification(gt, pred, uncert)
    b = sparsification(gt.ravel(), pred.ravel(), uncert.ravel())
    for m in a:
        assert a[m]["AUSE"] == b[m]["AUSE"] and a[m]["AURG"] == b[m]["AURG"]


# --- hand cases ---------------------------------------------------------------------------------


def test_hand_computed_four_pixels():
    # gt 1, pred 1, 1.1, 1.5, 2: abs_rel errors 0, .1, .5, 1; ratios 1, 1.1, 1.5, 2.
    gt = np.ones(4)
    pred = np.array([1.0, 1.1, 1.5, 2.0])
    uncert = np.array([0.1, 0.2, 0.3, 0.4])  # ranks the pixels as their errors do
    r = sparsification(gt, pred, uncert, intervals=2)
    # Step 0 keeps all; step 1: 50th percentile of -u is -0.25, keeps pixels 0 and 1.
    np.testing.assert_allclose(r["abs_rel"]["model"], [0.4, 0.05, 0.0])
    np.testing.assert_allclose(r["abs_rel"]["fraction_removed"], [0.0, 0.5, 1.0])
    # Area = 0.5 (0.4 + 0.05) / 2 + 0.5 (0.05 + 0) / 2 = 0.125.
    assert r["abs_rel"]["AURG"] == pytest.approx(0.4 - 0.125)
    assert r["abs_rel"]["AUSE"] == pytest.approx(0.0, abs=1e-15)
    # a1 is the outlier fraction: 1.5 and 2 are >= 1.25, so 0.5 of the image, 0 after step 1.
    np.testing.assert_allclose(r["a1"]["model"], [0.5, 0.0, 0.0])
    assert r["a1"]["AURG"] == pytest.approx(0.5 - 0.125)
    np.testing.assert_allclose(r["rmse"]["random"], np.sqrt((0.01 + 0.25 + 1.0) / 4))


def test_a1_threshold_edge_counts_as_outlier():
    # max(g/p, p/g) == 1.25 exactly is an outlier (the reference's >= 1.25).
    r = sparsification([1.0, 1.0], [1.25, 1.0], [0.0, 0.0], metrics=("a1",), intervals=1)
    assert r["a1"]["random"][0] == 0.5


def test_ties_are_kept_whole():
    # u = 1, 1, 0, 0 and 4 steps: the 25th percentile of -u falls inside the tie group of the
    # two uncertain pixels (-1), so nothing is removed; at 50 % both go together.
    gt = np.ones(4)
    pred = np.array([2.0, 1.5, 1.1, 1.0])
    r = sparsification(gt, pred, [1.0, 1.0, 0.0, 0.0], metrics=("abs_rel",), intervals=4)
    curve = r["abs_rel"]["model"]
    full = np.mean([1.0, 0.5, 0.1, 0.0])
    np.testing.assert_allclose(curve, [full, full, 0.05, 0.05, 0.0])


@pytest.mark.parametrize("metric", SPARSIFICATION_METRICS)
def test_uncertainty_equal_to_true_error_gives_zero_ause(metric):
    rng = np.random.default_rng(5)
    gt = rng.uniform(1, 50, (20, 30))
    pred = gt * rng.uniform(0.5, 1.8, gt.shape)
    own_error = {
        "abs_rel": np.abs(gt - pred) / gt,
        "rmse": (gt - pred) ** 2,
        "a1": np.maximum(gt / pred, pred / gt),
    }[metric]
    r = sparsification(gt, pred, own_error, metrics=(metric,))
    assert r[metric]["AUSE"] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(r[metric]["model"], r[metric]["oracle"], rtol=1e-12, atol=1e-12)
    assert r[metric]["AURG"] > 0


@pytest.mark.parametrize("metric", SPARSIFICATION_METRICS)
def test_constant_uncertainty_is_the_random_curve(metric):
    # One tie group: every step keeps every pixel, so the model curve is the random curve at
    # every removed fraction < 1. Only the reference's closing 0 at fraction 1 differs: AURG is
    # the last trapezoid's half, full / (2 intervals), not 0.
    rng = np.random.default_rng(6)
    gt = rng.uniform(1, 50, (10, 12))
    pred = gt * rng.uniform(0.5, 1.8, gt.shape)
    intervals = 50
    r = sparsification(gt, pred, np.full(gt.shape, 0.3), metrics=(metric,), intervals=intervals)[metric]
    np.testing.assert_array_equal(r["model"][:-1], r["random"][:-1])
    assert r["model"][-1] == 0.0
    assert r["AURG"] == pytest.approx(r["random"][0] / (2 * intervals), rel=1e-12)


# --- bad inputs ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(gt=np.zeros((3, 3))), "no valid pixel"),
        (dict(valid=np.zeros((3, 3), dtype=bool)), "no valid pixel"),
        (dict(uncert=np.full((3, 3), np.nan)), "uncert holds"),
        (dict(pred=np.full((3, 3), np.inf)), "pred holds"),
        (dict(gt=np.full((3, 3), np.nan)), "gt holds"),
        (dict(uncert=np.ones((3, 4))), "shape"),
        (dict(pred=np.ones(9)), "shape"),
        (dict(valid=np.ones((4, 3), dtype=bool)), "shape"),
        (dict(gt=np.ones((2, 3, 3)), pred=np.ones((2, 3, 3)), uncert=np.ones((2, 3, 3))), r"\(H, W\)"),
        (dict(pred=np.zeros((3, 3))), "must be > 0"),
        (dict(gt=np.zeros((3, 3)), valid=np.ones((3, 3), dtype=bool)), "must be > 0"),
        (dict(metrics=("abs_rel", "d1")), "unknown sparsification metric"),
        (dict(metrics=()), "metrics is empty"),
        (dict(metrics=("rmse", "rmse")), "twice"),
        (dict(intervals=0), "intervals"),
        (dict(intervals=2.5), "intervals"),
        (dict(intervals=True), "intervals"),
    ],
)
def test_bad_input_raises(kwargs, match):
    args = dict(gt=np.ones((3, 3)), pred=np.ones((3, 3)), uncert=np.ones((3, 3)))
    args.update(kwargs)
    gt, pred, uncert = args.pop("gt"), args.pop("pred"), args.pop("uncert")
    with pytest.raises(ValueError, match=match):
        sparsification(gt, pred, uncert, **args)


def test_single_metric_name_as_string():
    r = sparsification(np.ones(3), [1.0, 2.0, 3.0], [0.0, 1.0, 2.0], metrics="rmse")
    assert list(r) == ["rmse"]


# --- hypothesis properties ------------------------------------------------------------------

depth = st.floats(0.5, 100.0, allow_nan=False, allow_infinity=False)
level = st.integers(0, 4).map(float)


@st.composite
def pixel_sets(draw, min_size=1, max_size=40):
    n = draw(st.integers(min_size, max_size))
    gt = np.array(draw(st.lists(depth, min_size=n, max_size=n)))
    pred = np.array(draw(st.lists(depth, min_size=n, max_size=n)))
    uncert = np.array(draw(st.lists(level, min_size=n, max_size=n)))
    return gt, pred, uncert


@settings(max_examples=60, deadline=None)
@given(pixel_sets(), st.integers(1, 12))
def test_property_matches_reference_loop(case, intervals):
    gt, pred, uncert = case
    _assert_same(
        sparsification(gt, pred, uncert, intervals=intervals),
        reference_sparsification(gt, pred, uncert, intervals=intervals),
    )


@settings(max_examples=40, deadline=None)
@given(pixel_sets(min_size=2), st.randoms(use_true_random=False))
def test_property_pixel_order_does_not_matter(case, rnd):
    gt, pred, uncert = case
    perm = np.array(rnd.sample(range(gt.size), gt.size))
    a = sparsification(gt, pred, uncert)
    b = sparsification(gt[perm], pred[perm], uncert[perm])
    for m in a:
        for k in ("model", "oracle", "random"):
            np.testing.assert_allclose(a[m][k], b[m][k], rtol=1e-12, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(pixel_sets(min_size=2), st.data())
def test_property_mask_really_excludes(case, data):
    gt, pred, uncert = case
    valid = np.array(data.draw(st.lists(st.booleans(), min_size=gt.size, max_size=gt.size)))
    assume(valid.any())
    junk = ~valid
    gt2, pred2, uncert2 = gt.copy(), pred.copy(), uncert.copy()
    gt2[junk], pred2[junk], uncert2[junk] = 1e6, 1e-6, 1e9  # would dominate every metric
    a = sparsification(gt, pred, uncert, valid=valid)
    b = sparsification(gt2, pred2, uncert2, valid=valid)
    for m in a:
        assert a[m]["AUSE"] == b[m]["AUSE"] and a[m]["AURG"] == b[m]["AURG"]


@settings(max_examples=40, deadline=None)
@given(depth, st.lists(st.integers(1, 400), min_size=3, max_size=30, unique=True), st.data())
def test_property_oracle_never_worse_without_ties(gt0, steps, data):
    # With distinct uncertainties and distinct errors every step keeps as many pixels for the
    # model as for the oracle, and the oracle keeps the smallest errors: AUSE >= 0. (Values a
    # few ulps apart would not do: the percentile's interpolation can round onto the lower
    # value and keep one pixel more, as the reference does; hence values on a coarse grid.)
    n = len(steps)
    gt = np.full(n, gt0)
    pred = gt * (1.0 + 0.005 * np.array(steps))
    ranks = data.draw(st.permutations(range(n)))
    uncert = np.array(ranks, dtype=np.float64) / n
    r = sparsification(gt, pred, uncert, metrics=("abs_rel", "rmse"))
    for m in r:
        assert r[m]["AUSE"] >= -1e-12
