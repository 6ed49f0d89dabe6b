"""Every detector fit under torchrun (gloo, 2 CPU processes), in one job: each finishes (no model
keeps a parameter its loss never reaches: DDP would fail at the 2nd step) and the ranks end
with the same weights; rank 0 wrote each model folder."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests._helpers.caches import write_test_cache
from tests._helpers.processes import ENV, torchrun_cmd
from tests.distributed import fit_every_detector

H = W = 64  # the Monodepth2 student (ts) needs >= 64 px a side
SHAPES = {"X0": (3, H, W), "stem": (64, H // 2, W // 2), "X1": (64, H // 4, W // 4), "X2": (128, H // 8, W // 8),
          "X3": (256, H // 16, W // 16), "X4": (512, H // 32, W // 32)}


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    rng = np.random.default_rng(0)
    n = 2 * fit_every_detector.BATCH  # two steps per epoch: an unreduced gradient fails at the 2nd
    layers = {k: rng.random((n, *s), dtype=np.float32) if k == "X0" else rng.standard_normal((n, *s)).astype(np.float32)
              for k, s in SHAPES.items()}
    disp = rng.random((n, 1, H, W), dtype=np.float32) * 0.3 + 0.01
    return write_test_cache(tmp_path_factory.mktemp("fit_all") / "train.h5", layers, disp)


@pytest.mark.slow
def test_every_detector_fits_under_torchrun(cache, tmp_path):
    cmd = torchrun_cmd(cache, tmp_path, quiet=False, entry=(fit_every_detector.__file__,))
    proc = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=900)
    done = json.loads((tmp_path / "results.json").read_text()) if (tmp_path / "results.json").is_file() else {}
    failed = next((label for label in fit_every_detector.FITS if label not in done), None)
    assert proc.returncode == 0, f"fit {failed} under torchrun exited {proc.returncode}:\n{proc.stderr[-3000:]}"
    assert list(done) == list(fit_every_detector.FITS)
    for label, r in done.items():
        assert r["same_weights_on_ranks"], f"{label}: the 2 ranks ended with different weights"
        assert r["steps"] >= 2 and r["world_size"] == 2, (label, r)
        meta = json.loads((tmp_path / label / "detector.json").read_text())
        assert meta["fit"]["world_size"] == 2 and (tmp_path / label / "weights.pt").is_file(), label
