"""`recover_scale`: one frame pair in, one metric scale factor out (SPEC API)."""

from __future__ import annotations

import numpy as np

from dsdtool.data.base import require_intrinsics
from dsdtool.uav.geometry import (
    DEFAULT_MIN_BASELINE_M,
    ScaleOptions,
    ScaleResult,
    estimate_scale,
    failed,
)
from dsdtool.uav.matching import FeatureMatcher

# Options of recover_scale that go to the matcher; the rest are ScaleOptions fields.
_MATCHER_OPTIONS = ("n_features", "ratio", "ransac", "ransac_px", "ransac_prob", "seed")


def recover_scale(
    image_ref,
    image_cur,
    rel_depth_ref,
    rel_depth_cur,
    K,
    pose_ref,
    pose_cur,
    *,
    matcher: str | FeatureMatcher = "sift",
    min_matches: int = 15,
    **options,
) -> ScaleResult:
    """Metric scale of ``rel_depth_cur`` from a reference frame, the current frame and their poses.

    image_ref, image_cur: (H, W, 3) uint8 RGB (or (H, W) grey) images of the same camera.
    rel_depth_ref, rel_depth_cur: (Hd, Wd) relative z-depth maps sharing one unknown scale
        (<= 0 = invalid); any resolution (mapped onto the image).
    K: (3, 3) intrinsics of the images in pixels.
    pose_ref, pose_cur: (4, 4) camera-to-world in metres (attitude incl. camera-to-body mounting).
    matcher: "sift", "orb" or a ready :class:`FeatureMatcher`.
    min_matches: fewer matches after the ratio test and RANSAC give status "too_few_matches".
    options: matcher options (n_features, ratio, ransac, ransac_px, ransac_prob, seed) and
        :class:`ScaleOptions` fields (use_attitude, estimator, weighting, outlier_k, min_baseline_m).
    Returns a ScaleResult: metric depth = result.scale · rel_depth_cur where result.status == "ok".
    """
    K = require_intrinsics(K, "scale recovery")
    m_opts = {k: options.pop(k) for k in _MATCHER_OPTIONS if k in options}
    if isinstance(matcher, FeatureMatcher):
        if m_opts:
            raise ValueError(f"matcher options {sorted(m_opts)} cannot be combined with a ready FeatureMatcher")
        fm = matcher
    else:
        fm = FeatureMatcher(matcher, **m_opts)
    pose_ref = np.asarray(pose_ref, dtype=np.float64)
    pose_cur = np.asarray(pose_cur, dtype=np.float64)
    baseline_m = float(np.linalg.norm(pose_cur[:3, 3] - pose_ref[:3, 3]))
    if baseline_m < options.get("min_baseline_m", DEFAULT_MIN_BASELINE_M):
        return failed("zero_baseline", baseline_m=baseline_m)
    f_ref, f_cur = fm.detect(image_ref), fm.detect(image_cur)
    matches = fm.match(f_ref, f_cur, K)
    if len(matches) < min_matches:
        return failed("too_few_matches", n_matches=len(matches), baseline_m=baseline_m)
    return estimate_scale(matches.xy_ref, matches.xy_cur, rel_depth_ref, rel_depth_cur, K,
                          pose_ref, pose_cur, ScaleOptions(min_inliers=min_matches, **options),
                          image_shape=f_cur.image_shape)
