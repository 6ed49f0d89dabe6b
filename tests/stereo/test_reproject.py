"""Reprojection with Q equals cv2.reprojectImageTo3D and f·B/d; conventions; KITTI disparity files."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dsdtool.stereo import (
    calib_from_intrinsics,
    disparity_to_cloud,
    disparity_to_depth,
    read_disparity_png,
    reproject,
    write_disparity_png,
)


def test_reproject_equals_opencv(small_scene):
    s = small_scene
    cal = calib_from_intrinsics(s.focal_px, s.cx_px, s.cy_px, s.baseline_m, cx_right_px=s.cx_px + 1.5)
    ours = reproject(s.disp_px, cal.Q)
    ref = cv2.reprojectImageTo3D(s.disp_px, cal.Q)
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)


def test_depth_is_f_b_over_d_and_zero_where_invalid(small_scene):
    s = small_scene
    d = s.disp_px.copy()
    d[:10] = 0
    cal = calib_from_intrinsics(s.focal_px, s.cx_px, s.cy_px, s.baseline_m)
    depth = disparity_to_depth(d, cal.Q)
    ok = d > 0
    np.testing.assert_allclose(depth[ok], s.focal_px * s.baseline_m / d[ok], rtol=1e-5)
    assert (depth[~ok] == 0).all()


def test_cloud_masks_colours_and_conventions(small_scene):
    s = small_scene
    cal = calib_from_intrinsics(s.focal_px, s.cx_px, s.cy_px, s.baseline_m)
    d = s.disp_px.copy()
    d[0, 0] = 0
    pts, col, mask = disparity_to_cloud(d, cal.Q, s.left, max_depth_m=30.0)
    z = disparity_to_depth(d, cal.Q)
    np.testing.assert_array_equal(mask, (z > 0) & (z <= 30.0))
    assert len(pts) == mask.sum() and (pts[:, 2] <= 30.0).all()
    np.testing.assert_array_equal(col, s.left[mask])
    gl, _, _ = disparity_to_cloud(d, cal.Q, s.left, max_depth_m=30.0, convention="opengl")
    np.testing.assert_allclose(gl, pts * np.array([1, -1, -1], np.float32))
    # Points below the principal point are below the camera: +y in OpenCV axes, -y in OpenGL.
    row = int(s.cy_px) + 40
    p_cv = reproject(d, cal.Q)[row, 200]
    assert p_cv[1] > 0 and p_cv[2] > 0
    with pytest.raises(ValueError, match="convention"):
        disparity_to_cloud(d, cal.Q, convention="unity")


def test_kitti_disparity_png_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    d = rng.uniform(0.5, 200, (20, 30)).astype(np.float32)
    d[0, :5] = 0                 # invalid stays 0
    d[1, 0] = 1e-4               # a valid disparity below 1/256 is stored as 1, as the devkit does
    p = write_disparity_png(tmp_path / "000000_10.png", d)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    assert (raw[0, :5] == 0).all() and raw[1, 0] == 1
    back = read_disparity_png(p)
    ok = d > 1e-3
    np.testing.assert_allclose(back[ok], d[ok], atol=0.5 / 256 + 1e-6)
    assert (back[0, :5] == 0).all() and back[1, 0] == pytest.approx(1 / 256)
