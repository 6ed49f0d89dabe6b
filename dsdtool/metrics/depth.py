"""Monocular depth metrics as Monodepth2 computes them (evaluate_depth.py).

Per image: valid = min_depth < gt < max_depth (and inside the optional crop); the prediction
is multiplied by ``scale_factor`` (5.4 for Monodepth2 stereo models), then median-scaled per
image if asked (ratio = median(gt) / median(pred) over the valid pixels), then clamped to
[min_depth, max_depth]. A dataset figure is the mean of the per-image values
(:class:`DepthAccumulator`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dsdtool.metrics._checks import as_finite_map, same_shape

DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
MIN_DEPTH_M = 1e-3  # Monodepth2 evaluate_depth.py MIN_DEPTH
MAX_DEPTH_M = 80.0  # Monodepth2 / Eigen KITTI evaluation cap (MAX_DEPTH)
STEREO_SCALE_FACTOR = 5.4  # Monodepth2: nominal training baseline 0.1 vs the 0.54 m KITTI rig

# Crop windows as fractions (top, bottom, left, right) of the ground-truth size.
CROPS = {
    # Garg et al. 2016, used by Monodepth2 for the Eigen split.
    "garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
    # Eigen et al. 2014, as in Monodepth's evaluation_utils.
    "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
}


def crop_mask(shape: tuple[int, int], crop: str | None) -> np.ndarray:
    """Boolean (H, W) mask of a named crop (``None`` = everything)."""
    h, w = shape
    m = np.zeros((h, w), dtype=bool)
    if crop is None:
        m[:] = True
        return m
    if crop not in CROPS:
        raise ValueError(f"unknown crop {crop!r}; choose one of {', '.join(CROPS)} or None")
    t, b, left, r = CROPS[crop]
    m[int(t * h) : int(b * h), int(left * w) : int(r * w)] = True
    return m


def depth_errors(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """The seven Monodepth2 errors on already-masked 1-D arrays of depths in metres."""
    thresh = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff**2 / gt)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
    }


def prepare_depth(
    gt,
    pred,
    *,
    min_depth: float = MIN_DEPTH_M,
    max_depth: float = MAX_DEPTH_M,
    crop: str | None = None,
    median_scaling: bool = False,
    scale_factor: float = 1.0,
    valid=None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Mask, scale and clamp one image as Monodepth2 does.

    Returns the valid gt and pred values (1-D, metres) and the scale applied to the prediction
    (``scale_factor`` times the median ratio when ``median_scaling``).
    """
    g = as_finite_map(gt, "gt")
    p = as_finite_map(pred, "pred")
    if g.ndim != 2:
        raise ValueError(f"gt must be (H, W), got shape {g.shape}")
    same_shape(g, p, "gt", "pred")
    if not (0 <= min_depth < max_depth):
        raise ValueError(f"need 0 <= min_depth < max_depth, got {min_depth}, {max_depth}")
    if not np.isfinite(scale_factor) or scale_factor <= 0:
        raise ValueError(f"scale_factor must be a positive number, got {scale_factor}")
    mask = (g > min_depth) & (g < max_depth) & crop_mask(g.shape, crop)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        same_shape(g, v, "gt", "valid")
        mask &= v
    if not mask.any():
        raise ValueError(
            f"no valid ground-truth pixel (min_depth={min_depth}, max_depth={max_depth}, "
            f"crop={crop}); check the depth units and range"
        )
    g, p = g[mask], p[mask] * scale_factor
    scale = float(scale_factor)
    if median_scaling:
        med_p = float(np.median(p))
        if med_p <= 0:
            raise ValueError("median of the prediction is <= 0 on the valid pixels; cannot median-scale")
        ratio = float(np.median(g)) / med_p
        p = p * ratio
        scale *= ratio
    p = np.clip(p, min_depth if min_depth > 0 else 1e-3, max_depth)
    return g, p, scale


def depth_metrics(
    gt,
    pred,
    *,
    min_depth: float = MIN_DEPTH_M,
    max_depth: float = MAX_DEPTH_M,
    crop: str | None = None,
    median_scaling: bool = False,
    scale_factor: float = 1.0,
    valid=None,
) -> dict[str, float]:
    """Depth metrics of one image.

    Args:
        gt: (H, W) ground-truth depth in metres, 0 (or anything outside the range) = invalid.
        pred: (H, W) predicted depth in metres, same size as ``gt``.
        min_depth, max_depth: valid ground-truth range (exclusive) and the prediction clamp.
        crop: None, ``"garg"`` or ``"eigen"``.
        median_scaling: per-image median ratio scaling (monocular models).
        scale_factor: fixed factor applied first (5.4 for Monodepth2 stereo models).
        valid: optional extra (H, W) boolean mask.

    Returns:
        dict with keys abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3 (a* as fractions).
    """
    g, p, _ = prepare_depth(
        gt, pred, min_depth=min_depth, max_depth=max_depth, crop=crop,
        median_scaling=median_scaling, scale_factor=scale_factor, valid=valid,
    )
    return depth_errors(g, p)


@dataclass
class DepthAccumulator:
    """Per-image mean of depth metrics over a dataset, fed one image at a time.

    ``update`` takes the same arguments as :func:`depth_metrics`; ``compute`` returns the
    per-image mean; ``ratios`` keeps each image's applied scale (Monodepth2 prints their
    median and std).
    """

    options: dict = field(default_factory=dict)
    rows: list = field(default_factory=list)
    ratios: list = field(default_factory=list)

    def update(self, gt, pred, **overrides) -> dict[str, float]:
        opts = {**self.options, **overrides}
        g, p, scale = prepare_depth(gt, pred, **opts)
        m = depth_errors(g, p)
        self.rows.append(m)
        self.ratios.append(scale)
        return m

    def compute(self) -> dict[str, float]:
        return mean_of_images(self.rows)


def mean_of_images(rows: list[dict[str, float]]) -> dict[str, float]:
    """Per-image mean of a list of metric dicts (all with the same keys)."""
    if not rows:
        raise ValueError("no image was evaluated: the list of per-image metrics is empty")
    keys = list(rows[0])
    return {k: float(np.mean([r[k] for r in rows])) for k in keys}
