"""OOD metrics: all five on 1M ID + 1M OOD scores vs sklearn roc_auc_score alone (goal <= 1.0x)."""

from __future__ import annotations

import time

import numpy as np
from sklearn.metrics import roc_auc_score

from dsdtool.metrics import ood_metrics


def best_of(fn, repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    rng = np.random.default_rng(0)
    n = 1_000_000
    id_s = rng.normal(0.0, 1.0, n)
    ood_s = rng.normal(1.0, 1.0, n)
    y = np.r_[np.zeros(n), np.ones(n)]
    s = np.r_[id_s, ood_s]
    ours = best_of(lambda: ood_metrics(id_s, ood_s))
    base = best_of(lambda: roc_auc_score(y, s))
    m = ood_metrics(id_s, ood_s)
    print(f"ood_metrics (5 metrics, 1M+1M): {ours:.3f} s vs sklearn roc_auc_score alone {base:.3f} s "
          f"-> ratio {ours / base:.2f}x (goal <= 1.0x); AUROC {m['AUROC']:.4f} vs {roc_auc_score(y, s):.4f}")


if __name__ == "__main__":
    main()
