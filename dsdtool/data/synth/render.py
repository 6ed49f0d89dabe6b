"""Vectorised ray casting of a synthetic world: geometry buffer, shading, sky.

One frame is rendered in two passes. :func:`cast` intersects every pixel's ray with the
ground and with the primitives whose bounding spheres project onto the image (each primitive
is tested only inside its conservative screen rectangle), giving exact z-depth, normals and the
primitive id per pixel. :func:`shade` turns that buffer into linear radiance under a
:class:`Lighting` (sun with exact shadow rays against the primitives, sky and ground ambient,
street lamps, headlights, lit windows) and a :class:`~dsdtool.data.synth.materials.Palette`.
Shifts (fog, rain, ...) are applied afterwards by :mod:`dsdtool.data.synth.shifts`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dsdtool.data.synth.geometry import camera_rays
from dsdtool.data.synth.materials import MATERIALS, Palette, SurfaceInfo, texture
from dsdtool.data.synth.noise import fbm2
from dsdtool.data.synth.primitives import rect_pairs, screen_rects

SKY = -1
GROUND = -2
_KIND_OF_MAT = np.array([m.kind for m in MATERIALS], np.int16)


@dataclass
class GBuffer:
    """Per-pixel geometry of one view, flat row-major over the H x W pixels (planar arrays).

    depth: (N,) float32 z-depth in metres, inf where the ray meets the sky.
    normal: (3, N) float32 unit world normals (0 on sky).
    pid: (N,) int32 primitive index, GROUND (-2) or SKY (-1).
    rays: (3, N) float32 world ray directions whose camera-z component is 1.
    origin: (3,) float64 camera centre; K (3, 3); pose (4, 4) camera-to-world.
    """

    height: int
    width: int
    depth: np.ndarray
    normal: np.ndarray
    pid: np.ndarray
    rays: np.ndarray
    origin: np.ndarray
    K: np.ndarray
    pose: np.ndarray
    visible: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def image(self, a: np.ndarray) -> np.ndarray:
        """A flat (N,) or planar (C, N) map as an (H, W) or (H, W, C) image."""
        if a.ndim == 1:
            return a.reshape(self.height, self.width)
        return np.moveaxis(a.reshape(-1, self.height, self.width), 0, -1)

    def range_m(self) -> np.ndarray:
        """(N,) float32 Euclidean distance to the camera centre, inf on sky."""
        r = self.rays
        return self.depth * np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])


@dataclass(frozen=True)
class Lighting:
    """Illumination of a frame (linear RGB; directions in world frame, unit length)."""

    name: str
    sun_dir: np.ndarray
    sun_rgb: np.ndarray
    sky_rgb: np.ndarray
    ground_rgb: np.ndarray
    zenith: np.ndarray
    horizon: np.ndarray
    sun_disc: float = 20.0
    shadows: bool = True
    clouds: float = 0.35
    cloud_rgb: np.ndarray = field(default_factory=lambda: np.float32([0.95, 0.95, 0.97]))
    lamps: float = 0.0  # street lamps and lit windows (night)
    headlights: float = 0.0
    exposure: float = 1.0


def _dot3(v, a: np.ndarray) -> np.ndarray:
    """v . a for a (3,) vector and planar (3, N) vectors, element-wise."""
    return np.float32(v[0]) * a[0] + np.float32(v[1]) * a[1] + np.float32(v[2]) * a[2]


def _f32(*v) -> np.ndarray:
    return np.asarray(v, np.float32)


def sun_direction(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    """Unit vector toward the sun in a z-up world (azimuth from +x toward +y)."""
    e, a = np.radians(elevation_deg), np.radians(azimuth_deg)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], np.float32)


def day_lighting(azimuth_deg: float, elevation_deg: float, pal: Palette) -> Lighting:
    """Clear-sky daylight."""
    return Lighting(
        name="day",
        sun_dir=sun_direction(elevation_deg, azimuth_deg),
        sun_rgb=_f32(2.3, 2.2, 2.0),
        sky_rgb=_f32(0.36, 0.42, 0.52),
        ground_rgb=_f32(0.16, 0.15, 0.13),
        zenith=pal.sky_zenith[0] * 1.0,
        horizon=pal.sky_horizon[0] * 1.0,
    )


def dusk_lighting(azimuth_deg: float, pal: Palette) -> Lighting:
    """Low warm sun, dim bluish ambient, orange horizon (Mid-Air's 'sunset')."""
    return Lighting(
        name="dusk",
        sun_dir=sun_direction(6.0, azimuth_deg),
        sun_rgb=_f32(1.5, 0.72, 0.32),
        sky_rgb=_f32(0.10, 0.09, 0.14),
        ground_rgb=_f32(0.05, 0.035, 0.03),
        zenith=_f32(0.06, 0.08, 0.2),
        horizon=_f32(0.95, 0.45, 0.18),
        sun_disc=14.0,
        clouds=0.45,
        cloud_rgb=_f32(0.8, 0.42, 0.3),
        exposure=1.6,
    )


def night_lighting(pal: Palette, severity: float = 1.0) -> Lighting:
    """Night: moonlight ambient, street lamps, lit windows and the ego car's headlights."""
    amb = 0.03 * (1.0 - 0.7 * severity) + 0.004
    return Lighting(
        name="night",
        sun_dir=sun_direction(40.0, 210.0),
        sun_rgb=_f32(0.0, 0.0, 0.0),
        sky_rgb=_f32(amb * 0.7, amb * 0.8, amb * 1.2),
        ground_rgb=_f32(amb * 0.3, amb * 0.3, amb * 0.3),
        zenith=_f32(0.004, 0.006, 0.016),
        horizon=_f32(0.03, 0.028, 0.035),
        shadows=False,
        clouds=0.2,
        cloud_rgb=_f32(0.02, 0.02, 0.025),
        lamps=1.0,
        headlights=1.0,
        exposure=1.0 + 2.0 * (1.0 - severity),
    )


def overcast_lighting(azimuth_deg: float, pal: Palette, severity: float = 1.0) -> Lighting:
    """Heavy cloud for rain: no direct sun, flat grey sky."""
    g = 0.75 - 0.35 * severity
    return Lighting(
        name="overcast",
        sun_dir=sun_direction(50.0, azimuth_deg),
        sun_rgb=_f32(0.0, 0.0, 0.0),
        sky_rgb=_f32(0.95, 0.97, 1.0) * g * 1.2,
        ground_rgb=_f32(0.2, 0.2, 0.2) * g,
        zenith=_f32(0.5, 0.52, 0.56) * g,
        horizon=_f32(0.72, 0.74, 0.76) * g,
        shadows=False,
        clouds=0.0,
    )


# --- pass 1: geometry ----------------------------------------------------------------------


def _rect_max(img: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """An upper bound of ``img`` over each rectangle (r0, r1, c0, c1), from a max pyramid.

    At the pyramid level where a rectangle spans at most two cells per axis, the max of those
    (up to four) cells covers it.
    """
    H, W = img.shape
    r0, r1, c0, c1 = (rects[:, i] for i in range(4))
    span = np.maximum(r1 - r0, c1 - c0)
    lev = np.ceil(np.log2(np.maximum(span, 1))).astype(np.int64)
    top = int(lev.max()) if len(lev) else 0
    size = 1 << top
    pad = np.full((-(-H // size) * size, -(-W // size) * size), -np.inf, np.float32)
    pad[:H, :W] = img
    levels = [pad]
    for _ in range(top):
        a = levels[-1]
        levels.append(np.maximum(np.maximum(a[0::2, 0::2], a[1::2, 0::2]), np.maximum(a[0::2, 1::2], a[1::2, 1::2])))
    out = np.full(len(rects), -np.inf, np.float32)
    for L in np.unique(lev):
        m = lev == L
        a = levels[L]
        ya, yb = r0[m] >> L, (r1[m] - 1) >> L
        xa, xb = c0[m] >> L, (c1[m] - 1) >> L
        out[m] = np.maximum(np.maximum(a[ya, xa], a[ya, xb]), np.maximum(a[yb, xa], a[yb, xb]))
    return out


def cast(world, pose: np.ndarray, K: np.ndarray, height: int, width: int) -> GBuffer:
    """Exact per-pixel geometry of ``world`` seen from ``pose`` with intrinsics ``K``."""
    R = pose[:3, :3].astype(np.float32)
    org = pose[:3, 3].astype(np.float64)
    cam = camera_rays(K, height, width).reshape(-1, 3)
    # Element-wise (no BLAS call: its thread pool only adds start-up cost and contention here).
    rays = np.empty((3, height * width), np.float32)
    for i in range(3):
        rays[i] = R[i, 0] * cam[:, 0] + R[i, 1] * cam[:, 1] + R[i, 2]
    N = height * width
    depth = np.full(N, np.inf, np.float32)
    pid = np.full(N, SKY, np.int32)
    prims = world.prims
    keep, rects, znear = screen_rects(world.corners, pose, K, height, width, far=world.far)
    vis = np.nonzero(keep)[0]
    vis = vis[np.argsort(znear[vis], kind="stable")]
    zero = np.zeros(3, np.float32)
    # Front to back in waves; after the first, skip primitives hidden behind what is drawn
    # (the farthest depth drawn inside their rectangle is nearer than their nearest point).
    for k, wave in enumerate(np.array_split(vis, 4) if len(vis) > 16 else [vis]):
        if len(wave) == 0:
            continue
        if k > 0:
            wave = wave[_rect_max(depth.reshape(height, width), rects[wave]) >= znear[wave]]
            if len(wave) == 0:
                continue
        pix, pr = rect_pairs(rects[wave], wave, width)
        t, _ = prims.hit(pr, zero, np.take(rays, pix, axis=1), org)
        m = t < depth[pix]
        pix, pr, t = pix[m], pr[m], t[m]
        np.minimum.at(depth, pix, t)
        win = t == depth[pix]
        pid[pix[win]] = pr[win]
    tg, ng = world.ground_hit(org, rays, t_max=depth)
    ground = tg < depth
    depth[ground] = tg[ground]
    pid[ground] = GROUND
    normal = np.zeros((3, N), np.float32)
    normal[:, ground] = ng[:, ground]
    obj = np.nonzero(pid >= 0)[0]
    if len(obj):
        _, n = prims.hit(pid[obj], zero, np.take(rays, obj, axis=1), org, normals=True)
        normal[:, obj] = n
    return GBuffer(height, width, depth, normal, pid, rays, org, np.asarray(K, np.float64), pose, vis)


def sky_radiance(dirs: np.ndarray, light: Lighting, seed: int, focal_px: float, origin) -> np.ndarray:
    """(3, N) radiance of the sky along world directions ``dirs`` (3, N), any length."""
    dn = dirs / np.sqrt(dirs[0] * dirs[0] + dirs[1] * dirs[1] + dirs[2] * dirs[2])
    e = np.clip(dn[2], 0.0, 1.0)
    mix = 1.0 - (1.0 - e) ** 3
    col = light.horizon[:, None] * (1 - mix) + light.zenith[:, None] * mix
    cosg = np.clip(_dot3(light.sun_dir, dn), 0.0, 1.0)
    if light.sun_rgb.max() > 0:
        col = col + light.sun_rgb[:, None] * (0.03 * cosg**8 + 0.5 * light.sun_disc * (cosg > 0.9995))
    if light.clouds > 0:
        up = np.nonzero(dn[2] > 0.015)[0]
        if len(up):
            dz = dn[2, up]
            s = 1500.0 / dz  # a cloud layer 1.5 km up
            cx = (origin[0] + dn[0, up] * s) / 900.0
            cy = (origin[1] + dn[1, up] * s) / 900.0
            fp = s / focal_px / dz / 900.0
            c = fbm2(cx, cy, seed + 5, octaves=5, footprint=fp)
            cover = np.clip((c - (0.62 - 0.35 * light.clouds)) / 0.18, 0, 1) * np.clip(dz / 0.08, 0, 1)
            col[:, up] = col[:, up] * (1 - cover) + light.cloud_rgb[:, None] * (cover * (0.85 + 0.3 * c))
    return col.astype(np.float32)


def _shadow(world, gb: GBuffer, hit_idx: np.ndarray, p: np.ndarray, n: np.ndarray, pid: np.ndarray,
            light: Lighting, max_range: float = 120.0) -> np.ndarray:
    """(M,) 1 where the sun is visible from the hit points ``p`` (3, M; relative to the camera).

    hit_idx: flat pixel index of each point. Receivers beyond ``max_range`` are left lit
    (a shadow there spans less than a pixel at the resolutions used).
    """
    L = light.sun_dir.astype(np.float32)
    M = p.shape[1]
    lit = np.ones(M, np.float32)
    prims = world.prims
    H, W = gb.height, gb.width
    c, r = world.bound_c, world.bound_r
    corners = world.corners
    # Shadow volume of each primitive: its box and that box pushed down along -L to the floor.
    drop = np.maximum(corners[..., 2] - world.ground_floor, 0.0) / max(float(L[2]), 0.1)
    low = corners - drop[..., None] * L.astype(np.float64)
    keep, rects, znear = screen_rects(np.concatenate([corners, low], axis=1), gb.pose, gb.K, H, W, far=max_range)
    ids = np.nonzero(keep)[0]
    if len(ids) == 0:
        return lit
    where = np.full(H * W, -1, np.int64)
    sunny = (_dot3(L, n) > 0) & (gb.depth[hit_idx] < max_range)
    where[hit_idx[sunny]] = np.nonzero(sunny)[0]
    org = gb.origin
    cl = (c - org).astype(np.float32).T  # (3, P)
    area = (rects[ids, 1] - rects[ids, 0]) * (rects[ids, 3] - rects[ids, 2])
    # Chunks of primitives keep the pair arrays to a few million entries.
    cuts = np.searchsorted(np.cumsum(area), np.arange(1, int(area.sum()) // 2_000_000 + 1) * 2_000_000)
    for chunk in np.split(ids, np.unique(np.clip(cuts, 0, len(ids)))):
        if len(chunk) == 0:
            continue
        pix, pr = rect_pairs(rects[chunk], chunk, W)
        j = where[pix]
        ok = j >= 0
        j, pr = j[ok], pr[ok]
        ok = pid[j] != pr
        j, pr = j[ok], pr[ok]
        if len(j) == 0:
            continue
        q = np.take(p, j, axis=1) - np.take(cl, pr, axis=1)
        along = _dot3(L, q)
        perp2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] - along * along
        rr = r[pr].astype(np.float32)
        ok = (along < rr) & (perp2 < rr * rr)
        j, pr = j[ok], pr[ok]
        if len(j) == 0:
            continue
        o = np.take(p, j, axis=1) + np.take(n, j, axis=1) * np.float32(0.02)
        t, _ = prims.hit(pr, o, np.broadcast_to(L[:, None], o.shape), org, eps=1e-3)
        lit[j[np.isfinite(t)]] = 0.0
    return lit


def shade(world, gb: GBuffer, light: Lighting, pal: Palette, seed: int) -> tuple[np.ndarray, dict]:
    """Linear radiance (3, N) float32 of a geometry buffer, and aux maps (albedo (3, N))."""
    N = gb.height * gb.width
    out = np.zeros((3, N), np.float32)
    albedo_full = np.zeros((3, N), np.float32)
    hit = gb.pid != SKY
    fx = float(gb.K[0, 0])
    if not hit.all():
        out[:, ~hit] = sky_radiance(gb.rays[:, ~hit], light, seed, fx, gb.origin)
    if not hit.any():
        return out, {"albedo": albedo_full}
    hit_idx = np.nonzero(hit)[0]
    d = gb.rays[:, hit_idx]
    z = gb.depth[hit_idx]
    n = gb.normal[:, hit_idx]
    pid = gb.pid[hit_idx]
    p_rel = d * z  # relative to the camera centre
    p = p_rel + gb.origin.astype(np.float32)[:, None]
    dlen = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    rng = z * dlen
    cosi = np.abs(n[0] * d[0] + n[1] * d[1] + n[2] * d[2]) / dlen
    footprint = (rng / fx / np.sqrt(np.maximum(cosi, 0.05))).astype(np.float32)
    M = len(z)
    albedo = np.zeros((3, M), np.float32)
    emit = np.zeros(M, np.float32)
    g = pid == GROUND
    if g.any():
        albedo[:, g] = world.ground_albedo(p[:, g], n[:, g], footprint[g], pal)
    if not g.all():
        prims = world.prims
        oi = np.nonzero(~g)[0]
        kinds = _KIND_OF_MAT[prims.material[pid[oi]]]
        T = prims.table
        for kind in np.unique(kinds):
            sel = oi[kinds == kind]
            sp = pid[sel]
            info = SurfaceInfo(
                p=p[:, sel], n=n[:, sel], footprint=footprint[sel], center=T[0:3, sp], size=T[3:6, sp],
                cos=T[6, sp], sin=T[7, sp], variant=prims.variant[sp], pid=sp,
            )
            albedo[:, sel], emit[sel] = texture(int(kind), info, pal, world.seed)
    # Direct sun with exact shadows, hemispheric ambient.
    L = light.sun_dir
    irr = light.sky_rgb[:, None] * (0.5 + 0.5 * n[2]) + light.ground_rgb[:, None] * (0.5 - 0.5 * n[2])
    if light.sun_rgb.max() > 0:
        ndl = np.clip(_dot3(L, n), 0.0, None)
        if light.shadows:
            ndl = ndl * _shadow(world, gb, hit_idx, p_rel, n, pid, light)
        irr = irr + light.sun_rgb[:, None] * ndl
    if light.headlights > 0:
        # Low-beam headlights: a cone aimed slightly below the optical axis, 1/r^2 falloff.
        aim = gb.pose[:3, 2] + 0.12 * gb.pose[:3, 1]
        aim = (aim / np.linalg.norm(aim)).astype(np.float32)
        dn = d / dlen
        cone = np.clip((_dot3(aim, dn) - 0.86) / 0.1, 0, 1) ** 1.5
        fall = 1.0 / (1.0 + (rng / 9.0) ** 2)
        head = light.headlights * 4.0 * cone * fall * np.clip(-(n[0] * dn[0] + n[1] * dn[1] + n[2] * dn[2]), 0, 1)
        irr = irr + np.float32([1.0, 0.95, 0.85])[:, None] * head
    if light.lamps > 0 and len(world.lamps):
        lamps = (world.lamps - gb.origin).astype(np.float32)
        for lp in lamps[np.linalg.norm(lamps, axis=1) < 90.0]:
            v = lp[:, None] - p_rel
            dist2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
            ndv = np.clip((n[0] * v[0] + n[1] * v[1] + n[2] * v[2]) / np.sqrt(dist2 + 1e-6), 0, None)
            irr = irr + np.float32([1.0, 0.78, 0.45])[:, None] * (light.lamps * 14.0 * ndv / (1.0 + dist2))
    rad = albedo * irr
    if light.lamps > 0:
        rad = rad + np.float32([1.2, 0.9, 0.55])[:, None] * (emit * light.lamps)
    out[:, hit_idx] = rad
    albedo_full[:, hit_idx] = albedo
    return out, {"albedo": albedo_full}


def tonemap(radiance: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """Linear radiance to display-linear [0, 1) with a soft shoulder: 1 - exp(-k x)."""
    return (1.0 - np.exp(-1.25 * exposure * radiance)).astype(np.float32)
