"""Attitude from an IMU: a Mahony complementary filter (gyro integration + accelerometer tilt).

Mid-Air records raw IMU streams (``imu/gyroscope`` in rad/s and ``imu/accelerometer`` specific
force in m/s², body FRD axes, 100 Hz), not an attitude. This turns them into the attitude a
small drone's autopilot would estimate: the gyro rates (minus the recorded initial bias
estimate) are integrated, and roll/pitch are pulled towards the gravity direction seen by the
accelerometer; yaw is gyro-only and drifts. In turns the accelerometer also feels the
vehicle's own acceleration (8 m/s at 10 deg/s: 1.4 m/s², an 8 deg tilt error), so where a
world acceleration is known (differentiated GPS velocity) the filter compares the specific
force with R_wbᵀ · (a_w - g) instead of R_wbᵀ · (-g). The filter starts from the attitude at the
first row (the initial alignment done before take-off). World frame NED, g = (0, 0, 9.81).
"""

from __future__ import annotations

import math

import numpy as np

GRAVITY_MPS2 = 9.81


def mahony_attitudes(
    gyro_rps: np.ndarray,
    accel_mps2: np.ndarray,
    rate_hz: float,
    q0_wxyz,
    *,
    kp: float = 0.3,
    gyro_bias_rps=None,
    gate: float = 0.2,
    accel_world_mps2: np.ndarray | None = None,
) -> np.ndarray:
    """(N, 4) body-to-world quaternions (w, x, y, z), one per IMU row.

    gyro_rps: (N, 3) body angular rates, rad/s. accel_mps2: (N, 3) body specific force, m/s².
    rate_hz: IMU rate. q0_wxyz: the attitude at row 0. kp: tilt-correction gain (rad/s per unit
    error). gyro_bias_rps: (3,) subtracted from the rates. gate: the accelerometer corrects only
    while |f| is within this fraction of the expected specific force (manoeuvres bias it).
    accel_world_mps2: (N, 3) known world acceleration of the body (NED), e.g. from GPS velocity.
    """
    g = np.asarray(gyro_rps, dtype=np.float64)
    a = np.asarray(accel_mps2, dtype=np.float64)
    if g.ndim != 2 or g.shape[1] != 3 or a.shape != g.shape:
        raise ValueError(f"gyro and accel must both be (N, 3), got {g.shape} and {a.shape}")
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    if gyro_bias_rps is not None:
        g = g - np.asarray(gyro_bias_rps, dtype=np.float64).reshape(1, 3)
    # Expected specific force in the world, a_w - g, per row.
    f_w = np.zeros_like(g)
    f_w[:, 2] = -GRAVITY_MPS2
    if accel_world_mps2 is not None:
        aw = np.asarray(accel_world_mps2, dtype=np.float64)
        if aw.shape != g.shape:
            raise ValueError(f"accel_world_mps2 must be {g.shape}, got {aw.shape}")
        f_w = f_w + aw
    f_n = np.linalg.norm(f_w, axis=1)
    e_w = f_w / f_n[:, None]
    dt = 1.0 / float(rate_hz)
    q = np.asarray(q0_wxyz, dtype=np.float64)
    w, x, y, z = (float(v) for v in q / np.linalg.norm(q))
    out = np.empty((len(g), 4))
    # Plain floats: a per-sample recursion is faster without numpy's per-call overhead.
    for k in range(len(g)):
        out[k] = (w, x, y, z)
        gx, gy, gz = g[k]
        ax, ay, az = a[k]
        n = math.sqrt(ax * ax + ay * ay + az * az)
        if abs(n - f_n[k]) < gate * f_n[k]:
            ax, ay, az = ax / n, ay / n, az / n
            # Expected specific-force direction in the body: v = R_wbᵀ e_w.
            ex, ey, ez = e_w[k]
            vx = (1 - 2 * (y * y + z * z)) * ex + 2 * (x * y + w * z) * ey + 2 * (x * z - w * y) * ez
            vy = 2 * (x * y - w * z) * ex + (1 - 2 * (x * x + z * z)) * ey + 2 * (y * z + w * x) * ez
            vz = 2 * (x * z + w * y) * ex + 2 * (y * z - w * x) * ey + (1 - 2 * (x * x + y * y)) * ez
            # Error = measured x expected: rotating the estimate by it aligns the two.
            gx += kp * (ay * vz - az * vy)
            gy += kp * (az * vx - ax * vz)
            gz += kp * (ax * vy - ay * vx)
        # q <- q ⊗ exp(ω dt / 2)
        hx, hy, hz = 0.5 * dt * gx, 0.5 * dt * gy, 0.5 * dt * gz
        w, x, y, z = (w - x * hx - y * hy - z * hz, x + w * hx + y * hz - z * hy,
                      y + w * hy - x * hz + z * hx, z + w * hz + x * hy - y * hx)
        s = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w * s, x * s, y * s, z * s
    return out
