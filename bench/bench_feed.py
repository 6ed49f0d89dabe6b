"""Feeding the detectors (issue 28, section C), measured on this machine side by side:

- i2i fit streamed from an HDF5 cache larger than its memory budget (the budget set to 0, so
  every batch is read from the file on the read-ahead thread) vs the same fit from memory:
  training samples/s of the optimisation steps (train_log.csv's seconds), goal >= 0.9x;
- scoring (i2i, the model just fitted) with the cache read ahead on a background thread vs read
  in the scoring thread: images/s;
- the per-step logging cost of the training loop: a step that does nothing but return its
  losses, as floats read at each step (`.item()`, what every step did before) vs 0-d tensors
  read every LOG_EVERY steps: microseconds per step. On a CPU `.item()` waits for nothing; on a
  GPU it waits for the whole step, which this machine cannot show.

Each side is the faster of interleaved repeats (the host's speed moves between minutes).
DSD_BENCH_QUICK=1: a smaller cache and fewer repeats.
"""

from __future__ import annotations

import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests._helpers.caches import write_test_cache  # noqa: E402

QUICK = os.environ.get("DSD_BENCH_QUICK") == "1"
N, H, W = (48, 64, 192) if QUICK else (128, 96, 320)
REPEATS = 2 if QUICK else 3
LAYER = "X0"  # the largest rows: the read that streaming adds costs most here


def make_cache(path: Path) -> Path:
    rng = np.random.default_rng(0)
    x0 = rng.random((N, 3, H, W), dtype=np.float32)
    disp = rng.random((N, 1, H, W), dtype=np.float32) * 0.3
    return write_test_cache(path, {LAYER: x0}, disp)  # float16 layers, one row a chunk: as extract writes


def fit_rate(cache: Path, out: Path, budget: int | None) -> float:
    """Training samples/s of one tiny i2i fit (steps only) with the preload budget ``budget``."""
    from dsdtool.detectors import training
    from dsdtool.detectors.fitting import TrainI2IConfig, train_i2i
    from dsdtool.detectors.i2i import I2IConfig

    saved = training.PRELOAD_MAX_BYTES
    if budget is not None:
        training.PRELOAD_MAX_BYTES = budget
    try:
        cfg = I2IConfig(layer=LAYER, epochs=2, decay_epochs=1, ngf=8, ndf=8, adapter_channels=8, batch_size=8)
        train_i2i(TrainI2IConfig(cache=cache, out=out, layers=(LAYER,), i2i=cfg, restart=True), quiet=True)
    finally:
        training.PRELOAD_MAX_BYTES = saved
    import json

    hist = json.loads((out / LAYER / "detector.json").read_text())["history"]
    return sum(h["samples_per_s"] * h["seconds"] for h in hist) / sum(h["seconds"] for h in hist)


def score_rate(cache: Path, model: Path, out: Path, ahead: int) -> float:
    from dsdtool.cache import reader
    from dsdtool.scoring.run import ScoreConfig, run_score

    saved = reader.READ_AHEAD
    reader.READ_AHEAD = ahead
    try:
        if out.exists():
            out.unlink()
        t0 = time.perf_counter()
        run_score(ScoreConfig(cache=cache, model=model, detector="i2i", out=out, batch_size=8), quiet=True)
        return N / (time.perf_counter() - t0)
    finally:
        reader.READ_AHEAD = saved


def logging_cost_us(as_tensors: bool, steps: int = 2000) -> float:
    """Microseconds per step of the training loop around a step that only returns its losses."""
    import torch

    from dsdtool.detectors.training import TrainTask, run_training

    class Rows:  # a feed of `steps` empty batches
        def __len__(self):
            return steps

        def epoch(self, seed):
            batch = {"x": torch.zeros(1)}
            for _ in range(steps):
                yield batch

    a, b = torch.tensor(1.0), torch.tensor(2.0)

    def step(batch):
        if as_tensors:
            return {"loss": a * 1.0, "aux": b * 1.0}
        return {"loss": (a * 1.0).item(), "aux": (b * 1.0).item()}

    task = TrainTask(modules={}, optimizers={}, step=step)
    t0 = time.perf_counter()
    run_training(task, Rows(), epochs=1, seed=0)
    return (time.perf_counter() - t0) / steps * 1e6


def main() -> None:
    logging.disable(logging.WARNING)  # tiny fits warn that they are undertrained: expected here
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cache = make_cache(tmp / "train.h5")
        per_row = 4 * (3 + 1) * H * W
        print(f"cache: {N} rows of {LAYER} + disp at {H}x{W} ({N * per_row / 2**20:.1f} MB as float32), "
              "batch 8, 2 epochs")
        mem, streamed = [], []
        for _ in range(REPEATS):
            mem.append(fit_rate(cache, tmp / "mem", None))
            streamed.append(fit_rate(cache, tmp / "streamed", 0))
        m, s = max(mem), max(streamed)
        print(f"i2i fit streamed (budget 0 < {N * per_row / 2**20:.1f} MB) vs from memory: {s:.1f} vs {m:.1f} "
              f"samples/s -> ratio {s / m:.2f}x (goal >= 0.9x)")
        with_ahead, without = [], []
        for _ in range(REPEATS):
            with_ahead.append(score_rate(cache, tmp / "mem", tmp / "a.csv", 2))
            without.append(score_rate(cache, tmp / "mem", tmp / "b.csv", 0))
        a, b = max(with_ahead), max(without)
        print(f"score i2i read ahead (2 batches) vs in the scoring thread: {a:.1f} vs {b:.1f} images/s "
              f"-> ratio {a / b:.2f}x (goal >= 1x)")
    deferred = min(logging_cost_us(True) for _ in range(REPEATS))
    per_step = min(logging_cost_us(False) for _ in range(REPEATS))
    print(f"training loop per step, losses read every 50 steps vs .item() each step: {deferred:.1f} vs "
          f"{per_step:.1f} us/step -> ratio {deferred / per_step:.2f}x (on a GPU each .item() also waits for "
          "the step)")


if __name__ == "__main__":
    main()
