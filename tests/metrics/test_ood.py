"""OOD metrics: hand-computed cases, scikit-learn comparisons, hypothesis properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.metrics import (
    auc,
    average_precision_score,
    precision_recall_curve,
    roc_auc_score,
    roc_curve,
)

from dsdtool.metrics import OOD_KEYS, ood_metrics, threshold_at_tpr

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, width=32)
score_lists = st.lists(finite, min_size=1, max_size=60)


def test_keys_and_fractions():
    m = ood_metrics([0.1, 0.2, 0.3], [0.5, 0.6])
    assert tuple(m) == OOD_KEYS
    assert all(0.0 <= v <= 1.0 for v in m.values())


def test_perfect_separation():
    m = ood_metrics(np.arange(100), np.arange(100) + 1000)
    assert m == {"FPR95": 0.0, "DERR": 0.0, "AUROC": 1.0, "AUIN": 1.0, "AUOUT": 1.0}


def test_hand_computed_fpr95_threshold_edge():
    # 20 ID scores 1..20: 95 % TPR needs 19 accepted, so the threshold is score 19.
    # OOD scores: 19 ties with the threshold (accepted: confidence equal counts as accepted),
    # 19.5 and 30 are rejected. FPR95 = 1/3.
    id_s = np.arange(1, 21, dtype=float)
    m = ood_metrics(id_s, [19.0, 19.5, 30.0])
    assert m["FPR95"] == pytest.approx(1 / 3)
    # Move the tie just above the threshold: it is rejected.
    m2 = ood_metrics(id_s, [19.01, 19.5, 30.0])
    assert m2["FPR95"] == 0.0


def test_fpr95_no_interpolation_small_n():
    # n_id = 10: ceil(9.5) = 10 ID samples must be accepted: threshold = max ID score.
    id_s = np.arange(10, dtype=float)
    m = ood_metrics(id_s, [8.5, 9.0, 9.5, 20.0])
    assert m["FPR95"] == pytest.approx(2 / 4)


def test_ties_auroc_half():
    m = ood_metrics([1.0, 1.0], [1.0, 1.0])
    assert m["AUROC"] == 0.5
    assert m["DERR"] == 0.5


def test_derr_hand_computed():
    # ID {0, 1, 2, 3}, OOD {2.5, 4, 5, 6}: accept score <= 3 -> TPR 1, FPR 1/4 -> DERR 0.125.
    m = ood_metrics([0, 1, 2, 3], [2.5, 4, 5, 6])
    assert m["DERR"] == pytest.approx(0.125)


def test_against_sklearn_random():
    rng = np.random.default_rng(1)
    for n_id, n_ood in [(50, 70), (300, 41), (7, 9)]:
        a = np.round(rng.normal(0, 1, n_id), 1)  # rounding makes ties
        b = np.round(rng.normal(0.8, 1, n_ood), 1)
        y = np.r_[np.zeros(n_id), np.ones(n_ood)]
        s = np.r_[a, b]
        m = ood_metrics(a, b)
        assert m["AUROC"] == pytest.approx(roc_auc_score(y, s), abs=1e-12)
        assert m["AUIN"] == pytest.approx(average_precision_score(1 - y, -s), abs=1e-12)
        assert m["AUOUT"] == pytest.approx(average_precision_score(y, s), abs=1e-12)
        fpr, tpr, _ = roc_curve(1 - y, -s, drop_intermediate=False)
        assert m["FPR95"] == pytest.approx(fpr[np.searchsorted(tpr, 0.95)], abs=1e-12)
        assert m["DERR"] == pytest.approx(np.min(0.5 * (1 - tpr) + 0.5 * fpr), abs=1e-12)


@pytest.mark.parametrize("convention", ["pytorch-ood", "openood"])
def test_other_conventions_against_sklearn(convention):
    rng = np.random.default_rng(2)
    a = np.round(rng.normal(0, 1, 200), 1)
    b = np.round(rng.normal(1, 1, 150), 1)
    y = np.r_[np.zeros(a.size), np.ones(b.size)]
    s = np.r_[a, b]
    m = ood_metrics(a, b, convention=convention)
    fpr, tpr, _ = roc_curve(y, s)
    assert m["FPR95"] == pytest.approx(fpr[np.argmax(tpr >= 0.95)], abs=1e-12)  # OpenOOD's rule
    p, r, _ = precision_recall_curve(1 - y, -s)
    assert m["AUIN"] == pytest.approx(auc(r, p), abs=1e-12)
    p, r, _ = precision_recall_curve(y, s)
    assert m["AUOUT"] == pytest.approx(auc(r, p), abs=1e-12)
    assert m["AUROC"] == pytest.approx(roc_auc_score(y, s), abs=1e-12)


def test_conventions_differ_on_skewed_sets():
    rng = np.random.default_rng(3)
    a, b = rng.normal(0, 1, 500), rng.normal(1.5, 1, 50)
    d, o = ood_metrics(a, b), ood_metrics(a, b, convention="openood")
    assert d["AUROC"] == o["AUROC"]
    assert d["FPR95"] != o["FPR95"]


@pytest.mark.parametrize(
    "id_s, ood_s, match",
    [
        ([], [1.0], "id_scores is empty"),
        ([1.0], [], "ood_scores is empty"),
        ([1.0, np.nan], [1.0], "NaN"),
        ([1.0], [np.inf], "NaN/inf"),
    ],
)
def test_bad_input_raises(id_s, ood_s, match):
    with pytest.raises(ValueError, match=match):
        ood_metrics(id_s, ood_s)


def test_unknown_convention():
    with pytest.raises(ValueError, match="unknown convention"):
        ood_metrics([1.0], [2.0], convention="odin2")


@settings(max_examples=60, deadline=None)
@given(score_lists, score_lists)
def test_property_auroc_antisymmetric(a, b):
    m = ood_metrics(a, b)
    neg = ood_metrics([-x for x in a], [-x for x in b])
    assert m["AUROC"] + neg["AUROC"] == pytest.approx(1.0, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(score_lists, score_lists)
def test_property_ranges_and_derr_bound(a, b):
    m = ood_metrics(a, b)
    assert all(0.0 <= v <= 1.0 + 1e-12 for v in m.values())
    assert m["DERR"] <= 0.5


@settings(max_examples=40, deadline=None)
@given(score_lists, st.floats(1.0, 100.0), st.floats(-50, 50))
def test_property_invariant_to_monotone_transform(a, scale, shift):
    b = [x + 1.0 for x in a]
    m1 = ood_metrics(a, b)
    m2 = ood_metrics([scale * x + shift for x in a], [scale * x + shift for x in b])
    for k in ("AUROC", "FPR95", "DERR"):
        assert m1[k] == pytest.approx(m2[k], abs=1e-9)


def test_threshold_at_tpr():
    s = np.arange(1, 21, dtype=float)
    assert threshold_at_tpr(s, 0.95) == 19.0
    assert threshold_at_tpr(s, 1.0) == 20.0
    assert np.mean(s <= threshold_at_tpr(s)) >= 0.95


def _sklearn_reference(a, b, convention):
    """The five metrics from scikit-learn curves, as the tests above define them."""
    y = np.r_[np.zeros(a.size), np.ones(b.size)]
    s = np.r_[a, b]
    out = {"AUROC": roc_auc_score(y, s)}
    fpr, tpr, _ = roc_curve(1 - y, -s, drop_intermediate=False)
    out["DERR"] = min(0.5, np.min(0.5 * (1 - tpr) + 0.5 * fpr))
    if convention == "dsdtool":
        out["FPR95"] = fpr[np.searchsorted(tpr, 0.95)]
        out["AUIN"] = average_precision_score(1 - y, -s)
        out["AUOUT"] = average_precision_score(y, s)
    else:
        fpr_o, tpr_o, _ = roc_curve(y, s)
        out["FPR95"] = fpr_o[np.argmax(tpr_o >= 0.95)]
        p, r, _ = precision_recall_curve(1 - y, -s)
        out["AUIN"] = auc(r, p)
        p, r, _ = precision_recall_curve(y, s)
        out["AUOUT"] = auc(r, p)
    return out


@pytest.mark.parametrize("convention", ["dsdtool", "openood"])
@pytest.mark.parametrize(
    "case",
    ["no_ties", "tie_across_classes_only", "ties_within_id_only", "ties_at_both_ends", "heavy_ties"],
)
def test_tie_paths_against_sklearn(convention, case):
    # The metrics take a no-ties shortcut; every way a tie can arise must leave it.
    rng = np.random.default_rng(7)
    a, b = rng.normal(0, 1, 157), rng.normal(0.7, 1, 93)
    if case == "tie_across_classes_only":
        a[3] = b[11]
    elif case == "ties_within_id_only":
        a[5] = a[6]
    elif case == "ties_at_both_ends":
        # The lowest and the highest score shared by several samples of both classes (PR end points).
        a[:3], b[:2] = -9.0, -9.0
        a[3:5], b[2:6] = 9.0, 9.0
    elif case == "heavy_ties":
        a, b = np.round(a), np.round(b)
    m = ood_metrics(a, b, convention=convention)
    ref = _sklearn_reference(a, b, convention)
    for key in OOD_KEYS:
        assert m[key] == pytest.approx(ref[key], abs=1e-12), key


@settings(max_examples=80, deadline=None)
@given(
    st.lists(st.integers(-3, 3), min_size=1, max_size=25),
    st.lists(st.integers(-3, 3), min_size=1, max_size=25),
    st.sampled_from(["dsdtool", "openood"]),
)
def test_property_ties_everywhere_against_sklearn(a, b, convention):
    # Few distinct values: ties within and across the classes, at both ends.
    a, b = np.array(a, dtype=float), np.array(b, dtype=float)
    m = ood_metrics(a, b, convention=convention)
    ref = _sklearn_reference(a, b, convention)
    for key in OOD_KEYS:
        assert m[key] == pytest.approx(ref[key], abs=1e-12), key


@pytest.mark.parametrize("convention", ["dsdtool", "openood"])
def test_both_tie_strategies_agree(monkeypatch, convention):
    # Ties are fixed per sample when few, merged into weighted runs when many: same numbers.
    import dsdtool.metrics.ood as ood

    rng = np.random.default_rng(9)
    for decimals in (1, 2, 3):
        a, b = np.round(rng.normal(0, 1, 400), decimals), np.round(rng.normal(0.5, 1, 300), decimals)
        results = []
        for few in (0, 10**9):  # 0: always runs; huge: always per sample
            monkeypatch.setattr(ood, "_FEW_TIES", few)
            results.append(ood_metrics(a, b, convention=convention))
        for key in OOD_KEYS:
            assert results[0][key] == pytest.approx(results[1][key], abs=1e-12), key
