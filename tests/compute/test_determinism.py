"""Repeatable fits (docs/scale_out.md, "Repeatable runs"): deterministic algorithms always on the
CPU; on CUDA only with --deterministic (plus deterministic cuDNN and cuBLAS's fixed workspace),
none of it left on after the block; --deterministic reaches the fit from the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from dsdtool.cli import app
from dsdtool.compute.devices import CUBLAS_DETERMINISTIC, deterministic
from dsdtool.core.errors import ConfigError
from dsdtool.detectors.fitting import BaselineFitConfig
from tests._helpers.caches import write_test_cache


def _state():
    return torch.are_deterministic_algorithms_enabled(), torch.backends.cudnn.deterministic


@pytest.mark.parametrize("device, strict, inside", [("cpu", False, (True, False)), ("cpu", True, (True, False)),
                                                    ("cuda", False, (False, False)), ("cuda", True, (True, True))])
def test_deterministic_block(device, strict, inside, monkeypatch):
    monkeypatch.delenv("CUBLAS_WORKSPACE_CONFIG", raising=False)
    before = _state()
    with deterministic(device, strict):
        assert _state() == inside
    assert _state() == before
    import os

    assert os.environ.get("CUBLAS_WORKSPACE_CONFIG") == (CUBLAS_DETERMINISTIC if inside[1] else None)


def test_a_workspace_config_of_the_user_is_kept(monkeypatch):
    monkeypatch.setenv("CUBLAS_WORKSPACE_CONFIG", ":16:8")
    with deterministic("cuda", True):
        import os

        assert os.environ["CUBLAS_WORKSPACE_CONFIG"] == ":16:8"


def test_deterministic_with_the_autotuner_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="--deterministic with --cudnn-benchmark"):
        BaselineFitConfig(name="vae", cache=tmp_path / "c.h5", deterministic=True, cudnn_benchmark=True)


def test_fit_takes_deterministic(tmp_path):
    rng = np.random.default_rng(0)
    cache = write_test_cache(tmp_path / "train.h5", {"X0": rng.random((8, 3, 16, 32), dtype=np.float32)},
                             rng.random((8, 1, 16, 32), dtype=np.float32))
    res = CliRunner().invoke(app, ["--quiet", "baselines", "fit", "vae", "--cache", str(cache), "--epochs", "1",
                                   "--batch-size", "4", "--image-size", "16x32", "--deterministic",
                                   "--out", str(tmp_path / "vae")])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "vae" / "config.json").read_text())["deterministic"] is True
