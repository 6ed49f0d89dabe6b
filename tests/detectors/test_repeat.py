"""Runs that repeat: two from-scratch seeded fits on one cache give the same tensors and scores;
the stochastic scorers (lr, drop) give the same scores twice (each fit's train_log.csv and
training criterion: test_conformance.py)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from dsdtool.detectors.fitting import BaselineFitConfig, TrainI2IConfig, fit_baseline, train_i2i
from dsdtool.detectors.registry import BASELINES
from dsdtool.detectors.storage import WEIGHTS_FILE
from dsdtool.scoring.run import ScoreConfig, run_score
from tests._helpers.detectors import tiny_configs


def _short(name: str):
    """The tiny config of ``name`` cut to one epoch (two for lr), for the small cache."""
    cfg, _ = tiny_configs()[name]
    if not hasattr(cfg, "epochs"):
        return cfg
    kw = {"epochs": 2 if name == "lr" else 1}
    if hasattr(cfg, "decay_epochs"):
        kw["decay_epochs"] = 0
    return dataclasses.replace(cfg, **kw)


def _flat(state, prefix=""):
    out = {}
    for k, v in state.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def assert_same_weights(a, b):
    sa = _flat(torch.load(a / WEIGHTS_FILE, weights_only=True))
    sb = _flat(torch.load(b / WEIGHTS_FILE, weights_only=True))
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), f"{a.name}: tensor {k} differs between two seeded fits"


def _score_bytes(cache, detector, model, out, seed=0):
    run_score(ScoreConfig(cache=cache, detector=detector, model=model, out=out, seed=seed), quiet=True)
    return out.read_bytes()


@pytest.mark.slow  # two fits from scratch per detector
@pytest.mark.parametrize("name", BASELINES)
def test_baseline_fit_repeats(name, caches, tmp_path):
    folders = []
    for run in ("a", "b"):
        fit_baseline(BaselineFitConfig(name=name, cache=caches["small"], out=tmp_path / run,
                                       detector=_short(name), seed=3), quiet=True)
        folders.append(tmp_path / run)
    assert_same_weights(*folders)
    scores = [_score_bytes(caches["test_clear"], name, f, tmp_path / f"{f.name}.csv", seed=3) for f in folders]
    assert scores[0] == scores[1]


@pytest.mark.slow  # two fits from scratch
def test_train_i2i_repeats(caches, tmp_path):
    cfg, _ = tiny_configs()["i2i"]
    cfg = dataclasses.replace(cfg, epochs=1, decay_epochs=0)
    for run in ("a", "b"):
        train_i2i(TrainI2IConfig(cache=caches["small"], out=tmp_path / run, layers=("X2", "X3"), i2i=cfg, seed=5),
                  quiet=True)
    for layer in ("X2", "X3"):
        assert_same_weights(tmp_path / "a" / layer, tmp_path / "b" / layer)
    s = [_score_bytes(caches["test_fog"], "i2i", tmp_path / run, tmp_path / f"{run}.csv") for run in ("a", "b")]
    assert s[0] == s[1]


@pytest.mark.parametrize("name", [pytest.param("lr", marks=pytest.mark.slow), "drop"])  # lr: importance samples, long
def test_stochastic_score_repeats(name, fitted, caches, tmp_path):
    a = _score_bytes(caches["test_fog"], name, fitted(name), tmp_path / "a.csv", seed=7)
    b = _score_bytes(caches["test_fog"], name, fitted(name), tmp_path / "b.csv", seed=7)
    assert a == b
    c = _score_bytes(caches["test_fog"], name, fitted(name), tmp_path / "c.csv", seed=8)
    assert c != a  # the seed is what fixes the draws
