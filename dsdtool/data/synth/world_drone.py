"""The drone world: rolling terrain, forests, rocks and hamlets, and a quadrotor's flight.

The terrain is the analytic height field h(x, y) = sum_k a_k sin(w_k . (x, y) + phi_k), whose
Lipschitz constant L = sum_k a_k |w_k| bounds its slope. Rays are marched with the safe step
f / (L |d_xy| - d_z) (f = ray height above the terrain), which can never step through the
surface, then polished with Newton steps: the depth is exact to ~1e-5 relative. Trees, rocks
and houses are analytic primitives standing on the terrain.

Frames: the internal world is z-up with x north and y west (Mid-Air's NED world is
diag(1, -1, -1) of it); the body frame is (forward, left, up) internally and (forward, right,
down) in NED. The camera looks along the body's forward axis (Mid-Air's convention).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dsdtool.data.synth.geometry import R_VEHICLE_CAM, make_pose
from dsdtool.data.synth.materials import MAT, Palette, pick
from dsdtool.data.synth.noise import fbm2, value2
from dsdtool.data.synth.primitives import BOX, CONE, CYLINDER, ELLIPSOID, Primitives

LABELS = {"sky": 0, "terrain": 7, "vegetation": 6, "building": 3, "rock": 10}
GRAVITY = 9.81


# Height above the terrain flown by the ordinary flights and by the other-domain flights.
CLEARANCE_M = (14.0, 40.0)
DOMAIN_CLEARANCE_M = (8.0, 20.0)


# Mid-Air's left camera sits 0.5 m ahead of the IMU/GPS on the body x axis and the right camera
# 1 m to its right (maintainer, midair-dataset issue #11).
CAMERA_OFFSET_M = (0.5, 0.0, 0.0)
STEREO_BASELINE_M = 1.0


@dataclass(frozen=True)
class Flight:
    """A flight sampled at ``rate_hz`` (internal z-up world frame).

    position, velocity, acceleration: (T, 3) metres, m/s, m/s^2 of the body (IMU) origin.
    R_wb: (T, 3, 3) body-to-world rotations (body = forward, left, up).
    omega_b: (T, 3) angular velocity in the body frame (rad/s).
    """

    rate_hz: float
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    R_wb: np.ndarray
    omega_b: np.ndarray

    def camera_pose(self, row: int) -> np.ndarray:
        """(4, 4) camera-to-world pose (internal frame) of the left camera at sample ``row``."""
        R = self.R_wb[row]
        # The offset is forward along body x in both the internal and the NED body frames.
        return make_pose(R @ R_VEHICLE_CAM, self.position[row] + R @ np.asarray(CAMERA_OFFSET_M))


class DroneWorld:
    """A procedurally generated landscape (see the module docstring)."""

    kind = "drone"
    # The world axes in east-north-up: x north, y west, z up -> (east, north, up) = (-y, x, z).
    fog_scale = 0.25  # default fog strength relative to the driving world
    R_enu = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])

    def __init__(self, seed: int, extent_m: float = 900.0):
        self.seed = int(seed)
        self.extent_m = float(extent_m)
        rng = np.random.default_rng([self.seed, 8001])
        k = 7
        lam = np.exp(rng.uniform(np.log(70.0), np.log(700.0), size=k))
        ang = rng.uniform(0, 2 * np.pi, size=k)
        self.tw = (2 * np.pi / lam)[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        rough = float(rng.uniform(0.012, 0.03))
        self.ta = rough * lam * rng.uniform(0.4, 1.0, size=k)
        self.tp = rng.uniform(0, 2 * np.pi, size=k)
        self.lip = float(np.sum(self.ta * np.linalg.norm(self.tw, axis=1)))
        self.h_max = float(self.ta.sum())
        self.ground_floor = -self.h_max
        self.far = 1500.0
        self.sun_azimuth = float(rng.uniform(0, 360))
        self.sun_elevation = float(rng.uniform(30, 60))
        self.flight_heading = float(rng.uniform(0, 2 * np.pi))
        prims = Primitives()
        self._populate(rng, prims)
        self.prims = prims.freeze()
        self.bound_c, self.bound_r = self.prims.bounds()
        self.corners = self.prims.corners()
        self.lamps = np.zeros((0, 3))

    # --- terrain --------------------------------------------------------------------------

    def height(self, x, y) -> np.ndarray:
        """Terrain height at world (x, y), in the inputs' float precision."""
        x = np.asarray(x)
        dt = x.dtype if x.dtype in (np.float32, np.float64) else np.float64
        h = np.zeros(np.shape(x), dt)
        for (wx, wy), a, p in zip(self.tw.astype(dt), self.ta.astype(dt), self.tp.astype(dt), strict=True):
            h += a * np.sin(wx * x + wy * y + p)
        return h

    def gradient(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(dh/dx, dh/dy) of the terrain at world (x, y)."""
        gx = 0.0
        gy = 0.0
        for (wx, wy), a, p in zip(self.tw, self.ta, self.tp, strict=True):
            c = a * np.cos(wx * x + wy * y + p)
            gx = gx + wx * c
            gy = gy + wy * c
        return gx, gy

    def _height_and_slope(self, x, y, dx, dy):
        """h(x, y) and its derivative along the horizontal ray direction (dx, dy)."""
        h = np.zeros(np.shape(x), x.dtype)
        g = np.zeros(np.shape(x), x.dtype)
        for (wx, wy), a, p in zip(self.tw.astype(x.dtype), self.ta.astype(x.dtype), self.tp.astype(x.dtype), strict=True):
            arg = wx * x + wy * y + p
            h += a * np.sin(arg)
            g += (a * np.cos(arg)) * (wx * dx + wy * dy)
        return h, g

    def ground_hit(self, o, d, t_max=None):
        """Exact ray/terrain intersection: t (N,) (inf on miss or beyond t_max) and normals (3, N).

        Along a ray f(t) = o_z + t d_z - h(o + t d) has |f''| <= C = sum_k a_k (w_k . d_xy)^2,
        so f(t + s) >= f + s f' - C s^2 / 2: the positive root of that bound is a step that can
        never pass through the terrain. It is Newton-fast near a crossing and long where the
        ray runs parallel to the ground; the first-order step f / (L |d_xy| - d_z) is also safe
        and the longer of the two is taken. Converged roots are polished in float64.
        """
        N = d.shape[1]
        t_out = np.full(N, np.inf, np.float32)
        n_out = np.zeros((3, N), np.float32)
        ox, oy, oz = (float(v) for v in o)
        dx, dy, dz = d[0], d[1], d[2]
        wd = np.stack([np.float32(wx) * d[0] + np.float32(wy) * d[1] for wx, wy in self.tw])  # (k, N) w_k . d_xy
        curv = (self.ta.astype(np.float32)[:, None] * wd * wd).sum(0)
        lip_u = (self.ta.astype(np.float32)[:, None] * np.abs(wd)).sum(0)  # directional Lipschitz
        denom = lip_u - dz
        limit = np.full(N, self.far, np.float32)
        if t_max is not None:
            limit = np.minimum(limit, np.where(np.isfinite(t_max), t_max, self.far)).astype(np.float32)
        # Start where the ray enters the slab below the highest possible terrain.
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = np.where(oz > self.h_max, (self.h_max - oz) / dz, 0.0).astype(np.float32)
        alive = (denom > 1e-6) & ((oz <= self.h_max) | (dz < 0)) & (t0 < limit)
        idx = np.nonzero(alive)[0]
        t = t0[idx]
        hx, hy, hz = np.float32(ox), np.float32(oy), np.float32(oz)
        for _ in range(120):
            if len(idx) == 0:
                break
            ddx, ddy, ddz = dx[idx], dy[idx], dz[idx]
            h, g = self._height_and_slope(hx + t * ddx, hy + t * ddy, ddx, ddy)
            f = hz + t * ddz - h
            done = f < 2e-3 * (1.0 + 0.01 * t)
            gone = t > limit[idx]
            hit_now = done & ~gone
            if hit_now.any():
                t_out[idx[hit_now]] = t[hit_now]
            keep = ~(done | gone)
            idx, t, f = idx[keep], t[keep], f[keep]
            fp = ddz[keep] - g[keep]
            C = np.maximum(curv[idx], 1e-9)
            s2 = (fp + np.sqrt(fp * fp + 2 * C * f)) / C
            s1 = f / denom[idx]
            t = t + np.maximum(s1, s2)
        hit = np.nonzero(np.isfinite(t_out))[0]
        if len(hit):
            dxh, dyh, dzh = (d[i, hit].astype(np.float64) for i in range(3))
            tt = t_out[hit].astype(np.float64)
            for _ in range(2):  # Newton on f(t) = oz + t dz - h(o + t d), in float64
                h, g = self._height_and_slope(ox + tt * dxh, oy + tt * dyh, dxh, dyh)
                f = oz + tt * dzh - h
                fp = dzh - g
                ok = fp < -1e-6
                tt = tt - np.where(ok, np.clip(f / np.where(ok, fp, -1.0), -0.5, 0.5), 0.0)
            x, y = ox + tt * dxh, oy + tt * dyh
            gx, gy = self.gradient(x, y)
            nrm = np.stack([-gx, -gy, np.ones_like(gx)])
            n_out[:, hit] = (nrm / np.sqrt((nrm * nrm).sum(0))).astype(np.float32)
            t_out[hit] = np.where(tt <= limit[hit], tt, np.inf).astype(np.float32)
        return t_out, n_out

    def ground_labels(self, p: np.ndarray) -> np.ndarray:
        """Semantic label (N,) of terrain points (all terrain)."""
        return np.full(p.shape[1], LABELS["terrain"], np.int16)

    def ground_albedo(self, p: np.ndarray, n: np.ndarray, fp: np.ndarray, pal: Palette) -> np.ndarray:
        """Albedo (3, N) of the terrain: fields, meadows, dirt and rock on steep slopes."""
        x, y = p[0], p[1]
        s = self.seed
        cell = value2(x / 60.0, y / 60.0, s + 3)  # field patchwork
        fine = fbm2(x * 0.5, y * 0.5, s + 1, octaves=4, footprint=fp * 0.5)
        mid = fbm2(x * 0.03, y * 0.03, s + 2, octaves=3, footprint=fp * 0.03)
        grass = pick(pal.grass, cell) * (0.65 + 0.6 * fine) * (0.8 + 0.4 * mid)
        dirt = pick(pal.dirt, mid) * (0.7 + 0.5 * fine)
        rock = pick(pal.rock, fine) * (0.75 + 0.4 * fine)
        forest_floor = pick(pal.foliage, cell) * (0.35 + 0.35 * fine)
        dmask = np.clip((mid - 0.62) * 8, 0, 1)
        fmask = np.clip((self._forest(x, y) - 0.5) * 6, 0, 1)
        steep = np.clip((0.9 - n[2]) * 8, 0, 1)
        out = grass * (1 - dmask) + dirt * dmask
        out = out * (1 - fmask) + forest_floor * fmask
        return (out * (1 - steep) + rock * steep).astype(np.float32)

    def _forest(self, x, y) -> np.ndarray:
        return fbm2(np.asarray(x, np.float32) / 220.0, np.asarray(y, np.float32) / 220.0, self.seed + 77, octaves=2)

    # --- objects -------------------------------------------------------------------------------

    def _populate(self, rng, prims: Primitives) -> None:
        E = self.extent_m
        hd = self.flight_heading
        fwd = np.array([np.cos(hd), np.sin(hd)])
        side = np.array([-fwd[1], fwd[0]])
        # Trees, denser in forest patches, in a corridor around the nominal flight line.
        n_try = 5000
        u = rng.uniform(-0.15 * E, 1.0 * E, n_try)
        v = rng.uniform(-260, 260, n_try)
        xy = u[:, None] * fwd + v[:, None] * side
        dens = self._forest(xy[:, 0], xy[:, 1])
        keep = rng.random(n_try) < np.clip((dens - 0.42) * 3.5, 0.02, 0.9)
        keep &= np.abs(v) > 14  # a clear corridor along the nominal path
        lab = LABELS["vegetation"]
        for (x, y) in xy[keep][:1400]:
            z0 = float(self.height(x, y)) - 0.3
            var = float(rng.random())
            if rng.random() < 0.55:
                r = float(rng.uniform(1.8, 3.2))
                h = float(rng.uniform(7.0, 14.0))
                prims.add(CYLINDER, (x, y, z0), (0.25, 2.0, 0), material=MAT["bark"], variant=var, label=lab)
                prims.add(CONE, (x, y, z0 + 1.5), (r, h, 0), material=MAT["foliage"], variant=var, label=lab)
            else:
                r = float(rng.uniform(2.2, 4.2))
                rz = r * float(rng.uniform(0.8, 1.2))
                trunk = float(rng.uniform(2.5, 4.5))
                prims.add(CYLINDER, (x, y, z0), (0.3, trunk + rz * 0.4, 0), material=MAT["bark"], variant=var, label=lab)
                prims.add(ELLIPSOID, (x, y, z0 + trunk + rz * 0.7), (r, r, rz), material=MAT["foliage"], variant=var, label=lab)
        # Boulders.
        for _ in range(int(rng.integers(20, 60))):
            uu, vv = rng.uniform(-0.1 * E, E), rng.uniform(-200, 200)
            if abs(vv) < 10:
                continue
            x, y = uu * fwd + vv * side
            r = float(rng.uniform(0.8, 3.0))
            prims.add(ELLIPSOID, (x, y, float(self.height(x, y)) + 0.2 * r), (r, r, 0.6 * r),
                      material=MAT["rock"], variant=float(rng.random()), label=LABELS["rock"])
        # A few hamlets of flat-roofed houses.
        for _ in range(int(rng.integers(1, 4))):
            cu, cv = rng.uniform(0.1 * E, 0.9 * E), rng.uniform(40, 220) * rng.choice([-1, 1])
            for _ in range(int(rng.integers(3, 9))):
                x, y = (cu + rng.uniform(-40, 40)) * fwd + (cv + rng.uniform(-30, 30)) * side
                w, dd, hh = rng.uniform(7, 14), rng.uniform(6, 10), rng.uniform(4, 8)
                z0 = float(self.height(x, y)) - 1.5
                prims.add(BOX, (x, y, z0 + (hh + 1.5) / 2), (w / 2, dd / 2, (hh + 1.5) / 2),
                          yaw=float(rng.uniform(0, np.pi)), material=MAT["facade"], variant=float(rng.random()),
                          label=LABELS["building"])

    # --- flight ---------------------------------------------------------------------------------

    def flight(self, duration_s: float, seed: int, rate_hz: float = 100.0, clearance_m=CLEARANCE_M) -> Flight:
        """A smooth quadrotor flight along the world's corridor, attitude from its accelerations.

        The thrust axis follows the specific force a + g (a quadrotor tilts into its
        accelerations), yaw follows the direction of travel; meanders and speed changes make
        the roll and pitch manoeuvres.
        """
        rng = np.random.default_rng([self.seed, seed, 8002])
        T = int(round(duration_s * rate_hz)) + 1
        t = np.arange(T) / rate_hz
        hd = self.flight_heading
        fwd = np.array([np.cos(hd), np.sin(hd)])
        side = np.array([-fwd[1], fwd[0]])
        v0 = float(rng.uniform(4.0, 9.0))
        f = rng.uniform(0.02, 0.12, size=4) * 2 * np.pi
        ph = rng.uniform(0, 2 * np.pi, size=8)
        amp_s = rng.uniform(2.0, 9.0, size=2)
        along = v0 * t + 1.5 * (np.sin(f[0] * t + ph[0]) - np.sin(ph[0])) / f[0] * v0 / 6
        lateral = amp_s[0] * np.sin(f[1] * t + ph[1]) + amp_s[1] * np.sin(f[2] * t + ph[2])
        xy = along[:, None] * fwd + lateral[:, None] * side
        lo, hi = clearance_m
        # Height changes are slow (a climb of a few m/s at most).
        f_clear = float(rng.uniform(0.008, 0.03)) * 2 * np.pi
        clear = lo + (hi - lo) * (0.5 + 0.5 * np.sin(f_clear * t + ph[3]))
        # Fly over a smoothed terrain profile so the climb rate stays gentle.
        ground = self.height(xy[:, 0], xy[:, 1])
        win = int(rate_hz * 4)
        kernel = np.hanning(2 * win + 1)
        kernel /= kernel.sum()
        smooth = np.convolve(np.pad(ground, win, mode="edge"), kernel, mode="valid")
        # A smooth profile (no max() kinks: the IMU would see them as spikes); the clearance
        # keeps the drone above the terrain left out by the smoothing.
        z = smooth + clear
        pos = np.column_stack([xy, z])
        dt = 1.0 / rate_hz
        vel = np.gradient(pos, dt, axis=0)
        acc = np.gradient(vel, dt, axis=0)
        yaw = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))
        up = acc + np.array([0.0, 0.0, GRAVITY])
        up /= np.linalg.norm(up, axis=1, keepdims=True)
        head = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros(T)])
        x_b = head - up * (head * up).sum(1, keepdims=True)
        x_b /= np.linalg.norm(x_b, axis=1, keepdims=True)
        R = np.stack([x_b, np.cross(up, x_b), up], axis=2)  # columns: body axes in the world
        # Central differences of the attitude: omega_b = log(R_a^T R_b) / ((b - a) dt).
        a_i = np.maximum(np.arange(T) - 1, 0)
        b_i = np.minimum(np.arange(T) + 1, T - 1)
        Rd = np.einsum("nji,njk->nik", R[a_i], R[b_i])
        c = np.clip((np.trace(Rd, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
        th = np.arccos(c)
        vee = np.stack([Rd[:, 2, 1] - Rd[:, 1, 2], Rd[:, 0, 2] - Rd[:, 2, 0], Rd[:, 1, 0] - Rd[:, 0, 1]], axis=1)
        k = np.where(th > 1e-9, th / (2 * np.sin(np.maximum(th, 1e-12))), 0.5)
        omega = vee * k[:, None] / ((b_i - a_i) * dt)[:, None]
        return Flight(rate_hz, pos, vel, acc, R, omega)
