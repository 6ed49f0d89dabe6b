"""The driving world: a gently curving road through urban, suburban and rural stretches.

The ground is the plane z = 0 (ENU: x east along the road, y north, z up). The road, lane
marks, parking strips, curbs and sidewalks are painted on it as a function of the lateral
offset from the road centre line y_c(x) (a sum of two sinusoids), so curves cost nothing to
ray-cast. Buildings, cars (three boxes each), street lamps, signs, utility poles, hedges and
trees (trunk + ellipsoid or cone crown) are analytic primitives. Everything is a pure
function of the seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dsdtool.data.synth.geometry import R_VEHICLE_CAM, euler_zyx, intrinsics, make_pose
from dsdtool.data.synth.materials import MAT, Palette, pick
from dsdtool.data.synth.noise import fbm2, hash01, value2
from dsdtool.data.synth.primitives import BOX, CONE, CYLINDER, ELLIPSOID, Primitives

# Semantic labels (also used for extras["label"]; 0 = sky).
LABELS = {
    "sky": 0, "road": 1, "sidewalk": 2, "building": 3, "car": 4, "pole": 5, "vegetation": 6,
    "terrain": 7, "sign": 8, "wall": 9,
}
URBAN, SUBURBAN, RURAL = 0, 1, 2


@dataclass(frozen=True)
class CameraRig:
    """Where the camera sits on the vehicle and its normalised intrinsics.

    fx = fy = fx_ratio * W (square pixels), cx = (W - 1) / 2, cy = cy_ratio * (H - 1); the
    camera is ``forward_m`` ahead of and ``height_m`` above the vehicle origin (on the ground),
    its optical axis pitched by ``pitch_deg`` (negative = looking down). ``baseline_m``: the
    right camera of the stereo pair sits that far along the camera's +x.
    """

    name: str = "kitti"
    height_m: float = 1.65
    pitch_deg: float = 0.0
    fx_ratio: float = 0.58
    cy_ratio: float = 0.5
    baseline_m: float = 0.54
    forward_m: float = 0.0

    def K(self, height: int, width: int) -> np.ndarray:
        """(3, 3) intrinsics at an image size (pixel centres at integer coordinates)."""
        f = self.fx_ratio * width
        return intrinsics(f, f, (width - 1) / 2.0, self.cy_ratio * (height - 1))

    def vehicle_to_cam(self) -> np.ndarray:
        """(4, 4) camera-to-vehicle pose (vehicle frame: forward, left, up)."""
        # Ry(+a) in the (fwd, left, up) frame tips the forward axis down by a.
        R = euler_zyx(0.0, -np.radians(self.pitch_deg), 0.0) @ R_VEHICLE_CAM
        return make_pose(R, (self.forward_m, 0.0, self.height_m))


# KITTI's colour pair: fx = 0.58 W (Monodepth2's normalised K), 1.65 m high, 0.54 m baseline.
KITTI_RIG = CameraRig()
# Cityscapes: fx = 2262.5 px at 2048 px wide, 1.22 m high, 0.209 m baseline, 0.038 rad down.
CITYSCAPES_RIG = CameraRig(name="cityscapes", height_m=1.22, pitch_deg=-2.18, fx_ratio=1.105, baseline_m=0.209313, forward_m=1.7)
# DDAD CAMERA_01: fx = 2167.7 px at 1936 px wide, ~1.36 m high, 1.65 m ahead of the rear axle.
DDAD_RIG = CameraRig(name="ddad", height_m=1.36, pitch_deg=0.0, fx_ratio=1.12, baseline_m=0.5, forward_m=1.65)
# The other-camera domain: a van-mounted wide-angle camera looking slightly down.
DOMAIN_RIG = CameraRig(name="domain", height_m=2.25, pitch_deg=-4.0, fx_ratio=0.42, cy_ratio=0.46, baseline_m=0.40)


def graded_rig(base: CameraRig, severity: float) -> CameraRig:
    """The rig ``severity`` of the way from ``base`` to :data:`DOMAIN_RIG` (1 gives DOMAIN_RIG itself)."""
    if severity >= 1.0:
        return DOMAIN_RIG
    t = float(severity)

    def mix(name: str) -> float:
        return (1.0 - t) * getattr(base, name) + t * getattr(DOMAIN_RIG, name)

    return CameraRig(name=f"domain_s{t:g}", height_m=mix("height_m"), pitch_deg=mix("pitch_deg"),
                     fx_ratio=mix("fx_ratio"), cy_ratio=mix("cy_ratio"), baseline_m=mix("baseline_m"),
                     forward_m=mix("forward_m"))


RIGS = {r.name: r for r in (KITTI_RIG, CITYSCAPES_RIG, DDAD_RIG, DOMAIN_RIG)}


@dataclass(frozen=True)
class Road:
    """Road cross-section and centre line y_c(x) = a1 sin(w1 x + p1) + a2 sin(w2 x + p2)."""

    lanes_per_dir: int
    lane_w: float
    parking_w: float
    sidewalk_w: float
    a1: float
    w1: float
    p1: float
    a2: float
    w2: float
    p2: float

    @property
    def half_drive(self) -> float:
        return self.lanes_per_dir * self.lane_w

    @property
    def half_road(self) -> float:
        return self.half_drive + self.parking_w

    def centre(self, x):
        """y of the road centre line at x (m)."""
        return self.a1 * np.sin(self.w1 * x + self.p1) + self.a2 * np.sin(self.w2 * x + self.p2)

    def slope(self, x):
        """dy_c/dx of the centre line at x."""
        return self.a1 * self.w1 * np.cos(self.w1 * x + self.p1) + self.a2 * self.w2 * np.cos(self.w2 * x + self.p2)

    def ego_lat(self) -> float:
        """Lateral offset of the ego lane centre (right-hand traffic: y < 0 is the right side)."""
        return -(self.half_drive - self.lane_w / 2)


class DrivingWorld:
    """A procedurally generated road scene (see the module docstring)."""

    kind = "driving"
    # The world axes in east-north-up (for OXTS / GPS): the driving world is ENU itself.
    fog_scale = 1.0  # default fog strength relative to the driving world
    R_enu = np.eye(3)

    def __init__(self, seed: int, length_m: float = 150.0):
        self.seed = int(seed)
        self.length_m = float(length_m)
        rng = np.random.default_rng([self.seed, 7001])
        lanes = int(rng.choice([1, 1, 2]))
        self.road = Road(
            lanes_per_dir=lanes,
            lane_w=float(rng.uniform(3.2, 3.7)),
            parking_w=float(rng.choice([0.0, 2.2, 2.4])) if lanes == 1 else float(rng.choice([0.0, 2.3])),
            sidewalk_w=float(rng.uniform(2.0, 4.0)),
            a1=float(rng.uniform(0.0, 9.0)), w1=2 * np.pi / float(rng.uniform(250, 500)), p1=float(rng.uniform(0, 2 * np.pi)),
            a2=float(rng.uniform(0.0, 2.0)), w2=2 * np.pi / float(rng.uniform(80, 160)), p2=float(rng.uniform(0, 2 * np.pi)),
        )
        self.x_min, self.x_max = -60.0, self.length_m + 260.0
        self.y_half = 300.0
        self.far = 420.0
        self.ground_floor = 0.0
        self.sun_azimuth = float(rng.uniform(0, 360))
        self.sun_elevation = float(rng.uniform(28, 62))
        # Stretches of 40-90 m, each urban, suburban or rural.
        bounds = [self.x_min]
        while bounds[-1] < self.x_max:
            bounds.append(bounds[-1] + float(rng.uniform(40, 90)))
        self.seg_x = np.asarray(bounds[:-1])
        self.seg_end = np.asarray(bounds[1:])
        bias = rng.dirichlet([1.5, 1.5, 1.0])
        self.seg_type = rng.choice([URBAN, SUBURBAN, RURAL], size=len(self.seg_x), p=bias)
        prims = Primitives()
        lamps: list[tuple[float, float, float]] = []
        self._populate(rng, prims, lamps)
        self.prims = prims.freeze()
        self.bound_c, self.bound_r = self.prims.bounds()
        self.corners = self.prims.corners()
        self.lamps = np.asarray(lamps, np.float64).reshape(-1, 3)

    # --- layout -------------------------------------------------------------------------

    def _frame(self, x: float, lat: float) -> tuple[float, float, float]:
        """World (x, y) and road heading at arc position ~x and lateral offset ``lat``."""
        yaw = float(np.arctan(self.road.slope(x)))
        # Offset perpendicular to the centre line.
        return x - lat * np.sin(yaw), float(self.road.centre(x)) + lat * np.cos(yaw), yaw

    def seg_at(self, x) -> np.ndarray:
        """Stretch type (URBAN, SUBURBAN, RURAL) at arc position x."""
        i = np.clip(np.searchsorted(self.seg_x, x, side="right") - 1, 0, len(self.seg_x) - 1)
        return self.seg_type[i]

    def _populate(self, rng, prims: Primitives, lamps: list) -> None:
        place = _Placer(self, rng, prims, lamps)
        for x0, x1, kind in zip(self.seg_x, self.seg_end, self.seg_type, strict=True):
            place.roadside(x0, x1, kind)
            place.furniture(x0, x1, kind)
            place.traffic(x0, x1, kind)

    # --- ground ----------------------------------------------------------------------------

    def ground_hit(self, o, d, t_max=None):
        """Ray parameter (N,) and normals (3, N) of the finite ground plane z = 0 (inf off it).

        o: (3,) ray origin; d: (3, N) directions.
        """
        dz = d[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(dz < -1e-7, -np.float32(o[2]) / dz, np.inf).astype(np.float32)
        x = np.float32(o[0]) + t * d[0]
        y = np.float32(o[1]) + t * d[1]
        t[~((x > self.x_min) & (x < self.x_max) & (np.abs(y) < self.y_half))] = np.inf
        n = np.zeros(d.shape, np.float32)
        n[2] = 1.0
        return t, n

    def ground_labels(self, p: np.ndarray) -> np.ndarray:
        """Semantic label (N,) of ground points p (3, N): road, sidewalk or terrain."""
        a = np.abs(p[1] - self.road.centre(p[0]))
        out = np.full(p.shape[1], LABELS["terrain"], np.int16)
        out[a < self.road.half_road + 0.25 + self.road.sidewalk_w] = LABELS["sidewalk"]
        out[a < self.road.half_road] = LABELS["road"]
        return out

    def ground_albedo(self, p: np.ndarray, n: np.ndarray, fp: np.ndarray, pal: Palette) -> np.ndarray:
        """Albedo (3, N) of the painted ground at world points ``p`` (3, N)."""
        road = self.road
        x, y = p[0], p[1]
        lat = (y - road.centre(x)).astype(np.float32)
        a = np.abs(lat)
        seed = self.seed
        fine = fbm2(x * 2.0, y * 2.0, seed + 1, octaves=3, footprint=fp * 2.0)
        coarse = fbm2(x * 0.08, y * 0.08, seed + 2, octaves=2)
        ifp = 1.0 / np.maximum(fp, 1e-4)

        def line(center, half_w):
            # Box-filtered stripe: the fraction of the pixel footprint covered by the paint.
            return np.clip((half_w - np.abs(lat - center)) * ifp + 0.5, 0.0, 1.0)

        def dashes(period, on):
            ph = x % period
            return np.clip((np.minimum(ph, on - ph)) * ifp + 0.5, 0, 1)

        road_m = a < road.half_road
        paint = np.zeros(len(x), np.float32)
        yellow = np.zeros(len(x), np.float32)
        if road.lanes_per_dir == 1:
            paint = np.maximum(paint, line(0.0, 0.07) * dashes(9.0, 3.0))
        else:
            yellow = np.maximum(line(0.12, 0.06), line(-0.12, 0.06))
            for sgn in (-1, 1):
                paint = np.maximum(paint, line(sgn * road.lane_w, 0.07) * dashes(12.0, 4.0))
        for sgn in (-1, 1):
            paint = np.maximum(paint, line(sgn * (road.half_drive - 0.2), 0.075))
        paint *= 0.75 + 0.25 * fine
        tone = 0.75 + 0.4 * fine + 0.25 * (coarse - 0.5)
        stain = hash01(np.floor(x / 3.0), np.floor(lat / 1.5), seed + 9) < 0.05
        tone = np.where(stain & (a < road.half_drive), tone * 0.8, tone)
        asphalt = pal.asphalt[0][:, None] * tone
        alb = asphalt * (1 - paint - yellow) + pal.paint[0][:, None] * paint + pal.paint[1][:, None] * yellow
        # Curb, sidewalk tiles, verge (paved in urban stretches).
        tiles = ((x % 1.0) < 0.04) | ((a % 1.0) < 0.04)
        tfade = np.clip(ifp / 4.0 - 0.5, 0, 1)
        side = pal.sidewalk[0][:, None] * (0.82 + 0.3 * fine - 0.25 * tiles * tfade)
        curb = pal.curb[0][:, None] * (0.9 + 0.2 * fine)
        gv = value2(x * 0.05, y * 0.05, seed + 3)
        grass = pick(pal.grass, gv) * (0.6 + 0.7 * fine)
        dirt = pick(pal.dirt, gv) * (0.7 + 0.5 * fine)
        patch = np.clip((coarse - 0.55) * 6, 0, 1)
        verge = grass * (1 - patch) + dirt * patch
        verge = np.where(self.seg_at(x) == URBAN, side, verge)
        sw_end = road.half_road + 0.25 + road.sidewalk_w
        out = np.where(road_m, alb, verge)
        out = np.where((a >= road.half_road + 0.25) & (a < sw_end), side, out)
        out = np.where((a >= road.half_road) & (a < road.half_road + 0.25), curb, out)
        return out.astype(np.float32)

    # --- trajectory ---------------------------------------------------------------------------

    def trajectory(self, times_s, seed: int, x0: float = 0.0) -> np.ndarray:
        """(n, 4, 4) vehicle-to-world poses of the ego car at ``times_s``, driving its lane.

        Speed ~7-12 m/s with slow variations, a small lateral weave, heading jitter and
        suspension pitch/roll. The vehicle frame is (forward, left, up) with its origin on the
        ground; camera poses are ``poses @ rig.vehicle_to_cam()``.
        """
        rng = np.random.default_rng([self.seed, seed, 7002])
        v0 = float(rng.uniform(7.0, 12.0))
        ph = rng.uniform(0, 2 * np.pi, size=6)
        t = np.asarray(times_s, np.float64)
        x = x0 + v0 * t + 1.2 * (np.sin(0.25 * t + ph[0]) - np.sin(ph[0])) / 0.25
        lat = self.road.ego_lat() + 0.25 * np.sin(0.3 * t + ph[1])
        poses = np.empty((len(t), 4, 4))
        for i in range(len(t)):
            px, py, yaw = self._frame(x[i], lat[i])
            yaw += 0.006 * np.sin(0.9 * t[i] + ph[2])
            pitch = 0.004 * np.sin(2.1 * t[i] + ph[3])  # suspension
            roll = 0.003 * np.sin(1.7 * t[i] + ph[4])
            poses[i] = make_pose(euler_zyx(roll, pitch, yaw), (px, py, 0.01 * np.sin(3.0 * t[i] + ph[5])))
        return poses

    @staticmethod
    def length_for(duration_s: float) -> float:
        """World length (m) that a drive of ``duration_s`` at <= 13.2 m/s stays inside."""
        return 13.2 * duration_s + 30.0

    def lateral_of(self, pose: np.ndarray) -> float:
        """Lateral offset of a camera centre from the road centre line (metres, +left)."""
        x, y = pose[0, 3], pose[1, 3]
        return float(y - self.road.centre(x))


class _Placer:
    """Places the roadside objects of one world; every draw comes from ``rng`` in a fixed order."""

    def __init__(self, world: DrivingWorld, rng, prims: Primitives, lamps: list):
        self.world, self.rng, self.prims, self.lamps = world, rng, prims, lamps
        self.road = world.road
        self.edge = self.road.half_road + 0.25 + self.road.sidewalk_w  # outer edge of the sidewalk
        self.inst = 0

    def car(self, x, lat, flip):
        """A car (chassis, body, usually a cabin) at road position x, lateral offset lat."""
        rng, prims = self.rng, self.prims
        self.inst += 1
        px, py, yaw = self.world._frame(x, lat)
        yaw += np.pi if flip else 0.0
        yaw += float(rng.normal(0, 0.03))
        big = rng.random() < 0.12
        length = float(rng.uniform(5.0, 6.5) if big else rng.uniform(3.9, 4.8))
        width = float(rng.uniform(1.9, 2.1) if big else rng.uniform(1.7, 1.9))
        body_h = float(rng.uniform(1.4, 1.9) if big else rng.uniform(0.6, 0.8))
        var = float(rng.random())
        c, s = np.cos(yaw), np.sin(yaw)
        lab = LABELS["car"]
        prims.add(BOX, (px, py, 0.17), (length / 2 - 0.35, width / 2 - 0.08, 0.17), yaw=yaw,
                  material=MAT["car_dark"], variant=var, instance=self.inst, label=lab)
        prims.add(BOX, (px, py, 0.34 + body_h / 2), (length / 2, width / 2, body_h / 2), yaw=yaw,
                  material=MAT["car_paint"], variant=var, instance=self.inst, label=lab)
        if not big or rng.random() < 0.5:
            cab_l = length * float(rng.uniform(0.45, 0.6))
            cab_h = float(rng.uniform(0.5, 0.65))
            off = -length * float(rng.uniform(0.0, 0.1))
            prims.add(BOX, (px + c * off, py + s * off, 0.34 + body_h + cab_h / 2),
                      (cab_l / 2, width / 2 - 0.1, cab_h / 2), yaw=yaw,
                      material=MAT["car_glass"], variant=var, instance=self.inst, label=lab)

    def tree(self, px, py, big=1.0):
        """A conifer (30 %) or a broadleaf tree at world (px, py), sizes times ``big``."""
        rng, prims = self.rng, self.prims
        var = float(rng.random())
        lab = LABELS["vegetation"]
        if rng.random() < 0.3:  # conifer
            r = float(rng.uniform(1.3, 2.4)) * big
            h = float(rng.uniform(5.0, 9.0)) * big
            prims.add(CYLINDER, (px, py, 0.0), (0.2 * big, 1.6, 0), material=MAT["bark"], variant=var, label=lab)
            prims.add(CONE, (px, py, 1.0), (r, h, 0), material=MAT["foliage"], variant=var, label=lab)
        else:
            trunk_h = float(rng.uniform(1.8, 3.5)) * big
            r = float(rng.uniform(1.5, 3.4)) * big
            rz = r * float(rng.uniform(0.8, 1.3))
            prims.add(CYLINDER, (px, py, 0.0), (float(rng.uniform(0.15, 0.3)) * big, trunk_h + rz * 0.5, 0),
                      material=MAT["bark"], variant=var, label=lab)
            prims.add(ELLIPSOID, (px, py, trunk_h + rz * 0.8), (r, r, rz), material=MAT["foliage"], variant=var, label=lab)

    def building(self, x0, x1, side, setback, depth, height, mat="facade"):
        """A facade box from road position x0 to x1 on ``side``, ``setback`` behind the sidewalk."""
        rng, prims = self.rng, self.prims
        xm = 0.5 * (x0 + x1)
        lat = side * (self.edge + setback + depth / 2)
        px, py, yaw = self.world._frame(xm, lat)
        prims.add(BOX, (px, py, height / 2), ((x1 - x0) / 2, depth / 2, height / 2), yaw=yaw,
                  material=MAT[mat], variant=float(rng.random()), label=LABELS["building"])

    def roadside(self, x0, x1, kind) -> None:
        """Buildings, hedges and trees on both sides of a stretch, by its kind."""
        rng, prims = self.rng, self.prims
        for side in (-1, 1):
            x = x0 + float(rng.uniform(0, 4))
            while x < x1:
                if kind == URBAN:
                    w = float(rng.uniform(10, 26))
                    if rng.random() < 0.88:
                        self.building(x, min(x + w, x1 + 8), side, float(rng.uniform(0, 1.5)),
                                 float(rng.uniform(10, 18)), float(rng.uniform(9, 26)))
                    x += w + float(rng.uniform(0, 4))
                elif kind == SUBURBAN:
                    w = float(rng.uniform(8, 13))
                    setback = float(rng.uniform(3.5, 9))
                    if rng.random() < 0.8:
                        self.building(x, x + w, side, setback, float(rng.uniform(8, 11)), float(rng.uniform(5, 8.5)))
                    if rng.random() < 0.5:  # hedge or low wall on the property line
                        px, py, yaw = self.world._frame(x + w / 2 + 1, side * (self.edge + 0.6))
                        hedge = rng.random() < 0.6
                        prims.add(BOX, (px, py, 0.6), ((w + 2) / 2, 0.35, 0.6 if hedge else 0.5), yaw=yaw,
                                  material=MAT["hedge" if hedge else "wall"], variant=float(rng.random()),
                                  label=LABELS["vegetation" if hedge else "wall"])
                    if rng.random() < 0.6:
                        px, py, _ = self.world._frame(x + float(rng.uniform(0, w)), side * (self.edge + float(rng.uniform(1.5, setback))))
                        self.tree(px, py)
                    x += w + float(rng.uniform(2, 7))
                else:
                    step = float(rng.uniform(6, 16))
                    if rng.random() < 0.45:
                        px, py, _ = self.world._frame(x, side * (self.edge + float(rng.uniform(1.0, 30.0))))
                        self.tree(px, py, big=float(rng.uniform(0.9, 1.4)))
                    if rng.random() < 0.04:
                        self.building(x, x + 14, side, float(rng.uniform(10, 30)), 10.0, float(rng.uniform(5, 9)), mat="wall")
                    x += step

    def furniture(self, x0, x1, kind) -> None:
        """Street furniture along both curbs: lamps, utility poles, signs, urban curb trees."""
        rng, prims = self.rng, self.prims
        x = x0 + float(rng.uniform(0, 10))
        while x < x1:
            for side in (-1, 1):
                lat = side * (self.road.half_road + 0.7)
                if kind == RURAL:
                    if rng.random() < 0.5:
                        px, py, _ = self.world._frame(x, side * (self.edge + 0.5))
                        prims.add(CYLINDER, (px, py, 0.0), (0.14, 9.0, 0), material=MAT["bark"],
                                  variant=float(rng.random()), label=LABELS["pole"])
                elif rng.random() < 0.7:
                    px, py, yaw = self.world._frame(x, lat)
                    prims.add(CYLINDER, (px, py, 0.0), (0.09, 7.0, 0), material=MAT["metal"], label=LABELS["pole"])
                    hx, hy, _ = self.world._frame(x, lat - side * 1.3)
                    prims.add(BOX, (hx, hy, 7.0), (0.3, 0.16, 0.08), yaw=yaw, material=MAT["lamp"], label=LABELS["pole"])
                    self.lamps.append((hx, hy, 6.85))
                if rng.random() < 0.25:
                    sx = x + float(rng.uniform(3, 10))
                    px, py, yaw = self.world._frame(sx, lat + side * 0.4)
                    prims.add(CYLINDER, (px, py, 0.0), (0.04, 2.4, 0), material=MAT["metal"], label=LABELS["sign"])
                    prims.add(BOX, (px, py, 2.6), (0.03, 0.32, 0.32), yaw=yaw, material=MAT["sign"],
                              variant=float(rng.random()), label=LABELS["sign"])
                if kind == URBAN and rng.random() < 0.25:
                    px, py, _ = self.world._frame(x + 5, side * (self.road.half_road + 0.25 + self.road.sidewalk_w * 0.6))
                    self.tree(px, py, big=0.8)
            x += float(rng.uniform(22, 34)) if kind != RURAL else 40.0

    def traffic(self, x0, x1, kind) -> None:
        """Parked cars and stopped traffic (never in the ego lane)."""
        rng = self.rng
        for side in (-1, 1):
            if self.road.parking_w > 0:
                x = x0 + float(rng.uniform(0, 6))
                while x < x1:
                    if rng.random() < (0.65 if kind != RURAL else 0.15):
                        self.car(x, side * (self.road.half_drive + self.road.parking_w / 2), flip=side > 0)
                    x += float(rng.uniform(5.6, 8.0))
        lanes = []
        for k in range(self.road.lanes_per_dir):
            lat = self.road.lane_w * (k + 0.5)
            lanes.append((lat, True))
            if k < self.road.lanes_per_dir - 1:
                lanes.append((-lat, False))
        for lat, flip in lanes:
            x = x0 + float(rng.uniform(5, 30))
            while x < x1:
                if rng.random() < 0.55:
                    self.car(x, lat + float(rng.normal(0, 0.15)), flip=flip)
                x += float(rng.uniform(14, 40))
