"""Absolute depth for drones: per-frame metric scale of relative depth from navigation data.

``recover_scale`` (SPEC API) takes two frames, their relative depths, the intrinsics and the two
camera-to-world poses, and returns a :class:`ScaleResult`. ``run_scale`` / ``run_eval`` are the
`dsdtool uav scale` / `uav eval` commands. Method and conventions: docs/uav.md.
"""

from dsdtool.uav.geometry import ESTIMATORS, STATUSES, ScaleOptions, ScaleResult, estimate_scale
from dsdtool.uav.matching import FeatureMatcher
from dsdtool.uav.scale import recover_scale

__all__ = ["ESTIMATORS", "STATUSES", "FeatureMatcher", "ScaleOptions", "ScaleResult", "estimate_scale", "recover_scale"]
