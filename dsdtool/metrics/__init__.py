"""Pure-numpy metrics: OOD detection, risk-coverage, monocular depth, uncertainty sparsification,
stereo disparity (no torch, no I/O)."""

from dsdtool.metrics.depth import (
    CROPS,
    DEPTH_KEYS,
    STEREO_SCALE_FACTOR,
    DepthAccumulator,
    crop_mask,
    depth_metrics,
)
from dsdtool.metrics.ood import CONVENTIONS, OOD_KEYS, ood_metrics, threshold_at_tpr
from dsdtool.metrics.risk import RISK_KEYS, risk_coverage, risk_metrics, spearman
from dsdtool.metrics.sparsification import SPARSIFICATION_METRICS, sparsification
from dsdtool.metrics.stereo import STEREO_KEYS, StereoAccumulator, stereo_counts, stereo_metrics

__all__ = [
    "CONVENTIONS",
    "CROPS",
    "DEPTH_KEYS",
    "OOD_KEYS",
    "RISK_KEYS",
    "SPARSIFICATION_METRICS",
    "STEREO_KEYS",
    "STEREO_SCALE_FACTOR",
    "DepthAccumulator",
    "StereoAccumulator",
    "crop_mask",
    "depth_metrics",
    "ood_metrics",
    "risk_coverage",
    "risk_metrics",
    "sparsification",
    "spearman",
    "stereo_counts",
    "stereo_metrics",
    "threshold_at_tpr",
]
