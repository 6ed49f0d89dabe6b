"""OOD-detection metrics from per-sample scores (higher score = more OOD).

Three conventions, documented in docs/metrics.md:

``"dsdtool"`` (default; ODIN / Mahalanobis code, as seed 000 reports):
    ID is the positive class for FPR95, DERR and AUIN, with confidence = -score; OOD is the
    positive class for AUOUT. A sample whose confidence equals the threshold is accepted.
    FPR95 = the FPR (fraction of OOD accepted) at the largest threshold whose TPR (fraction of
    ID accepted) is >= 0.95, with no interpolation. DERR = min over all thresholds of
    0.5 (1 - TPR) + 0.5 FPR. AUIN / AUOUT = average precision (step-wise, as scikit-learn).

``"pytorch-ood"`` / ``"openood"`` (pytorch-ood >= v0.2.0, OpenOOD main after 2023-12):
    OOD is the positive class for FPR95: the fraction of ID flagged as OOD at the first ROC
    point where 95 % of OOD is flagged (a sample with score == threshold is flagged). AUIN and
    AUOUT are trapezoid areas under the PR curve (with the (recall 0, precision 1) end point).
    DERR (not in those libraries) is min 0.5 (1 - TPR_ood) + 0.5 FPR_id over thresholds.

AUROC is the same in all conventions: P(s_ood > s_id) + 0.5 P(s_ood == s_id).
All five come from one sort of the scores (each class sorted, then a linear merge) and
integer counts at each sample's tie group. Values are fractions in [0, 1].
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from dsdtool.metrics._checks import as_finite_1d

CONVENTIONS = ("dsdtool", "pytorch-ood", "openood")
OOD_KEYS = ("FPR95", "DERR", "AUROC", "AUIN", "AUOUT")
TPR_LEVEL = 0.95


class _ClassCounts(NamedTuple):
    """Cumulative counts at the cuts that matter for one class, in ascending score order.

    Entry i is a tie group: ``lt_*`` / ``le_*`` count the ID / OOD samples scoring strictly
    below / at or below its value; ``weight`` is how many samples of this class it holds.
    Without ties each entry is one sample of the class and ``weight`` is None (one each).
    """

    lt_id: np.ndarray
    le_id: np.ndarray
    lt_ood: np.ndarray
    le_ood: np.ndarray
    weight: np.ndarray | None

    def mean(self, values: np.ndarray, n: int) -> float:
        """Mean over the class's n samples of a per-entry value."""
        if self.weight is None:
            return float(np.mean(values))
        return float(np.dot(self.weight, values) / n)

    def total(self, values: np.ndarray) -> int:
        """Sum over the class's samples of an integer per-entry value."""
        if self.weight is None:
            return int(values.sum())
        return int(np.dot(self.weight, values))


def _class_counts(s_id: np.ndarray, s_ood: np.ndarray) -> tuple[_ClassCounts, _ClassCounts]:
    """Cumulative counts at the ID and at the OOD samples' tie groups (ascending).

    Each class is sorted once (together the cost of one sort of the merged scores); the stable
    argsort of the two sorted runs is then a linear merge (timsort finds the two runs). Every
    metric is a (weighted) sum or a minimum over one class of these counts.
    """
    n_id, n_ood = s_id.size, s_ood.size
    merged = np.concatenate([s_id, s_ood])
    sorted_id, sorted_ood = merged[:n_id], merged[n_id:]
    sorted_id.sort()
    sorted_ood.sort()
    order = np.argsort(merged, kind="stable")
    is_ood = order >= n_id
    # (Rank arrays share one buffer: ranks[:-1] counts below, ranks[1:] at or below.)
    rank_id = np.arange(n_id + 1, dtype=np.int64)
    rank_ood = np.arange(n_ood + 1, dtype=np.int64)
    # OOD samples merged before each ID sample (before = lower, or equal: the merge is stable).
    ood_before_id = np.flatnonzero(~is_ood)
    ood_before_id -= rank_id[:-1]
    # Ties: within a class, or an ID sample equal to the first OOD sample merged after it.
    m = int(np.searchsorted(ood_before_id, n_ood))
    tied = (
        bool(np.any(sorted_id[1:] == sorted_id[:-1]))
        or bool(np.any(sorted_ood[1:] == sorted_ood[:-1]))
        or bool(np.any(sorted_ood[ood_before_id[:m]] == sorted_id[:m]))
    )
    if not tied:
        # No ties: a sample's counts follow from its rank in its class and in the merge.
        id_before_ood = np.flatnonzero(is_ood)
        id_before_ood -= rank_ood[:-1]
        return (
            _ClassCounts(rank_id[:-1], rank_id[1:], ood_before_id, ood_before_id, None),
            _ClassCounts(id_before_ood, id_before_ood, rank_ood[:-1], rank_ood[1:], None),
        )
    s = merged[order]
    # Ties: one entry per tie group, shared by both classes, weighted by the class's count in it
    # (a group without samples of a class has weight 0 there and never wins a minimum that
    # matters, see ood_metrics).
    starts = np.flatnonzero(s[1:] != s[:-1]) + 1
    stops = np.append(starts, s.size)
    starts = np.concatenate([[0], starts])
    cum_ood = np.zeros(s.size + 1, dtype=np.int64)
    np.cumsum(is_ood.astype(np.int64), out=cum_ood[1:])
    lt_ood, le_ood = cum_ood[starts], cum_ood[stops]
    lt_id, le_id = starts - lt_ood, stops - le_ood
    return (
        _ClassCounts(lt_id, le_id, lt_ood, le_ood, le_id - lt_id),
        _ClassCounts(lt_id, le_id, lt_ood, le_ood, le_ood - lt_ood),
    )


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num / den as float64, with 1.0 where den is 0 (the (recall 0, precision 1) PR end point)."""
    out = np.ones(num.shape, dtype=np.float64)
    np.divide(num, den, out=out, where=den > 0)
    return out


def ood_metrics(id_scores, ood_scores, *, convention: str = "dsdtool") -> dict[str, float]:
    """The five OOD metrics for ID and OOD scores (higher = more OOD), pooled over samples.

    Args:
        id_scores: (n_id,) scores of in-distribution samples.
        ood_scores: (n_ood,) scores of shifted samples.
        convention: ``"dsdtool"`` (default), ``"pytorch-ood"`` or ``"openood"``.

    Returns:
        dict with keys FPR95, DERR, AUROC, AUIN, AUOUT (fractions 0..1).

    Raises:
        ValueError: on an unknown convention, an empty class, or a NaN/inf score.
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"unknown convention {convention!r}; choose one of {', '.join(CONVENTIONS)}")
    s_id = as_finite_1d(id_scores, "id_scores")
    s_ood = as_finite_1d(ood_scores, "ood_scores")
    n_id, n_ood = s_id.size, s_ood.size
    n = n_id + n_ood
    cid, cood = _class_counts(s_id, s_ood)

    # AUROC = P(s_ood > s_id) + 0.5 P(tie): per OOD sample (ID below + ID at or below) / 2,
    # summed in integers and divided once.
    auroc = (cood.total(cood.lt_id) + cood.total(cood.le_id)) / (2 * n_id * n_ood)
    # DERR: 0.5 (1 - TPR) + 0.5 FPR at the cut after a tie group, ID accepted at or below it, is
    # (n_id n_ood + n_id ood_le - n_ood id_le) / (2 n_id n_ood); its minimum lies at a group that
    # holds an ID sample (an OOD-only group only raises it) or at "accept nothing" (0.5), so the
    # ID entries (all groups, with ties) suffice.
    # Flagging score >= t as OOD (the other conventions) gives the same set of cuts.
    gap = int(np.min(n_id * cid.le_ood - n_ood * cid.le_id))
    derr = (n_id * n_ood + min(0, gap)) / (2 * n_id * n_ood)

    if convention == "dsdtool":
        # ID positive, accepted when score <= threshold. The largest threshold with TPR >= 0.95
        # is the group of the k-th smallest ID score, k = ceil(0.95 n_id) in integers.
        k = int(-((-95 * n_id) // 100))
        g = int(np.searchsorted(cid.le_id, k, side="left"))
        fpr95 = int(cid.le_ood[g]) / n_ood
        # Average precision (step-wise, scikit-learn): mean over the positives of the precision
        # at the cut through their tie group.
        auin = cid.mean(cid.le_id / (cid.le_id + cid.le_ood), n_id)
        # OOD positive, flagged when score >= threshold (cuts from the top).
        auout = cood.mean((n_ood - cood.lt_ood) / (n - cood.lt_id - cood.lt_ood), n_ood)
    else:
        # OOD positive, flagged when score >= threshold: the first ROC point with 95 % of OOD
        # flagged is the group of the k-th largest OOD score (ascending index n_ood - k).
        k = int(-((-95 * n_ood) // 100))
        g = int(np.searchsorted(cood.le_ood, n_ood - k, side="right"))
        fpr95 = (n_id - int(cood.lt_id[g])) / n_id
        # Trapezoid area under the PR curve with the (0, 1) end point: each positive's recall
        # step times the mean of the precisions at the cut through its group and the cut before.
        p_in = cid.le_id / (cid.le_id + cid.le_ood)
        p_in_prev = _ratio(cid.lt_id, cid.lt_id + cid.lt_ood)
        auin = cid.mean(0.5 * (p_in + p_in_prev), n_id)
        p_out = (n_ood - cood.lt_ood) / (n - cood.lt_id - cood.lt_ood)
        p_out_prev = _ratio(n_ood - cood.le_ood, n - cood.le_id - cood.le_ood)
        auout = cood.mean(0.5 * (p_out + p_out_prev), n_ood)
    return {"FPR95": fpr95, "DERR": derr, "AUROC": auroc, "AUIN": auin, "AUOUT": auout}


def threshold_at_tpr(id_scores, tpr: float = TPR_LEVEL) -> float:
    """The score threshold that keeps ``tpr`` of the ID samples (score <= threshold = ID).

    The threshold is the smallest ID score with at least ceil(tpr * n) ID scores at or below
    it, matching the FPR95 rule of the default convention. Pick it on an ID validation split.
    """
    s = np.sort(as_finite_1d(id_scores, "id_scores"))
    if not 0.0 < tpr <= 1.0:
        raise ValueError(f"tpr must be in (0, 1], got {tpr}")
    k = int(np.ceil(round(tpr * s.size, 9)))
    return float(s[max(k, 1) - 1])
