"""Image-level risk-coverage metrics: does a score flag the images whose depth is wrong?

A detector's score (higher = more OOD) is read as an inverse confidence: at coverage c the
images with the lowest scores are accepted (a fraction c of them), the rest rejected. The
residual is each image's depth error (Abs Rel). Definitions as in Traub et al., "Overcoming
common flaws in the evaluation of selective classification systems" (NeurIPS 2024) and its
FD-Shifts code (``RiskCoverageStats``; read, not copied), documented in docs/metrics.md:

- the curve has one point per distinct score: accepting every image with score <= t, for each
  distinct t (a tie group is accepted or rejected whole), plus the point at coverage 0;
- selective risk at a point = mean residual of the accepted images (at coverage 0: the value
  of the last point); generalized risk = sum of the accepted residuals / N (at coverage 0: 0);
- AURC / AUGRC = the trapezoid area under the selective / generalized risk over coverage.

``spearman`` is the rank correlation of score and residual (average ranks for ties): > 0 when
higher scores go with larger depth errors. Everything is computed from one sort of the scores
(and, for ``spearman``, one of the residuals). Pure numpy; values in the residual's units.
"""

from __future__ import annotations

import numpy as np

from dsdtool.metrics._checks import as_finite_1d

RISK_KEYS = ("AURC", "AUGRC", "spearman")


def _inputs(scores, residuals) -> tuple[np.ndarray, np.ndarray]:
    s = as_finite_1d(scores, "scores")
    r = as_finite_1d(residuals, "residuals")
    if s.size != r.size:
        raise ValueError(f"scores has {s.size} values but residuals has {r.size}; give one residual per scored image")
    return s, r


def _group_ends(sorted_values: np.ndarray) -> np.ndarray | None:
    """One past the last index of each run of equal values in a sorted array; None if no two are equal."""
    ends = np.flatnonzero(sorted_values[1:] != sorted_values[:-1])
    if ends.size == sorted_values.size - 1:
        return None
    ends += 1
    return np.append(ends, sorted_values.size)


def _areas(ends: np.ndarray | None, cum: np.ndarray) -> tuple[float, float]:
    """(AURC, AUGRC) from the accepted counts at each curve point (None: every count 1..n, no
    ties) and the cumulative residuals in accepting order. Trapezoids over coverage; the
    coverage-0 point holds the first point's selective risk and a generalized risk of 0."""
    n = cum.size
    if ends is None:
        selective = cum / np.arange(1, n + 1)
        aurc = (2.0 * float(selective.sum()) + float(selective[0]) - float(selective[-1])) / (2.0 * n)
        augrc = (2.0 * float(cum.sum()) - float(cum[-1])) / (2.0 * n * n)
        return aurc, augrc
    total = cum[ends - 1]  # sum of the residuals accepted at each point
    step = np.diff(ends, prepend=0).astype(np.float64)  # images gained from the previous point
    selective = total / ends
    aurc = (float(step @ selective) + float(step[0] * selective[0]) + float(step[1:] @ selective[:-1])) / (2.0 * n)
    augrc = (float(step @ total) + float(step[1:] @ total[:-1])) / (2.0 * n * n)
    return aurc, augrc


def risk_coverage(scores, residuals) -> dict[str, float]:
    """AURC and AUGRC of ``scores`` (higher = less trusted) against per-image ``residuals``.

    Args:
        scores: (n,) one score per image, higher = more OOD (rejected first).
        residuals: (n,) one loss per image (e.g. its Abs Rel), >= 0 in the usual case.

    Returns:
        {"AURC", "AUGRC"} in the residual's units (FD-Shifts prints them x 1000).

    Raises:
        ValueError: on empty or mismatched inputs or a NaN/inf.
    """
    s, r = _inputs(scores, residuals)
    order = np.argsort(s)
    aurc, augrc = _areas(_group_ends(s[order]), np.cumsum(r[order]))
    return {"AURC": aurc, "AUGRC": augrc}


def _ranks_and_spread(sorted_values: np.ndarray) -> tuple[np.ndarray | None, float]:
    """1-based average ranks of an ascending array (None: no ties, the ranks are 1..n) and the
    sum over values of (rank - mean rank)^2 = (n^3 - n - sum over tie groups of (t^3 - t)) / 12."""
    n = sorted_values.size
    ends = _group_ends(sorted_values)
    if ends is None:
        return None, (float(n) ** 3 - n) / 12.0
    starts = np.concatenate([[0], ends[:-1]])
    t = (ends - starts).astype(np.float64)
    spread = (float(n) ** 3 - n - float(np.sum(t**3 - t))) / 12.0
    return np.repeat((starts + ends + 1) / 2.0, ends - starts), spread


def _spearman_sorted(s_sorted: np.ndarray, r: np.ndarray, order: np.ndarray) -> float:
    """Spearman of the scores (sorted, with their argsort ``order``) and the residuals ``r``.

    Pearson of the average ranks, summed in the residuals' order: each image's score rank is
    read through its position in the score order (one scatter, one gather)."""
    n = s_sorted.size
    rank_s, spread_s = _ranks_and_spread(s_sorted)
    r_order = np.argsort(r)
    rank_r, spread_r = _ranks_and_spread(r[r_order])
    if spread_s <= 0 or spread_r <= 0:
        return float("nan")  # a constant score or residual: no ranking to correlate
    pos = np.empty(n, dtype=np.int64)
    pos[order] = np.arange(n)  # each image's place in the score order
    at = pos[r_order]  # ... visited in the residuals' order
    s_rank = at + 1.0 if rank_s is None else rank_s[at]
    mid = 0.5 * (n + 1)
    if rank_r is None:
        dot = float(s_rank @ np.arange(1.0, n + 1.0))
    else:
        dot = float(s_rank @ rank_r)
    cov = dot - n * mid * mid  # sum of (rank_s - mid)(rank_r - mid): both ranks sum to n * mid
    return cov / float(np.sqrt(spread_s * spread_r))


def spearman(scores, residuals) -> float:
    """Spearman's rank correlation of ``scores`` and ``residuals`` (average ranks for ties).

    The Pearson correlation of the two rank vectors, as ``scipy.stats.spearmanr``; NaN where
    either input is constant (no order to correlate). Raises ValueError like :func:`risk_coverage`.
    """
    s, r = _inputs(scores, residuals)
    order = np.argsort(s)
    return _spearman_sorted(s[order], r, order)


def risk_metrics(scores, residuals) -> dict[str, float]:
    """{"AURC", "AUGRC", "spearman"} of ``scores`` against ``residuals``, sharing the one sort of the scores."""
    s, r = _inputs(scores, residuals)
    order = np.argsort(s)
    s_sorted = s[order]
    aurc, augrc = _areas(_group_ends(s_sorted), np.cumsum(r[order]))
    return {"AURC": aurc, "AUGRC": augrc, "spearman": _spearman_sorted(s_sorted, r, order)}
