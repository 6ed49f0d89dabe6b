"""Bootstrap resamples of the five OOD metrics, batched over replicates.

Resampling ID and OOD scores independently with replacement changes only how many times each
original sample is counted, never which distinct score values exist. So the merged scores are
sorted once into tie groups, each replicate becomes a row of per-group counts, and every metric
is evaluated for all replicates at once with the same formulas as
:func:`dsdtool.metrics.ood_metrics` (a group drawn zero times adds a duplicate point to every
curve, which changes no metric; the tests check replicate-by-replicate equality with
``ood_metrics`` in every convention).
"""

from __future__ import annotations

import numpy as np

from dsdtool.metrics.ood import CONVENTIONS, OOD_KEYS, tpr_count

# Elements of one (replicates, groups) array per batch: small enough to stay in cache (the
# metric formulas make a dozen temporaries), which measured ~3x faster than large batches.
_BATCH_ELEMENTS = 50_000


def _finite_1d(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).ravel()
    if a.size == 0:
        raise ValueError(f"{name} is empty: at least one value is needed")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} holds NaN/inf values; remove or fix them before bootstrapping")
    return a


def group_counts(indices: np.ndarray, group_of: np.ndarray, n_groups: int) -> np.ndarray:
    """(b, n_groups) counts per tie group of the resamples ``indices`` (b, n) of samples."""
    b = indices.shape[0]
    draws = group_of[indices] + (np.arange(b, dtype=np.int64) * n_groups)[:, None]
    return np.bincount(draws.ravel(), minlength=b * n_groups).reshape(b, n_groups)


def _ap(tp_in: np.ndarray, precision: np.ndarray, n_pos: int) -> np.ndarray:
    """Step-wise average precision per row (recall steps tp_in / n_pos)."""
    return np.sum(tp_in / n_pos * precision, axis=1)


def _precision(tp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    # A group drawn zero times before any drawn one has tp = fp = 0: give it precision 1 so
    # it duplicates the (recall 0, precision 1) end point instead of adding a (0, 0) point.
    tot = tp + fp
    return np.where(tot == 0, 1.0, tp / np.maximum(tot, 1))


def _trapezoid(tp: np.ndarray, fp: np.ndarray, n_pos: int) -> np.ndarray:
    """Trapezoid area under the PR curve with the (0, 1) end point, per row."""
    b = tp.shape[0]
    r = np.concatenate([np.zeros((b, 1)), tp / n_pos], axis=1)
    p = np.concatenate([np.ones((b, 1)), _precision(tp, fp)], axis=1)
    return np.trapezoid(p, r, axis=1)


def metrics_from_counts(id_in: np.ndarray, ood_in: np.ndarray, convention: str) -> np.ndarray:
    """(b, 5) metrics in OOD_KEYS order from (b, G) per-group counts (ascending scores)."""
    n_id = int(id_in[0].sum())
    n_ood = int(ood_in[0].sum())
    id_le = np.cumsum(id_in, axis=1)
    ood_le = np.cumsum(ood_in, axis=1)
    id_below = id_le - id_in
    id_ge = n_id - id_below
    ood_ge = n_ood - (ood_le - ood_in)
    auroc = np.sum(ood_in * (id_below + 0.5 * id_in), axis=1) / (n_id * n_ood)
    rows = np.arange(id_in.shape[0])
    if convention == "dsdtool":
        k = tpr_count(n_id)  # ceil(0.95 n_id), as ood_metrics
        g = np.sum(id_le < k, axis=1)
        fpr95 = ood_le[rows, g] / n_ood
        derr = np.minimum(0.5, np.min(0.5 * (1.0 - id_le / n_id) + 0.5 * ood_le / n_ood, axis=1))
        # Groups drawn zero times have no recall step, so their precision needs no care here.
        auin = _ap(id_in, id_le / np.maximum(id_le + ood_le, 1), n_id)
        auout = _ap(ood_in, ood_ge / np.maximum(ood_ge + id_ge, 1), n_ood)
    else:
        k = -((-95 * n_ood) // 100)
        ood_desc = ood_ge[:, ::-1]
        g = np.sum(ood_desc < k, axis=1)
        fpr95 = id_ge[:, ::-1][rows, g] / n_id
        derr = np.minimum(0.5, np.min(0.5 * (1.0 - ood_ge / n_ood) + 0.5 * id_ge / n_id, axis=1))
        auin = _trapezoid(id_le, ood_le, n_id)
        auout = _trapezoid(ood_desc, id_ge[:, ::-1], n_ood)
    return np.stack([fpr95, derr, auroc, auin, auout], axis=1)


def bootstrap_ood_metrics(id_scores, ood_scores, *, n_boot: int, seed: int,
                          convention: str = "dsdtool") -> np.ndarray:
    """The five OOD metrics on ``n_boot`` bootstrap resamples (ID and OOD resampled apart).

    Args:
        id_scores: (n_id,) scores of ID samples (higher = more OOD).
        ood_scores: (n_ood,) scores of OOD samples.
        n_boot: number of replicates (>= 1).
        seed: seed of the numpy Generator that draws the resamples.
        convention: as :func:`dsdtool.metrics.ood_metrics`.

    Returns:
        (n_boot, 5) float64, columns in ``OOD_KEYS`` order (fractions 0..1).
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"unknown convention {convention!r}; choose one of {', '.join(CONVENTIONS)}")
    if int(n_boot) < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    s_id = _finite_1d(id_scores, "id_scores")
    s_ood = _finite_1d(ood_scores, "ood_scores")
    _, inverse = np.unique(np.concatenate([s_id, s_ood]), return_inverse=True)
    inverse = inverse.astype(np.int64)
    n_groups = int(inverse.max()) + 1
    g_id, g_ood = inverse[: s_id.size], inverse[s_id.size :]
    rng = np.random.default_rng(seed)
    per_batch = max(1, _BATCH_ELEMENTS // max(n_groups, s_id.size, s_ood.size))
    out = np.empty((int(n_boot), len(OOD_KEYS)))
    for start in range(0, int(n_boot), per_batch):
        b = min(per_batch, int(n_boot) - start)
        id_in = group_counts(rng.integers(0, g_id.size, size=(b, g_id.size)), g_id, n_groups)
        ood_in = group_counts(rng.integers(0, g_ood.size, size=(b, g_ood.size)), g_ood, n_groups)
        out[start : start + b] = metrics_from_counts(id_in, ood_in, convention)
    return out

