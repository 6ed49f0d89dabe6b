"""Stereo disparity metrics (KITTI 2015 definitions).

At a valid pixel, e = |d - d*|. EPE = mean e. D1 = fraction with e > 3 px **and**
e > 0.05 d* (both strict, as the KITTI devkit). ThresK = fraction with e > K px.
Valid = gt > 0 unless ``valid`` is given (optionally also gt < max_disp, as GwcNet and
MobileStereoNet evaluate). D1_bg / D1_fg split the valid pixels by ``fg_mask`` (KITTI obj_map > 0).

:func:`stereo_metrics` is one image. :class:`StereoAccumulator` aggregates a dataset both ways:
``per_image_mean`` (GwcNet / MobileStereoNet) and ``pooled`` (KITTI devkit: error and pixel
counts summed over the dataset before dividing).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dsdtool.metrics._checks import as_finite_map, same_shape
from dsdtool.metrics.depth import mean_of_images

STEREO_KEYS = ("EPE", "D1", "Thres1", "Thres2", "Thres3")
D1_ABS_PX = 3.0
D1_REL = 0.05


def stereo_counts(gt_disp, pred_disp, *, valid=None, fg_mask=None, max_disp=None) -> dict[str, float]:
    """Sums behind the stereo metrics of one image: error sum, outlier counts, pixel counts."""
    g = as_finite_map(gt_disp, "gt_disp")
    p = as_finite_map(pred_disp, "pred_disp")
    if g.ndim != 2:
        raise ValueError(f"gt_disp must be (H, W), got shape {g.shape}")
    same_shape(g, p, "gt_disp", "pred_disp")
    if valid is None:
        mask = g > 0
    else:
        mask = np.asarray(valid, dtype=bool)
        same_shape(g, mask, "gt_disp", "valid")
        mask = mask & (g > 0)
    if max_disp is not None:
        mask &= g < max_disp
    if not mask.any():
        raise ValueError("no valid ground-truth disparity pixel (gt > 0); check the mask and encoding")
    e = np.abs(g - p)
    d1 = (e > D1_ABS_PX) & (e > D1_REL * np.abs(g))
    out = {
        "n": float(mask.sum()),
        "err_sum": float(e[mask].sum()),
        "d1": float(d1[mask].sum()),
        "t1": float((e[mask] > 1.0).sum()),
        "t2": float((e[mask] > 2.0).sum()),
        "t3": float((e[mask] > 3.0).sum()),
    }
    if fg_mask is not None:
        fg = np.asarray(fg_mask, dtype=bool)
        same_shape(g, fg, "gt_disp", "fg_mask")
        out["n_bg"] = float((mask & ~fg).sum())
        out["n_fg"] = float((mask & fg).sum())
        out["d1_bg"] = float((d1 & mask & ~fg).sum())
        out["d1_fg"] = float((d1 & mask & fg).sum())
    return out


def _from_counts(c: dict[str, float]) -> dict[str, float]:
    n = c["n"]
    m = {
        "EPE": c["err_sum"] / n,
        "D1": c["d1"] / n,
        "Thres1": c["t1"] / n,
        "Thres2": c["t2"] / n,
        "Thres3": c["t3"] / n,
    }
    if "n_bg" in c:
        # An image (or dataset) with no pixel in a region has no value for it: NaN, said so.
        m["D1_bg"] = c["d1_bg"] / c["n_bg"] if c["n_bg"] > 0 else float("nan")
        m["D1_fg"] = c["d1_fg"] / c["n_fg"] if c["n_fg"] > 0 else float("nan")
    return m


def stereo_metrics(gt_disp, pred_disp, *, valid=None, fg_mask=None, max_disp=None) -> dict[str, float]:
    """Stereo metrics of one image.

    Args:
        gt_disp: (H, W) ground-truth disparity in px, 0 = invalid.
        pred_disp: (H, W) predicted disparity in px.
        valid: optional (H, W) boolean mask, combined with gt > 0.
        fg_mask: optional (H, W) boolean foreground mask; adds D1_bg and D1_fg (NaN where the
            image has no valid pixel in that region).
        max_disp: optional exclusive upper bound on gt (GwcNet/MobileStereoNet use 192).

    Returns:
        dict with EPE (px), D1, Thres1, Thres2, Thres3 (fractions) and D1_bg, D1_fg with fg_mask.
    """
    return _from_counts(stereo_counts(gt_disp, pred_disp, valid=valid, fg_mask=fg_mask, max_disp=max_disp))


@dataclass
class StereoAccumulator:
    """Dataset aggregate of stereo metrics, both per-image mean and pooled (devkit)."""

    options: dict = field(default_factory=dict)
    counts: list = field(default_factory=list)

    def update(self, gt_disp, pred_disp, **overrides) -> dict[str, float]:
        c = stereo_counts(gt_disp, pred_disp, **{**self.options, **overrides})
        self.counts.append(c)
        return _from_counts(c)

    def per_image_mean(self) -> dict[str, float]:
        """Mean over images of the per-image metrics (D1_bg/fg over images that have the region)."""
        rows = [_from_counts(c) for c in self.counts]
        if not rows:
            raise ValueError("no image was evaluated")
        out = mean_of_images([{k: r[k] for k in STEREO_KEYS} for r in rows])
        for k in ("D1_bg", "D1_fg"):
            vals = [r[k] for r in rows if k in r and np.isfinite(r[k])]
            if any(k in r for r in rows):
                out[k] = float(np.mean(vals)) if vals else float("nan")
        return out

    def pooled(self) -> dict[str, float]:
        """Counts summed over all images, then divided (the KITTI devkit's aggregation)."""
        if not self.counts:
            raise ValueError("no image was evaluated")
        keys = set(self.counts[0])
        total = {k: float(sum(c.get(k, 0.0) for c in self.counts)) for k in keys}
        return _from_counts(total)
