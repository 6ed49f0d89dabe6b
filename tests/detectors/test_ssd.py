"""SSD statistics: normalisation, squared Mahalanobis, clusters, covariance choices."""

from __future__ import annotations

import logging
import math
from types import SimpleNamespace

import numpy as np
import pytest
from sklearn.covariance import LedoitWolf

from dsdtool.detectors.ssd import (
    SSDConfig,
    SSDDetector,
    _ssd_check,
    fit_gaussians,
    l2_normalise,
    mahalanobis_min,
)


def _norm(f, mean, std):
    return (l2_normalise(f) - mean) / (std + 1e-10)


def test_empirical_matches_the_reference_formula():
    rng = np.random.default_rng(0)
    train = rng.normal(size=(200, 5)) @ rng.normal(size=(5, 5))
    test = rng.normal(size=(7, 5))
    st = fit_gaussians(train, covariance="empirical")
    f = l2_normalise(train)
    mean, std = f.mean(0), f.std(0)
    z = (f - mean) / (std + 1e-10)
    prec = np.linalg.pinv(np.cov(z.T, bias=True))
    t = _norm(test, mean, std) - z.mean(0)
    np.testing.assert_allclose(mahalanobis_min(test, st), np.einsum("ij,jk,ik->i", t, prec, t), rtol=1e-8)


def test_ledoit_wolf_matches_sklearn():
    rng = np.random.default_rng(1)
    train = rng.normal(size=(30, 8))
    st = fit_gaussians(train)
    f = l2_normalise(train)
    z = (f - f.mean(0)) / (f.std(0) + 1e-10)
    np.testing.assert_allclose(st["precisions"][0], LedoitWolf().fit(z).precision_, rtol=1e-8)


def test_min_over_clusters_and_ood_is_farther():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(100, 3)) * 0.05 + [1, 0, 0]
    b = rng.normal(size=(100, 3)) * 0.05 + [0, 1, 0]
    st = fit_gaussians(np.r_[a, b], clusters=2, seed=0)
    assert st["centers"].shape == (2, 3)
    id_ = mahalanobis_min(np.r_[a[:5], b[:5]], st)
    ood = mahalanobis_min(np.array([[0, 0, 1.0], [1, 1, 1.0]]), st)
    assert ood.min() > id_.max()
    one = fit_gaussians(np.r_[a, b], clusters=1)
    assert mahalanobis_min(np.r_[a[:5], b[:5]], one).mean() > id_.mean()


def test_singular_covariance_warns(caplog):
    rng = np.random.default_rng(3)
    with caplog.at_level(logging.WARNING):
        st = fit_gaussians(rng.normal(size=(5, 20)), covariance="empirical", what="ssd/test")
    assert "5 samples for 20 feature dims" in caplog.text
    assert np.isfinite(mahalanobis_min(rng.normal(size=(3, 20)), st)).all()


def test_too_many_clusters():
    with pytest.raises(ValueError, match="3 clusters for 2 training samples"):
        fit_gaussians(np.ones((2, 4)), clusters=3)


def _with_log(rows, batch_size=32):
    det = SSDDetector(SSDConfig(batch_size=batch_size))
    det.train_log = rows
    return det, SimpleNamespace(n=596)


def test_criterion_divides_by_each_steps_own_chance_level():
    # 19 steps an epoch: 18 of 32 images, the last of 20 (chance ln 63 and ln 39)
    rows = [{"nt_xent": 3.2 if s % 19 else 2.8, "chance": math.log(2 * (32 if s % 19 else 20) - 1)}
            for s in range(1, 191)]
    met, r = _ssd_check(*_with_log(rows))
    last = rows[-19:]
    want = sum(x["nt_xent"] for x in last) / sum(x["chance"] for x in last)
    assert r == pytest.approx(want) and met == (want <= 0.8)
    # against the full batch's chance alone the short batches would read low
    assert r > sum(x["nt_xent"] for x in last) / 19 / math.log(63)


def test_criterion_of_a_log_without_chance_uses_the_full_batch():
    rows = [{"nt_xent": 3.0} for _ in range(40)]
    met, r = _ssd_check(*_with_log(rows))
    assert r == pytest.approx(3.0 / math.log(63)) and met
