"""Sparsification (AUSE / AURG of abs_rel, rmse, a1; 50 steps) over 500 images at 320x96 vs the
straightforward per-image, per-threshold loop of the public code (goal <= 0.1x).

The baseline restates mattpoggi/mono-uncertainty ``evaluate.py`` (``compute_aucs``: one
``np.percentile`` and one masked metric pass per step, for the model and for each oracle).
Images: dense synthetic depth with 20 % holes, a noisy prediction and an uncertainty that
follows the error, quantised to 1/256 as the reference's 16-bit PNG maps are (ties).
Ours: best of 3 passes; the baseline: one pass (DSD_BENCH_QUICK=1: 50 images).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

from dsdtool.metrics import SPARSIFICATION_METRICS, sparsification

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ood_metrics import best_of  # noqa: E402

QUICK = os.environ.get("DSD_BENCH_QUICK") == "1"
N_IMAGES = 50 if QUICK else 500
H, W = 96, 320
INTERVALS = 50


def make_images(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        gt = rng.uniform(1.0, 80.0, (H, W))
        gt[rng.random((H, W)) < 0.2] = 0.0
        pred = np.clip(gt * rng.lognormal(0.0, 0.15, (H, W)), 1e-3, 80.0)
        uncert = np.round(np.abs(gt - pred) * rng.uniform(0.5, 1.5, (H, W)) * 256.0) / 256.0
        yield gt, pred, uncert


def loop_sparsification(gt, pred, uncert, intervals=INTERVALS):
    """AUSE / AURG per metric, one percentile and one masked pass per step (the public code's form)."""
    mask = gt > 0
    gt, pred, uncert = gt[mask], pred[mask], uncert[mask]

    def metric(m, keep):
        g, p = gt[keep], pred[keep]
        if m == "abs_rel":
            return np.mean(np.abs(g - p) / g)
        if m == "rmse":
            return np.sqrt(np.mean((g - p) ** 2))
        return np.mean(np.maximum(g / p, p / g) >= 1.25)

    def area(y, x):
        y, x = np.asarray(y), np.asarray(x)
        return float(np.sum(np.diff(x) * (y[1:] + y[:-1]) / 2.0))

    errors = {"abs_rel": np.abs(gt - pred) / gt, "rmse": (gt - pred) ** 2, "a1": np.maximum(gt / pred, pred / gt)}
    quants = [100.0 / intervals * t for t in range(intervals)]
    x = [1.0 / intervals * t for t in range(intervals + 1)]
    neg = -uncert
    subs = [neg >= np.percentile(neg, q) for q in quants]
    out = {}
    for m in SPARSIFICATION_METRICS:
        model = [metric(m, s) for s in subs] + [0.0]
        neg_err = -errors[m]
        oracle = [metric(m, neg_err >= np.percentile(neg_err, q)) for q in quants] + [0.0]
        out[m] = (area(model, x) - area(oracle, x), metric(m, slice(None)) - area(model, x))
    return out


def main() -> None:
    images = list(make_images(N_IMAGES))

    def ours():
        return [sparsification(g, p, u, intervals=INTERVALS) for g, p, u in images]

    def base():
        return [loop_sparsification(g, p, u) for g, p, u in images]

    t_ours = best_of(ours, 3)
    t0 = time.perf_counter()
    ref = base()
    t_base = time.perf_counter() - t0
    got = ours()
    diff = max(
        max(abs(o[m]["AUSE"] - r[m][0]), abs(o[m]["AURG"] - r[m][1]))
        for o, r in zip(got, ref, strict=True)
        for m in SPARSIFICATION_METRICS
    )
    print(f"sparsification ({N_IMAGES} images {W}x{H}, 3 metrics, {INTERVALS} steps): {t_ours:.2f} s "
          f"({1e3 * t_ours / N_IMAGES:.1f} ms/image) vs per-threshold loop {t_base:.2f} s "
          f"({1e3 * t_base / N_IMAGES:.1f} ms/image) -> ratio {t_ours / t_base:.3f}x (goal <= 0.1x); "
          f"max |AUSE/AURG diff| {diff:.1e}", flush=True)


if __name__ == "__main__":
    main()
