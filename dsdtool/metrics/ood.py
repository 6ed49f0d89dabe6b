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
All five come from one sort of the merged scores. Values are fractions in [0, 1].
"""

from __future__ import annotations

import numpy as np

from dsdtool.metrics._checks import as_finite_1d

CONVENTIONS = ("dsdtool", "pytorch-ood", "openood")
OOD_KEYS = ("FPR95", "DERR", "AUROC", "AUIN", "AUOUT")
TPR_LEVEL = 0.95


def _groups(id_scores: np.ndarray, ood_scores: np.ndarray):
    """Tie groups of the merged scores in ascending order.

    Returns (values, n_id_in_group, n_ood_in_group) for each distinct score value.
    """
    scores = np.concatenate([id_scores, ood_scores])
    is_ood = np.zeros(scores.size, dtype=np.int64)
    is_ood[id_scores.size :] = 1
    order = np.argsort(scores, kind="stable")
    s = scores[order]
    o = is_ood[order]
    # Last index of each tie group.
    ends = np.flatnonzero(np.diff(s) != 0)
    ends = np.append(ends, s.size - 1)
    cum_ood = np.cumsum(o)[ends]
    cum_all = ends + 1
    ood_in = np.diff(np.concatenate([[0], cum_ood]))
    id_in = np.diff(np.concatenate([[0], cum_all - cum_ood]))
    return s[ends], id_in, ood_in


def _average_precision(tp: np.ndarray, fp: np.ndarray, n_pos: int) -> float:
    """Step-wise AP (scikit-learn's definition) from cumulative counts at each threshold."""
    precision = tp / np.maximum(tp + fp, 1)
    recall = tp / n_pos
    d_recall = np.diff(np.concatenate([[0.0], recall]))
    return float(np.sum(d_recall * precision))


def _trapezoid_pr(tp: np.ndarray, fp: np.ndarray, n_pos: int) -> float:
    """Trapezoid area under the PR curve with the (0, 1) end point (sklearn.metrics.auc)."""
    precision = tp / np.maximum(tp + fp, 1)
    recall = tp / n_pos
    r = np.concatenate([[0.0], recall])
    p = np.concatenate([[1.0], precision])
    return float(np.trapezoid(p, r)) if hasattr(np, "trapezoid") else float(np.trapz(p, r))


def ood_metrics(id_scores, ood_scores, *, convention: str = "dsdtool") -> dict[str, float]:
    """The five OOD metrics for ID and OOD scores (higher = more OOD).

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

    _, id_in, ood_in = _groups(s_id, s_ood)
    # Cumulative counts of samples with score <= value (ascending groups).
    id_le = np.cumsum(id_in)
    ood_le = np.cumsum(ood_in)
    # Counts with score >= value: everything minus what lies strictly below.
    id_ge = n_id - (id_le - id_in)
    ood_ge = n_ood - (ood_le - ood_in)

    # AUROC = P(s_ood > s_id) + 0.5 P(tie), from the groups.
    id_below = id_le - id_in
    auroc = float(np.sum(ood_in * (id_below + 0.5 * id_in)) / (n_id * n_ood))

    if convention == "dsdtool":
        # ID positive, accepted when score <= threshold (confidence >= -threshold).
        k = int(-((-95 * n_id) // 100))  # ceil(0.95 n_id) in integers, no float drift
        # Largest threshold with TPR >= 0.95: the smallest group value whose id_le >= k.
        g = int(np.searchsorted(id_le, k, side="left"))
        fpr95 = float(ood_le[g] / n_ood)
        tpr = id_le / n_id
        fpr = ood_le / n_ood
        derr = float(min(0.5, np.min(0.5 * (1.0 - tpr) + 0.5 * fpr)))
        auin = _average_precision(id_le, ood_le, n_id)
        # OOD positive, flagged when score >= threshold: groups in descending order.
        auout = _average_precision(ood_ge[::-1], id_ge[::-1], n_ood)
    else:
        # OOD positive, flagged when score >= threshold.
        k = int(-((-95 * n_ood) // 100))
        tpr_ood_desc = ood_ge[::-1]  # non-decreasing as the threshold falls
        g = int(np.searchsorted(tpr_ood_desc, k, side="left"))
        fpr95 = float(id_ge[::-1][g] / n_id)
        derr = float(min(0.5, np.min(0.5 * (1.0 - ood_ge / n_ood) + 0.5 * id_ge / n_id)))
        auin = _trapezoid_pr(id_le, ood_le, n_id)
        auout = _trapezoid_pr(ood_ge[::-1], id_ge[::-1], n_ood)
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
