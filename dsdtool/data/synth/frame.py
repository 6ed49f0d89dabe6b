"""Rendering one frame: the public entry points of the renderer.

:func:`render_frame` gives an image with its exact ground truth; :func:`render_conditions`
renders one camera under several conditions sharing the geometry pass (the paired test
splits); :func:`render_stereo` renders a rectified pair with exact disparity.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from dsdtool.data.synth.materials import (
    Palette,
    blend_palettes,
    default_palette,
    domain_palette,
    linear_to_srgb_u8,
)
from dsdtool.data.synth.render import (
    GROUND,
    SKY,
    GBuffer,
    Lighting,
    cast,
    day_lighting,
    dusk_lighting,
    night_lighting,
    overcast_lighting,
    shade,
    tonemap,
)
from dsdtool.data.synth.shifts import Condition, apply_post, parse_condition


def palette_for(cond: Condition) -> Palette:
    """The palette a condition renders with (the other-camera domain repaints the world).

    A graded domain (severity < 1) blends the palettes by its severity.
    """
    if cond.kind != "domain":
        return default_palette()
    if cond.severity >= 1.0:
        return domain_palette()
    return blend_palettes(default_palette(), domain_palette(), cond.severity, cond.name)


def lighting_for(world, cond: Condition, pal: Palette) -> Lighting:
    """The lighting a condition renders with."""
    kind = cond.lighting
    if kind == "night":
        return night_lighting(pal, cond.severity)
    if kind == "overcast":
        return overcast_lighting(world.sun_azimuth, pal, cond.severity)
    if kind == "dusk":
        return dusk_lighting(world.sun_azimuth, pal)
    return day_lighting(world.sun_azimuth, world.sun_elevation, pal)


def _cond(c) -> Condition:
    return c if isinstance(c, Condition) else parse_condition(str(c), "condition")


@dataclass
class FrameTruth:
    """Exact ground truth of one rendered view (all (H, W) unless said).

    depth_m: float32 z-depth, 0 on sky; range_m: float32 Euclidean distance, 0 on sky;
    normal: (H, W, 3) float32 world normals; label: int16 semantic class (world LABELS);
    instance: int32 object instance (cars; 0 = none); sky: bool; K: (3, 3); pose: (4, 4)
    camera-to-world in the world's frame.
    """

    depth_m: np.ndarray
    range_m: np.ndarray
    normal: np.ndarray
    label: np.ndarray
    instance: np.ndarray
    sky: np.ndarray
    K: np.ndarray
    pose: np.ndarray

    def as_dict(self) -> dict:
        """The fields as a plain dict (render_frame's extras)."""
        return dict(self.__dict__)


def truth_of(world, gb: GBuffer) -> FrameTruth:
    """Ground-truth maps from a geometry buffer."""
    sky = gb.pid == SKY
    depth = np.where(sky, 0.0, gb.depth).astype(np.float32)
    rng = np.where(sky, 0.0, gb.range_m()).astype(np.float32)
    label = np.zeros(len(gb.pid), np.int16)
    inst = np.zeros(len(gb.pid), np.int32)
    obj = gb.pid >= 0
    label[obj] = world.prims.label[gb.pid[obj]]
    inst[obj] = world.prims.instance[gb.pid[obj]]
    g = gb.pid == GROUND
    if g.any():
        p = gb.rays[:, g] * gb.depth[g] + gb.origin.astype(np.float32)[:, None]
        label[g] = world.ground_labels(p)
    return FrameTruth(
        depth_m=gb.image(depth), range_m=gb.image(rng), normal=gb.image(gb.normal), label=gb.image(label),
        instance=gb.image(inst), sky=gb.image(sky), K=gb.K.copy(), pose=gb.pose.copy(),
    )


def _to_uint8(display_linear: np.ndarray) -> np.ndarray:
    return linear_to_srgb_u8(display_linear)


def render_conditions(
    world, pose: np.ndarray, K: np.ndarray, height: int, width: int, conditions, *, seed: int = 0,
) -> tuple[dict[str, np.ndarray], FrameTruth]:
    """One camera under several conditions: ({condition name: (H, W, 3) uint8 RGB}, truth).

    The geometry is cast once and shared; conditions with the same lighting share the shading
    pass too, so paired clear/fog frames differ only by the shift. ``seed`` drives the
    random parts of the shifts (rain streaks, sensor noise) per frame.
    """
    conds = [_cond(c) for c in conditions]
    gb = cast(world, pose, K, height, width)
    truth = truth_of(world, gb)
    rng_img = np.where(truth.sky, np.inf, truth.range_m)
    ground = (gb.pid == GROUND).reshape(height, width)
    shaded: dict[tuple[str, str, float], np.ndarray] = {}
    out: dict[str, np.ndarray] = {}
    for c in conds:
        pal = palette_for(c)
        light = lighting_for(world, c, pal)
        key = (pal.name, light.name, c.severity if light.name in ("night", "overcast") else 0.0)
        if key not in shaded:
            rad, _ = shade(world, gb, light, pal, world.seed)
            shaded[key] = gb.image(tonemap(rad, light.exposure))
        img = shaded[key]
        if c.kind not in ("clear", "domain", "dusk"):
            # Seeded by the condition's name, not its place in the list: a frame's rain is the
            # same whichever other conditions are rendered with it.
            rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(c.name.encode())])
            img = apply_post(img, c, rng_img, ground, rng, fog_scale=world.fog_scale)
        out[c.name] = _to_uint8(img)
    return out, truth


def render_frame(
    world, pose: np.ndarray, K: np.ndarray, height: int, width: int, *, condition="clear", seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Render one view: (rgb (H, W, 3) uint8, depth_z (H, W) float32 metres with 0 = sky, extras).

    pose: (4, 4) camera-to-world (OpenCV camera axes) in the world's frame; K: (3, 3) pixels.
    condition: a :class:`~dsdtool.data.synth.shifts.Condition` or its text (``"fog"``,
    ``"fog_b0.02"``, ``"night:0.5"``, ...). For ``domain`` only the palette changes here: the
    other camera is the caller's ``pose`` and ``K`` (see ``DOMAIN_RIG``).
    extras: the :class:`FrameTruth` fields (range_m, normal, label, instance, sky, K, pose).
    """
    c = _cond(condition)
    imgs, truth = render_conditions(world, pose, K, height, width, [c], seed=seed)
    return imgs[c.name], truth.depth_m, truth.as_dict()


def right_pose(pose: np.ndarray, baseline_m: float) -> np.ndarray:
    """The right camera of a rectified pair: the left pose shifted by the baseline along +x."""
    out = pose.copy()
    out[:3, 3] = pose[:3, 3] + pose[:3, 0] * baseline_m
    return out


def noc_mask(depth_left: np.ndarray, depth_right: np.ndarray, disp: np.ndarray, rel_tol: float = 0.02) -> np.ndarray:
    """Pixels of the left view also visible in the right view (KITTI's 'noc').

    A left pixel with disparity d is seen at column u - d of the right image; it is visible
    there when the right view's depth at that column (linear interpolation) matches its own
    depth within ``rel_tol``.
    """
    H, W = depth_left.shape
    ur = np.arange(W)[None, :] - disp
    valid = (depth_left > 0) & (ur >= 0) & (ur <= W - 1)
    u0 = np.clip(np.floor(ur).astype(np.int64), 0, W - 1)
    u1 = np.clip(u0 + 1, 0, W - 1)
    a = (ur - u0).astype(np.float32)
    rows = np.arange(H)[:, None]
    zr0, zr1 = depth_right[rows, u0], depth_right[rows, u1]
    ok0 = np.abs(zr0 - depth_left) <= rel_tol * depth_left
    ok1 = np.abs(zr1 - depth_left) <= rel_tol * depth_left
    near = np.where(a < 0.5, ok0, ok1) | (ok0 & ok1)
    return valid & near & (zr0 > 0) & (zr1 > 0)


def render_stereo(
    world, pose: np.ndarray, K: np.ndarray, height: int, width: int, baseline_m: float, *, condition="clear", seed: int = 0,
) -> dict:
    """A rectified stereo pair with exact disparity.

    Returns left, right ((H, W, 3) uint8), depth_m and depth_right_m ((H, W) float32 z,
    0 = sky), disp_px ((H, W) float32 = fx * baseline_m / z of the left view, 0 = sky),
    noc ((H, W) bool: also visible in the right view), truth (the left view's FrameTruth) and
    pose_right. The right camera is the left one shifted by ``baseline_m`` along its +x.
    """
    from dsdtool.data.synth.geometry import disparity_from_depth

    c = _cond(condition)
    pr = right_pose(pose, baseline_m)
    left, tl = render_conditions(world, pose, K, height, width, [c], seed=seed)
    right, tr = render_conditions(world, pr, K, height, width, [c], seed=seed + 1)
    disp = disparity_from_depth(tl.depth_m, float(K[0, 0]), baseline_m)
    return {
        "left": left[c.name], "right": right[c.name], "depth_m": tl.depth_m, "depth_right_m": tr.depth_m,
        "disp_px": disp, "noc": noc_mask(tl.depth_m, tr.depth_m, disp) & (tl.depth_m > 0), "truth": tl,
        "pose_right": pr,
    }
