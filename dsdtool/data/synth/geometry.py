"""Camera and pose conventions of the synthetic world.

- Camera axes are OpenCV's: x right, y down, z forward. A pose is a 4x4 float64
  camera-to-world matrix in metres.
- Pixel (col, row) has its centre at image coordinates (col, row): K maps a camera point to
  u = fx * x / z + cx with u = col at the pixel centre (the convention of OpenCV, of
  ``Sample.K`` and of the calibration files the writers produce).
- The renderer's rays have a camera-frame z component of 1, so the ray parameter at a hit is
  the z-depth itself and range = z * |ray|.
- World frames have z up. The driving world is ENU (x east = along the road, y north, z up);
  the drone world is (x north, y west, z up), which is Mid-Air's NED after diag(1, -1, -1).
"""

from __future__ import annotations

import numpy as np

# Columns: the camera axes (right, down, forward) in a vehicle frame (forward, left, up).
R_VEHICLE_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
# Internal z-up world/body (x fwd, y left, z up) -> NED world/body (x fwd, y right, z down).
FLIP_NED = np.diag([1.0, -1.0, -1.0])


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """A (3, 3) float64 pinhole matrix (pixels)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def rot_x(a: float) -> np.ndarray:
    """Rotation by ``a`` radians about x (3, 3)."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Rotation by ``a`` radians about y (3, 3)."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """Rotation by ``a`` radians about z (3, 3)."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll): body-to-world for a z-up world (the OXTS convention)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def euler_from_matrix(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`euler_zyx`: (roll, pitch, yaw) in radians."""
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(R[2, 1], R[2, 2]))
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return roll, pitch, yaw


def make_pose(R: np.ndarray, t) -> np.ndarray:
    """A (4, 4) float64 rigid transform from a rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def matrix_from_quat(q) -> np.ndarray:
    """Rotation matrix of a quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def camera_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, 3) float32 camera-frame ray directions with z = 1 through every pixel centre."""
    u = np.arange(width, dtype=np.float64)
    v = np.arange(height, dtype=np.float64)
    rays = np.empty((height, width, 3), np.float32)
    rays[..., 0] = (u[None, :] - K[0, 2]) / K[0, 0]
    rays[..., 1] = (v[:, None] - K[1, 2]) / K[1, 1]
    rays[..., 2] = 1.0
    return rays


def backproject(depth_z: np.ndarray, K: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(N, 3) float64 camera-frame points of pixels (rows, cols) at their z-depth."""
    z = depth_z[rows, cols].astype(np.float64)
    x = (cols - K[0, 2]) / K[0, 0] * z
    y = (rows - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


def disparity_from_depth(depth_z: np.ndarray, focal_px: float, baseline_m: float) -> np.ndarray:
    """Disparity d = f * B / z in px for a rectified pair (0 where depth is 0)."""
    out = np.zeros(depth_z.shape, np.float32)
    ok = depth_z > 0
    out[ok] = (focal_px * baseline_m / depth_z[ok].astype(np.float64)).astype(np.float32)
    return out
