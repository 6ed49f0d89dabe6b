"""Report: batched bootstrap of the five OOD metrics vs a loop of ood_metrics over resamples.

N resamples of 2000 ID + 2000 OOD scores (DSD_BENCH_QUICK=1: 200 resamples); goal <= 0.5x.
The two draw different resamples, so only the timing and the spread of the results compare.
"""

from __future__ import annotations

import os

import numpy as np

from dsdtool.benchmark.reference import best_of
from dsdtool.metrics import OOD_KEYS, ood_metrics
from dsdtool.report.bootstrap import bootstrap_ood_metrics


def loop(a, b, n_boot, seed):
    rng = np.random.default_rng(seed)
    out = np.empty((n_boot, len(OOD_KEYS)))
    for i in range(n_boot):
        m = ood_metrics(a[rng.integers(0, a.size, a.size)], b[rng.integers(0, b.size, b.size)])
        out[i] = [m[k] for k in OOD_KEYS]
    return out


def main() -> None:
    quick = os.environ.get("DSD_BENCH_QUICK") == "1"
    n_boot = 200 if quick else 1000
    rng = np.random.default_rng(0)
    a, b = rng.normal(0, 1, 2000), rng.normal(1, 1, 2000)
    ours = best_of(lambda: bootstrap_ood_metrics(a, b, n_boot=n_boot, seed=0))
    base = best_of(lambda: loop(a, b, n_boot, 0), repeat=1 if not quick else 2)
    w_ours = np.ptp(np.percentile(bootstrap_ood_metrics(a, b, n_boot=n_boot, seed=0), [2.5, 97.5], axis=0), axis=0)
    w_base = np.ptp(np.percentile(loop(a, b, n_boot, 1), [2.5, 97.5], axis=0), axis=0)
    print(f"bootstrap ({n_boot} resamples, 2000+2000 scores): {ours:.3f} s vs loop of ood_metrics {base:.3f} s "
          f"-> ratio {ours / base:.2f}x (goal <= 0.5x); AUROC 95% CI width {100 * w_ours[2]:.2f} vs "
          f"{100 * w_base[2]:.2f} pp")


if __name__ == "__main__":
    main()
