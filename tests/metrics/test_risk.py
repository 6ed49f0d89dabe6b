"""Risk-coverage metrics: hand-computed cases, direct O(n^2) implementations of the definitions,
scipy's Spearman, properties."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from dsdtool.metrics import RISK_KEYS, risk_coverage, risk_metrics, spearman


def direct_areas(scores, residuals) -> tuple[float, float]:
    """The definitions as written: one curve point per distinct threshold t (accept score <= t),
    the coverage-0 point, trapezoids over coverage; O(n^2)."""
    s, r = np.asarray(scores, float), np.asarray(residuals, float)
    n = s.size
    pts = []
    for t in np.unique(s):
        acc = s <= t
        pts.append((acc.mean(), r[acc].mean(), r[acc].sum() / n))
    pts.sort()
    cov = np.array([0.0] + [p[0] for p in pts])
    sel = np.array([pts[0][1]] + [p[1] for p in pts])
    gen = np.array([0.0] + [p[2] for p in pts])
    area = lambda y: float(np.sum(np.diff(cov) * (y[1:] + y[:-1]) / 2))  # noqa: E731
    return area(sel), area(gen)


def direct_spearman(x, y) -> float:
    """Average ranks counted pairwise (#below + (#equal + 1) / 2), then Pearson; O(n^2)."""
    def ranks(v):
        v = np.asarray(v, float)
        return np.array([(v < a).sum() + ((v == a).sum() + 1) / 2 for a in v])
    return float(np.corrcoef(ranks(x), ranks(y))[0, 1])


def test_keys():
    m = risk_metrics([0.1, 0.2, 0.3], [0.5, 0.1, 0.2])
    assert tuple(m) == RISK_KEYS


def test_hand_computed_three_images():
    # scores 1, 2, 3 with Abs Rel 0.1, 0.2, 0.6: points (1/3, 0.1), (2/3, 0.15), (1, 0.3) and
    # (0, 0.1): AURC = 1/3 (0.1 + 0.125 + 0.225) = 0.15; generalized 1/30, 1/10, 3/10 and (0, 0):
    # AUGRC = 1/3 (1/60 + 4/60 + 12/60) = 17/180.
    m = risk_metrics([1.0, 2.0, 3.0], [0.1, 0.2, 0.6])
    assert m["AURC"] == pytest.approx(0.15, abs=1e-12)
    assert m["AUGRC"] == pytest.approx(17 / 180, abs=1e-12)
    assert m["spearman"] == pytest.approx(1.0)


def test_hand_computed_four_images_with_a_tie():
    # sorted: 0.2 (0.1), 0.2 (0.3), 0.5 (0.4), 0.9 (0.2); the tie is accepted whole: points
    # (0.5, 0.2), (0.75, 4/15), (1, 0.25), (0, 0.2): AURC = 0.1 + 7/120 + 31/480 = 107/480;
    # generalized 0.1, 0.2, 0.25: AUGRC = 0.025 + 0.0375 + 0.05625.
    # Ranks: scores 3, 1.5, 1.5, 4; residuals 4, 1, 3, 2 -> covariance 1, spreads 4.5 and 5.
    s, r = [0.5, 0.2, 0.2, 0.9], [0.4, 0.1, 0.3, 0.2]
    m = risk_metrics(s, r)
    assert m["AURC"] == pytest.approx(107 / 480, abs=1e-12)
    assert m["AUGRC"] == pytest.approx(0.11875, abs=1e-12)
    assert m["spearman"] == pytest.approx(1 / np.sqrt(22.5), abs=1e-12)
    # the order inside the tie group does not matter
    assert risk_metrics([0.2, 0.2, 0.5, 0.9], [0.3, 0.1, 0.4, 0.2]) == pytest.approx(m)


def test_a_constant_score_is_one_tie_group():
    # nothing can be rejected but everything: AURC = the mean residual, AUGRC = half of it
    r = [0.1, 0.4, 0.7]
    m = risk_metrics([2.0, 2.0, 2.0], r)
    assert m["AURC"] == pytest.approx(0.4) and m["AUGRC"] == pytest.approx(0.2)
    assert np.isnan(m["spearman"])


@pytest.mark.parametrize("seed", range(6))
def test_equal_to_the_direct_definitions_with_ties(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 40))
    scores = rng.integers(0, max(2, n // 3), n).astype(float)  # many ties
    residuals = rng.gamma(2.0, 0.1, n)
    if seed % 2:
        residuals = np.round(residuals, 1)  # ties in the residuals too
    aurc, augrc = direct_areas(scores, residuals)
    got = risk_coverage(scores, residuals)
    assert got["AURC"] == pytest.approx(aurc, abs=1e-12)
    assert got["AUGRC"] == pytest.approx(augrc, abs=1e-12)
    if np.ptp(scores) > 0 and np.ptp(residuals) > 0:
        want = direct_spearman(scores, residuals)
        assert spearman(scores, residuals) == pytest.approx(want, abs=1e-12)
        assert spearman(scores, residuals) == pytest.approx(stats.spearmanr(scores, residuals).statistic, abs=1e-12)
        assert risk_metrics(scores, residuals) == pytest.approx({**got, "spearman": want}, abs=1e-12)


def test_oracle_beats_random_beats_reversed():
    rng = np.random.default_rng(3)
    r = rng.gamma(2.0, 0.1, 200)
    oracle, rand, worst = risk_coverage(r, r), risk_coverage(rng.normal(size=200), r), risk_coverage(-r, r)
    assert oracle["AURC"] < rand["AURC"] < worst["AURC"]
    assert oracle["AUGRC"] < rand["AUGRC"] < worst["AUGRC"]
    assert spearman(r, r) == pytest.approx(1.0) and spearman(-r, r) == pytest.approx(-1.0)


def test_a_monotone_transform_of_the_score_changes_nothing():
    rng = np.random.default_rng(4)
    s, r = rng.normal(size=50), rng.gamma(2.0, 0.1, 50)
    assert risk_metrics(np.exp(s), r) == pytest.approx(risk_metrics(s, r), abs=1e-12)


@pytest.mark.parametrize(("scores", "residuals", "match"), [
    ([], [], "empty"),
    ([1.0, 2.0], [0.1], "one residual per"),
    ([1.0, np.nan], [0.1, 0.2], "NaN"),
    ([1.0, 2.0], [0.1, np.inf], "NaN/inf"),
])
def test_bad_input_raises(scores, residuals, match):
    with pytest.raises(ValueError, match=match):
        risk_metrics(scores, residuals)
