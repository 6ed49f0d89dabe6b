"""A simulated spinning LiDAR built from the rendered depth: exact points on the surfaces.

The scan is the set of pixel centres closest to the beams of a multi-beam sensor (elevation
angles seen from the sensor) in every image column. Back-projecting those pixel centres with
their exact z-depth gives points on the surfaces whose projection with the camera's K lands
back on the same pixel centres with the same depth, which is what makes the written point
clouds reproduce the rendered depth exactly (see docs/synthetic.md).
"""

from __future__ import annotations

import numpy as np

# Velodyne HDL-64E (KITTI): 64 beams from +2.0 to -24.9 degrees.
HDL64_ELEVATIONS_DEG = np.linspace(2.0, -24.9, 64)
# A denser long-range sensor for DDAD's Luminar-style scans: 128 lines from +10 to -20 degrees.
LUMINAR_ELEVATIONS_DEG = np.linspace(10.0, -20.0, 128)


def scan_pattern(K: np.ndarray, height: int, width: int, R_sensor_cam: np.ndarray, elevations_deg) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the pixels a beam of each elevation crosses, one per beam and column.

    R_sensor_cam: rotation from camera axes to sensor axes (x forward, y left, z up).
    A beam that leaves the image vertically, or falls between rows by more than one pixel's
    angle, gives no pixel in that column.
    """
    u = (np.arange(width) - K[0, 2]) / K[0, 0]
    v = (np.arange(height) - K[1, 2]) / K[1, 1]
    rays = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((height, 1))), axis=-1)  # (H, W, 3)
    s = rays @ R_sensor_cam.T
    elev = np.degrees(np.arctan2(s[..., 2], np.hypot(s[..., 0], s[..., 1])))  # (H, W), falls with row
    rows_out, cols_out = [], []
    step = np.abs(np.diff(elev, axis=0)).max() if height > 1 else 1.0
    for e in np.asarray(elevations_deg, float):
        r = np.abs(elev - e).argmin(axis=0)
        ok = np.abs(elev[r, np.arange(width)] - e) <= step
        rows_out.append(r[ok])
        cols_out.append(np.nonzero(ok)[0])
    rows = np.concatenate(rows_out)
    cols = np.concatenate(cols_out)
    flat = np.unique(rows * width + cols)
    return flat // width, flat % width


def scan_points(depth_z: np.ndarray, K: np.ndarray, rows: np.ndarray, cols: np.ndarray, *, max_range_m: float = 120.0,
                nudge_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N, 3) float64 of the scan pixels that see a surface within range.

    The point of pixel (r, c) is z * K^-1 (c + nudge_px, r + nudge_px, 1) with the pixel's exact
    z-depth: it projects onto (c + nudge, r + nudge) with depth z. Returns (points, keep) where
    keep (len(rows),) marks the pixels used.
    """
    z = depth_z[rows, cols].astype(np.float64)
    x = (cols + nudge_px - K[0, 2]) / K[0, 0]
    y = (rows + nudge_px - K[1, 2]) / K[1, 1]
    rng = z * np.sqrt(1 + x * x + y * y)
    keep = (z > 0) & (rng <= max_range_m)
    pts = np.stack([x[keep] * z[keep], y[keep] * z[keep], z[keep]], axis=1)
    return pts, keep
