"""Analytic primitives of the synthetic world and their exact ray intersections.

Kinds: yaw-oriented boxes, vertical capped cylinders, vertical ellipsoids (spheres when all
radii agree) and vertical cones (apex up). Rays are stored planar ("structure of arrays",
which numpy handles an order of magnitude faster than strided columns): every intersection
takes ray origins ``o`` ((3,) or (3, N)) and directions ``d`` ((3, N), any length) and returns
the ray parameter ``t`` ((N,), inf where the ray misses; hits with t <= ``eps`` are ignored)
and, on request, unit outward normals (3, N). Directions need not be unit: with camera rays
whose camera-z is 1, ``t`` is z-depth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

BOX, CYLINDER, ELLIPSOID, CONE = 0, 1, 2, 3
KIND_NAMES = {BOX: "box", CYLINDER: "cylinder", ELLIPSOID: "ellipsoid", CONE: "cone"}
_INF = np.float32(np.inf)


def _split(o, d):
    o = np.asarray(o, np.float32)
    return o[0], o[1], o[2], d[0], d[1], d[2]


def _cols(a):
    """Rows of a (3,) or (3, M) parameter array (or a 3-tuple) as float32."""
    if isinstance(a, tuple):
        return a
    a = np.asarray(a, np.float32)
    return a[0], a[1], a[2]


def hit_box(o, d, center, half, yaw, eps=1e-4, normals=False):
    """Ray vs box of half extents ``half`` rotated by ``yaw`` about z around ``center``.

    Parameters are (3,)/scalar for one box or (3, M)/(M,) (or 3-tuples) for one box per ray.
    """
    ox, oy, oz, dx, dy, dz = _split(o, d)
    if isinstance(yaw, tuple):  # (cos, sin) already
        c, s = yaw
    else:
        yaw = np.asarray(yaw, np.float64)
        c, s = np.cos(yaw).astype(np.float32), np.sin(yaw).astype(np.float32)
    cx, cy, cz = _cols(center)
    hx, hy, hz = _cols(half)
    px, py, pz = ox - cx, oy - cy, oz - cz
    lx, ly = c * px + s * py, c * py - s * px
    ldx, ldy = c * dx + s * dy, c * dy - s * dx
    with np.errstate(divide="ignore", invalid="ignore"):
        ix, iy, iz = 1.0 / ldx, 1.0 / ldy, 1.0 / dz
        ax, bx = (-hx - lx) * ix, (hx - lx) * ix
        ay, by = (-hy - ly) * iy, (hy - ly) * iy
        az, bz = (-hz - pz) * iz, (hz - pz) * iz
    nx, fx = np.minimum(ax, bx), np.maximum(ax, bx)
    ny, fy = np.minimum(ay, by), np.maximum(ay, by)
    nz, fz = np.minimum(az, bz), np.maximum(az, bz)
    tn = np.maximum(np.maximum(nx, ny), nz)
    tf = np.minimum(np.minimum(fx, fy), fz)
    ok = (tn <= tf) & (tn > eps)
    t = np.where(ok, tn, _INF)
    if not normals:
        return t, None
    n = np.zeros(d.shape, np.float32)
    on_x = tn == nx
    on_y = (tn == ny) & ~on_x
    on_z = ~(on_x | on_y)
    sx = -np.sign(ldx)
    sy = -np.sign(ldy)
    # Local normal (sx, 0, 0) or (0, sy, 0) rotated back by +yaw; z faces stay vertical.
    n[0] = np.where(on_x, c * sx, np.where(on_y, -s * sy, 0.0))
    n[1] = np.where(on_x, s * sx, np.where(on_y, c * sy, 0.0))
    n[2] = np.where(on_z, -np.sign(dz), 0.0)
    return t, n


def hit_cylinder(o, d, base, radius, height, eps=1e-4, normals=False):
    """Ray vs vertical cylinder standing on ``base`` (x, y, z0), closed by a top cap."""
    ox, oy, oz, dx, dy, dz = _split(o, d)
    bx, by, bz = _cols(base)
    px, py, pz = ox - bx, oy - by, oz - bz
    r, h = np.asarray(radius, np.float32), np.asarray(height, np.float32)
    a = dx * dx + dy * dy
    b = px * dx + py * dy
    cc = px * px + py * py - r * r
    disc = b * b - a * cc
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        zs = pz + ts * dz
        side_ok = (disc >= 0) & (a > 0) & (ts > eps) & (zs >= 0) & (zs <= h)
        tt = (h - pz) / dz
        qx, qy = px + tt * dx, py + tt * dy
        top_ok = (dz < 0) & (tt > eps) & (qx * qx + qy * qy <= r * r)
    t_side = np.where(side_ok, ts, _INF)
    t_top = np.where(top_ok, tt, _INF)
    t = np.minimum(t_side, t_top)
    if not normals:
        return t, None
    n = np.zeros(d.shape, np.float32)
    side = t_side <= t_top
    tt_side = np.where(side, t_side, 0.0)
    n[0] = np.where(side, (px + tt_side * dx) / r, 0.0)
    n[1] = np.where(side, (py + tt_side * dy) / r, 0.0)
    n[2] = np.where(side, 0.0, 1.0)
    return t, n


def hit_ellipsoid(o, d, center, radius, radius_z, eps=1e-4, normals=False):
    """Ray vs vertical ellipsoid with horizontal radius ``radius`` and vertical ``radius_z``."""
    ox, oy, oz, dx, dy, dz = _split(o, d)
    r = np.asarray(radius, np.float32)
    k = r / np.asarray(radius_z, np.float32)
    cx, cy, cz = _cols(center)
    px, py = ox - cx, oy - cy
    pz = (oz - cz) * k
    dzs = dz * k
    a = dx * dx + dy * dy + dzs * dzs
    b = px * dx + py * dy + pz * dzs
    cc = px * px + py * py + pz * pz - r * r
    disc = b * b - a * cc
    with np.errstate(invalid="ignore"):
        t0 = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    t = np.where((disc >= 0) & (t0 > eps), t0, _INF)
    if not normals:
        return t, None
    tt = np.where(np.isfinite(t), t, 0.0)
    n = np.stack([px + tt * dx, py + tt * dy, (pz + tt * dzs) * k]).astype(np.float32)
    n /= np.maximum(np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]), 1e-12)
    return t, n


def hit_cone(o, d, base, radius, height, eps=1e-4, normals=False):
    """Ray vs vertical cone with base disc at ``base`` (x, y, z0) and apex ``height`` above it."""
    ox, oy, oz, dx, dy, dz = _split(o, d)
    h = np.asarray(height, np.float32)
    k2 = (np.asarray(radius, np.float32) / h) ** 2
    bx, by, bz = _cols(base)
    qx, qy, qz = ox - bx, oy - by, oz - bz - h
    a = dx * dx + dy * dy - k2 * dz * dz
    b = qx * dx + qy * dy - k2 * qz * dz
    cc = qx * qx + qy * qy - k2 * qz * qz
    disc = b * b - a * cc
    sq = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        r1 = (-b - sq) / a
        r2 = (-b + sq) / a
    lo, hi = np.minimum(r1, r2), np.maximum(r1, r2)
    t = np.full(np.shape(lo), _INF, np.float32)
    for root in (hi, lo):  # the smaller valid root wins, so it is written last
        z = qz + root * dz
        ok = (disc >= 0) & np.isfinite(root) & (root > eps) & (z <= 0) & (z >= -h)
        t = np.where(ok & (root < t), root, t)
    if not normals:
        return t, None
    tt = np.where(np.isfinite(t), t, 0.0)
    n = np.stack([qx + tt * dx, qy + tt * dy, -k2 * (qz + tt * dz)]).astype(np.float32)
    n /= np.maximum(np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]), 1e-12)
    return t, n


@dataclass
class Primitives:
    """Growable table of object primitives (one row each), plus per-row labels.

    center: box centre, cylinder/cone base centre, ellipsoid centre (world, metres).
    size: box half extents; cylinder (r, h, 0); ellipsoid (r, r, rz); cone (r, h, 0).
    material: index into the world's material table; variant: per-object random in [0, 1)
    (colour variation, lit windows); instance: > 0 for countable objects (cars) else 0;
    label: semantic class id (see ``LABELS`` in the world modules).
    """

    kind: list = field(default_factory=list)
    center: list = field(default_factory=list)
    size: list = field(default_factory=list)
    yaw: list = field(default_factory=list)
    material: list = field(default_factory=list)
    variant: list = field(default_factory=list)
    instance: list = field(default_factory=list)
    label: list = field(default_factory=list)

    def add(self, kind, center, size, *, yaw=0.0, material=0, variant=0.0, instance=0, label=0):
        """Append one primitive (see the class docstring for the fields)."""
        self.kind.append(kind)
        self.center.append(tuple(float(v) for v in center))
        self.size.append(tuple(float(v) for v in size))
        self.yaw.append(float(yaw))
        self.material.append(int(material))
        self.variant.append(float(variant))
        self.instance.append(int(instance))
        self.label.append(int(label))

    def freeze(self) -> PrimitiveArrays:
        """The table as arrays."""
        return PrimitiveArrays(
            kind=np.asarray(self.kind, np.int8),
            center=np.asarray(self.center, np.float64).reshape(-1, 3),
            size=np.asarray(self.size, np.float64).reshape(-1, 3),
            yaw=np.asarray(self.yaw, np.float64),
            material=np.asarray(self.material, np.int32),
            variant=np.asarray(self.variant, np.float32),
            instance=np.asarray(self.instance, np.int32),
            label=np.asarray(self.label, np.int16),
        )


@dataclass(frozen=True)
class PrimitiveArrays:
    """The frozen primitive table (see :class:`Primitives`) with bounding spheres."""

    kind: np.ndarray
    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    material: np.ndarray
    variant: np.ndarray
    instance: np.ndarray
    label: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounding spheres: centres (P, 3) and radii (P,)."""
        c = self.center.copy()
        r = np.zeros(len(self))
        box = self.kind == BOX
        r[box] = np.linalg.norm(self.size[box], axis=1)
        for kind in (CYLINDER, CONE):
            m = self.kind == kind
            c[m, 2] += self.size[m, 1] / 2
            r[m] = np.hypot(self.size[m, 0], self.size[m, 1] / 2)
        m = self.kind == ELLIPSOID
        r[m] = np.maximum(self.size[m, 0], self.size[m, 2])
        return c, r

    def corners(self) -> np.ndarray:
        """(P, 8, 3) corners of each primitive's (oriented) bounding box, world frame."""
        P = len(self)
        sx = np.array([-1, -1, -1, -1, 1, 1, 1, 1], float)
        sy = np.array([-1, -1, 1, 1, -1, -1, 1, 1], float)
        sz = np.array([-1, 1, -1, 1, -1, 1, -1, 1], float)
        half = np.zeros((P, 3))
        mid = self.center.copy()
        box = self.kind == BOX
        half[box] = self.size[box]
        for kind in (CYLINDER, CONE):
            m = self.kind == kind
            half[m] = np.stack([self.size[m, 0], self.size[m, 0], self.size[m, 1] / 2], axis=1)
            mid[m, 2] += self.size[m, 1] / 2
        m = self.kind == ELLIPSOID
        half[m] = self.size[m]
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        lx = sx[None, :] * half[:, 0:1]
        ly = sy[None, :] * half[:, 1:2]
        out = np.empty((P, 8, 3))
        out[..., 0] = mid[:, 0:1] + c[:, None] * lx - s[:, None] * ly
        out[..., 1] = mid[:, 1:2] + s[:, None] * lx + c[:, None] * ly
        out[..., 2] = mid[:, 2:3] + sz[None, :] * half[:, 2:3]
        return out

    @property
    def table(self) -> np.ndarray:
        """(8, P) float32 rows cx, cy, cz, s0, s1, s2, cos(yaw), sin(yaw) (cached)."""
        t = self.__dict__.get("_table")
        if t is None:
            t = np.concatenate(
                [self.center.T, self.size.T, np.cos(self.yaw)[None], np.sin(self.yaw)[None]]
            ).astype(np.float32)
            object.__setattr__(self, "_table", t)
        return t

    def hit(self, idx: np.ndarray, o, d, shift: np.ndarray, *, normals=False, eps=1e-4):
        """Intersect ray k with primitive ``idx[k]`` in a frame whose origin is world ``shift``.

        idx: (M,) primitive indices; o: (3,) or (3, M); d: (3, M). Returns t (M,), normals (3, M).
        """
        idx = np.asarray(idx)
        M = len(idx)
        o = np.asarray(o, np.float32)
        sh = np.asarray(shift, np.float32)
        kinds = self.kind[idx]
        counts = np.bincount(kinds, minlength=4)
        single = int(np.argmax(counts)) if counts.max() == M else None
        t = np.full(M, _INF) if single is None else None
        n = (np.zeros((3, M), np.float32) if normals else None) if single is None else None
        for kind in np.nonzero(counts)[0]:
            if single is not None:
                sel, j, oo, dd = slice(None), idx, o, d
            else:
                sel = np.nonzero(kinds == kind)[0]
                j, dd = idx[sel], d[:, sel]
                oo = o if o.ndim == 1 else o[:, sel]
            T = np.take(self.table, j, axis=1)
            c = (T[0] - sh[0], T[1] - sh[1], T[2] - sh[2])
            if kind == BOX:
                tk, nk = hit_box(oo, dd, c, (T[3], T[4], T[5]), (T[6], T[7]), eps=eps, normals=normals)
            elif kind == CYLINDER:
                tk, nk = hit_cylinder(oo, dd, c, T[3], T[4], eps=eps, normals=normals)
            elif kind == ELLIPSOID:
                tk, nk = hit_ellipsoid(oo, dd, c, T[3], T[5], eps=eps, normals=normals)
            else:
                tk, nk = hit_cone(oo, dd, c, T[3], T[4], eps=eps, normals=normals)
            if single is not None:
                return tk, nk
            t[sel] = tk
            if normals:
                n[:, sel] = nk
        return t, n


def sphere_corners(centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(P, 8, 3) corners of the axis-aligned cubes bounding spheres."""
    sx = np.array([-1, -1, -1, -1, 1, 1, 1, 1], float)
    sy = np.array([-1, -1, 1, 1, -1, -1, 1, 1], float)
    sz = np.array([-1, 1, -1, 1, -1, 1, -1, 1], float)
    signs = np.stack([sx, sy, sz], axis=1)
    return centers[:, None, :] + signs[None, :, :] * radii[:, None, None]


_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])


def screen_rects(
    corners: np.ndarray, pose: np.ndarray, K: np.ndarray, height: int, width: int,
    *, near: float = 0.05, far: float = np.inf,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Conservative pixel rectangles of convex hexahedra seen from ``pose`` (camera-to-world).

    corners: (P, V, 3) world points whose convex hull bounds each object; with V = 8 they are
    box corners indexed as in :meth:`PrimitiveArrays.corners`. Each hull is clipped to z >= near (its 12 edges cut by the
    near plane add vertices); the rectangle holds the projection of what is left. Returns
    keep (P,) bool (in front, nearer than ``far``, on screen), rects (P, 4) int
    (r0, r1, c0, c1; r1, c1 exclusive) and the nearest camera z of each hull (P,).
    """
    R, tc = pose[:3, :3], pose[:3, 3]
    P, V = corners.shape[:2]
    keep = np.zeros(P, bool)
    rects_all = np.zeros((P, 4), np.int64)
    znear_all = np.full(P, np.inf)
    if P == 0:
        return keep, rects_all, znear_all
    # Cheap pre-cull on the hulls' bounding spheres: behind the camera, too far, outside the
    # horizontal field of view.
    mid = corners.mean(axis=1)
    rad = np.sqrt(((corners - mid[:, None, :]) ** 2).sum(-1)).max(axis=1)
    mc = np.einsum("pi,ij->pj", mid - tc, R)
    half_fov = np.arctan2(max(K[0, 2], width - K[0, 2]), K[0, 0])
    cf, sf = np.cos(half_fov), np.sin(half_fov)
    lateral = np.abs(mc[:, 0]) * cf - mc[:, 2] * sf  # signed distance outside the side planes
    cand = np.nonzero((mc[:, 2] + rad > near) & (mc[:, 2] - rad < far) & (lateral < rad))[0]
    if len(cand) == 0:
        return keep, rects_all, znear_all
    pts = np.einsum("pvi,ij->pvj", corners[cand] - tc, R)  # camera frame (x right, y down, z forward)
    if V == 8:
        ea, eb = _EDGES[:, 0], _EDGES[:, 1]
    else:  # any convex point set: every segment lies in the hull, so clip them all
        ea, eb = np.triu_indices(V, 1)
    za, zb = pts[:, ea, 2], pts[:, eb, 2]
    cross = (za - near) * (zb - near) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(cross, (near - za) / np.where(cross, zb - za, 1.0), 0.0)
    xi = pts[:, ea, :] + s[..., None] * (pts[:, eb, :] - pts[:, ea, :])  # (P, 12, 3)
    all_pts = np.concatenate([pts, xi], axis=1)
    valid = np.concatenate([pts[:, :, 2] >= near, cross], axis=1)
    z = np.where(valid, all_pts[..., 2], 1.0)
    u = K[0, 0] * all_pts[..., 0] / z + K[0, 2]
    v = K[1, 1] * all_pts[..., 1] / z + K[1, 2]
    big = 1e9
    umin = np.where(valid, u, big).min(axis=1)
    umax = np.where(valid, u, -big).max(axis=1)
    vmin = np.where(valid, v, big).min(axis=1)
    vmax = np.where(valid, v, -big).max(axis=1)
    znear = np.where(valid, z, np.inf).min(axis=1)
    c0 = np.clip(np.floor(umin), 0, width).astype(np.int64)
    c1 = np.clip(np.ceil(umax) + 1, 0, width).astype(np.int64)
    r0 = np.clip(np.floor(vmin), 0, height).astype(np.int64)
    r1 = np.clip(np.ceil(vmax) + 1, 0, height).astype(np.int64)
    keep[cand] = valid.any(axis=1) & (znear < far) & (c1 > c0) & (r1 > r0)
    rects_all[cand] = np.stack([r0, r1, c0, c1], axis=1)
    znear_all[cand] = znear
    return keep, rects_all, znear_all


def rect_pairs(rects: np.ndarray, ids: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """All (flat pixel index, id) pairs covered by the rectangles ``rects[k]`` of ``ids[k]``.

    Built row by row with repeats only (no integer division): pixel = row * width + col.
    """
    r0, r1, c0, c1 = (rects[:, i].astype(np.int32) for i in range(4))
    h, w = r1 - r0, c1 - c0
    nrows = int(h.sum())
    if nrows == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.int32)
    rk = np.repeat(np.arange(len(ids), dtype=np.int32), h)  # rect of each (rect, row)
    row = r0[rk] + (np.arange(nrows, dtype=np.int32) - np.repeat(np.cumsum(h) - h, h))
    base = row * np.int32(width) + c0[rk]
    wr = w[rk]
    total = int(wr.sum())
    if total == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.int32)
    start = np.cumsum(wr) - wr
    pix = np.repeat(base - start, wr) + np.arange(total, dtype=np.int32)
    return pix, np.repeat(np.asarray(ids, np.int32)[rk], wr)
