"""OOD metrics on 1M ID + 1M OOD scores: all five vs np.sort of the same 2M values (goal <= 3x)
and vs sklearn roc_auc_score alone (goal <= 1.0x). Risk-coverage on 1M images: AURC + AUGRC vs
one np.argsort of the 1M scores (goal <= 2x); with Spearman, which also ranks the residuals, vs
two argsorts (goal <= 2x, each sort within 2x as above) and vs scipy.stats.spearmanr alone.

Each timing is the best of 9 (DSD_BENCH_QUICK=1: 3) runs, ours and the baseline alternately.
"""

from __future__ import annotations

import os

import numpy as np
from sklearn.metrics import roc_auc_score

from dsdtool.benchmark.reference import best_of, interleaved
from dsdtool.metrics import ood_metrics, risk_coverage, risk_metrics

QUICK = os.environ.get("DSD_BENCH_QUICK") == "1"
REPEAT = 3 if QUICK else 9


def main() -> None:
    rng = np.random.default_rng(0)
    n = 1_000_000
    id_s = rng.normal(0.0, 1.0, n)
    ood_s = rng.normal(1.0, 1.0, n)
    y = np.r_[np.zeros(n), np.ones(n)]
    s = np.r_[id_s, ood_s]
    cases = [
        ("dsdtool", id_s, ood_s, "no ties"),
        ("openood", id_s, ood_s, "no ties"),
        ("dsdtool", id_s.astype(np.float32), ood_s.astype(np.float32), "float32 scores: some ties"),
        ("dsdtool", np.round(id_s, 3), np.round(ood_s, 3), "rounded to 1e-3: heavy ties"),
    ]
    for convention, a, b, what in cases:
        merged = np.r_[a, b].astype(np.float64)  # ood_metrics works in float64 too
        base, ours = interleaved(lambda m=merged: np.sort(m), lambda a=a, b=b, c=convention: ood_metrics(a, b, convention=c), REPEAT)
        print(f"ood_metrics {convention} (5 metrics, 1M+1M, {what}): {ours:.3f} s vs np.sort of the same 2M "
              f"{base:.3f} s -> ratio {ours / base:.2f}x (goal <= 3x)", flush=True)
    ours = best_of(lambda: ood_metrics(id_s, ood_s))
    base = best_of(lambda: roc_auc_score(y, s))
    m = ood_metrics(id_s, ood_s)
    print(f"ood_metrics (5 metrics, 1M+1M): {ours:.3f} s vs sklearn roc_auc_score alone {base:.3f} s "
          f"-> ratio {ours / base:.2f}x (goal <= 1.0x); AUROC {m['AUROC']:.4f} vs {roc_auc_score(y, s):.4f}")

    risk_cases()


def risk_cases(n: int = 1_000_000) -> None:
    """AURC / AUGRC (one sort of the scores) and Spearman (one of the residuals too) over n images."""
    from scipy.stats import spearmanr

    rng = np.random.default_rng(1)
    score = rng.normal(0.0, 1.0, n)
    abs_rel = np.abs(0.1 + 0.05 * score + rng.normal(0.0, 0.05, n))
    for what, s in (("no ties", score), ("rounded to 1e-3: heavy ties", np.round(score, 3))):
        base, ours = interleaved(lambda s=s: np.argsort(s), lambda s=s: risk_coverage(s, abs_rel), REPEAT)
        print(f"risk_coverage (AURC + AUGRC, {n // 1000}k images, {what}): {ours:.3f} s vs one np.argsort "
              f"{base:.3f} s -> ratio {ours / base:.2f}x (goal <= 2x)", flush=True)
    base, ours = interleaved(lambda: (np.argsort(score), np.argsort(abs_rel)), lambda: risk_metrics(score, abs_rel), REPEAT)
    print(f"risk_metrics (AURC + AUGRC + spearman, {n // 1000}k): {ours:.3f} s vs two np.argsort (scores and "
          f"residuals) {base:.3f} s -> ratio {ours / base:.2f}x (goal <= 2x)", flush=True)
    base = best_of(lambda: spearmanr(score, abs_rel))
    print(f"risk_metrics (AURC + AUGRC + spearman, {n // 1000}k): {ours:.3f} s vs scipy.stats.spearmanr alone "
          f"{base:.3f} s -> ratio {ours / base:.2f}x (goal <= 1x); "
          f"spearman {risk_metrics(score, abs_rel)['spearman']:.6f} vs {spearmanr(score, abs_rel).statistic:.6f}")


if __name__ == "__main__":
    main()
