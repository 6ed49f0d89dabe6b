"""Sparsification curves, AUSE and AURG of a per-pixel uncertainty map (one image).

Definitions as in the evaluation code of Poggi et al., "On the uncertainty of self-supervised
monocular depth estimation", CVPR 2020 (mattpoggi/mono-uncertainty, ``evaluate.py``:
``compute_aucs`` and ``compute_eigen_errors_v2``; read, not copied):

- Over the valid pixels, for t = 0 .. intervals-1, remove the pixels whose uncertainty lies
  above the (100 t / intervals)-th percentile of the negated uncertainty (numpy's linear
  interpolation; a pixel equal to the threshold is kept, so a tie group is kept or removed
  whole) and compute the metric on what remains. The curve is closed with 0 at fraction 1.
- ``oracle``: the same with the pixels ranked by their true error for that metric
  (|g - p| / g for abs_rel, (g - p)^2 for rmse, max(g/p, p/g) for a1).
- ``random``: flat at the metric of the whole image (the expected curve of a random order).
- AUSE = area(model) - area(oracle); AURG = area(random) - area(model); trapezoid areas over
  the removed fraction in [0, 1].
- ``a1`` here is the outlier fraction: mean(max(g/p, p/g) >= 1.25), i.e. 1 - a1.

Per image; the reference averages AUSE and AURG over the images of a split.

Speed: one argsort of the uncertainty (and one sort of each oracle's errors) per image; the
percentile thresholds are located in the sorted values with ``searchsorted`` and the metric of
every kept set is read off cumulative sums taken in that order, instead of one masked pass per
threshold. Keeping ``key >= t`` is exactly keeping the sorted values from the first index with
value >= t, so the reference's tie semantics carry over unchanged.
"""

from __future__ import annotations

import numbers

import numpy as np

from dsdtool.metrics._checks import as_finite_map, same_shape

SPARSIFICATION_METRICS = ("abs_rel", "rmse", "a1")
A1_OUTLIER_RATIO = 1.25  # a pixel is an outlier when max(g/p, p/g) >= 1.25 (the a1 threshold)


def _pixel_terms(gt: np.ndarray, pred: np.ndarray, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """(error, term) per pixel: the oracle's ranking error and what the metric averages."""
    if metric == "abs_rel":
        err = np.abs(gt - pred) / gt
        return err, err
    if metric == "rmse":
        err = (gt - pred) ** 2
        return err, err
    ratio = np.maximum(gt / pred, pred / gt)
    return ratio, (ratio >= A1_OUTLIER_RATIO).astype(np.float64)


def _kept_counts(ranked: np.ndarray, quants: np.ndarray) -> np.ndarray:
    """How many pixels each percentile threshold keeps, ``ranked`` = the sorted keys.

    The reference keeps ``key >= np.percentile(key, q)``; in sorted order that is the tail from
    the first index whose value is >= the threshold.
    """
    thresholds = np.percentile(ranked, quants)  # the same values as on the unsorted keys
    return ranked.size - np.searchsorted(ranked, thresholds, side="left")


def _curve(ranked_terms: np.ndarray, kept: np.ndarray, root: bool) -> np.ndarray:
    """Metric of each kept tail (the ``kept`` last of the ranked terms), closed with 0.

    The metric is the mean of the kept terms, or its square root (``root``, for rmse).
    """
    # tail[i] = sum of the i + 1 last terms, accumulated from the end (no cancellation).
    tail = np.cumsum(ranked_terms[::-1])
    curve = np.zeros(kept.size + 1, dtype=np.float64)
    mean = tail[kept - 1] / kept
    curve[:-1] = np.sqrt(mean) if root else mean
    return curve


def _area(y: np.ndarray, x: np.ndarray) -> float:
    """Trapezoid area of y over x (numpy's trapz formula)."""
    return float(np.sum(np.diff(x) * (y[1:] + y[:-1]) / 2.0))


def _check_options(metrics, intervals) -> tuple[str, ...]:
    names = (metrics,) if isinstance(metrics, str) else tuple(metrics)
    if not names:
        raise ValueError(f"metrics is empty; choose from {', '.join(SPARSIFICATION_METRICS)}")
    unknown = [m for m in names if m not in SPARSIFICATION_METRICS]
    if unknown:
        raise ValueError(
            f"unknown sparsification metric(s) {unknown}; choose from {', '.join(SPARSIFICATION_METRICS)}"
        )
    if len(set(names)) != len(names):
        raise ValueError(f"metrics lists a name twice: {list(names)}")
    if isinstance(intervals, bool) or not isinstance(intervals, numbers.Integral) or intervals < 1:
        raise ValueError(f"intervals must be a positive integer, got {intervals!r}")
    return names


def _valid_values(gt, pred, uncert, valid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The valid pixels of gt, pred and uncert as flat float64 arrays (ValueError on bad input)."""
    g = as_finite_map(gt, "gt")
    p = as_finite_map(pred, "pred")
    u = as_finite_map(uncert, "uncert")
    if g.ndim not in (1, 2):
        raise ValueError(f"gt must be (H, W) or flat, got shape {g.shape}")
    same_shape(g, p, "gt", "pred")
    same_shape(g, u, "gt", "uncert")
    if valid is None:
        mask = g > 0
    else:
        mask = np.asarray(valid, dtype=bool)
        same_shape(g, mask, "gt", "valid")
    if not mask.any():
        raise ValueError("no valid pixel (gt > 0 and the valid mask); check the ground truth and mask")
    g, p, u = g[mask], p[mask], u[mask]
    if np.any(g <= 0) or np.any(p <= 0):
        raise ValueError(
            "gt and pred must be > 0 on every valid pixel (abs_rel and a1 divide by them); "
            "clamp the prediction to [min_depth, max_depth] and drop gt <= 0 from the mask"
        )
    return g, p, u


def sparsification(
    gt,
    pred,
    uncert,
    *,
    valid=None,
    metrics=SPARSIFICATION_METRICS,
    intervals: int = 50,
) -> dict[str, dict]:
    """Sparsification curves, AUSE and AURG of one image's uncertainty map (Poggi et al. 2020).

    Args:
        gt: (H, W) or flat ground-truth depth in metres (0 = no ground truth).
        pred: predicted depth in metres, same shape (already scaled and clamped).
        uncert: per-pixel uncertainty, same shape; higher = less trusted, removed first.
        valid: optional boolean mask of the pixels to use, same shape (default gt > 0);
            gt and pred must be > 0 on it.
        metrics: any of ``"abs_rel"``, ``"rmse"``, ``"a1"`` (a1 = outlier fraction 1 - a1).
        intervals: number of equal removal steps (50 in the reference).

    Returns:
        Per image, one entry per metric: ``{metric: {"AUSE": float, "AURG": float,
        "fraction_removed": (intervals+1,), "model": (intervals+1,), "oracle": (intervals+1,),
        "random": (intervals+1,)}}``; curves are float64 arrays in the metric's units
        (metres for rmse, fractions otherwise), ``fraction_removed`` = 0, 1/intervals, ..., 1.
        Average AUSE / AURG over images for a split figure, as the reference does.

    Raises:
        ValueError: on NaN/inf, shape mismatch, no valid pixel, gt or pred <= 0 on a valid
            pixel, an unknown metric, or intervals < 1.
    """
    names = _check_options(metrics, intervals)
    g, p, u = _valid_values(gt, pred, uncert, valid)

    # The reference's steps and plot abscissae, written as it computes them.
    quants = np.array([100.0 / intervals * t for t in range(intervals)])
    x = np.array([1.0 / intervals * t for t in range(intervals + 1)])

    # Model: one sort of the negated uncertainty (kept = key >= threshold, most uncertain first out).
    key = -u
    order = np.argsort(key)
    kept = _kept_counts(key[order], quants)

    out: dict[str, dict] = {}
    for m in names:
        err, term = _pixel_terms(g, p, m)
        root = m == "rmse"
        model = _curve(term[order], kept, root)
        # Oracle: rank by the true error; its terms are a function of the sorted error itself.
        ranked_err = np.sort(-err)
        oracle_err = -ranked_err
        oracle_terms = oracle_err if m != "a1" else (oracle_err >= A1_OUTLIER_RATIO).astype(np.float64)
        oracle = _curve(oracle_terms, _kept_counts(ranked_err, quants), root)
        full = float(model[0])  # quants[0] = 0 keeps every pixel
        random = np.full(intervals + 1, full)
        area_model = _area(model, x)
        out[m] = {
            "AUSE": area_model - _area(oracle, x),
            "AURG": full - area_model,  # area of the flat random curve over [0, 1]
            "fraction_removed": x.copy(),
            "model": model,
            "oracle": oracle,
            "random": random,
        }
    return out
