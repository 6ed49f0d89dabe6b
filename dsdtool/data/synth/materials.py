"""Materials, palettes and the procedural textures of object surfaces.

A primitive stores a material id; the material names a texture kind and a palette slot. The
palette (linear RGB colours) is chosen at shading time, so the other-camera domain can repaint
the very same geometry.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field, replace

import numpy as np

from dsdtool.data.synth.noise import fbm2, fbm3, hash01

# Texture kinds.
GROUND, FACADE, CAR_PAINT, CAR_GLASS, CAR_DARK, BARK, FOLIAGE, METAL, SIGN, LAMP, HEDGE, WALL, ROCK = range(13)
KIND_NAMES = (
    "ground", "facade", "car_paint", "car_glass", "car_dark", "bark", "foliage", "metal", "sign",
    "lamp", "hedge", "wall", "rock",
)


def srgb_to_linear(c) -> np.ndarray:
    """sRGB (0..1) to linear (0..1), the standard piecewise curve."""
    c = np.asarray(c, np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear (0..1) to sRGB (0..1)."""
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1 / 2.4) - 0.055).astype(np.float32)


_SRGB_LUT_N = 1 << 16


@functools.cache
def _srgb_lut() -> np.ndarray:
    x = np.arange(_SRGB_LUT_N + 1, dtype=np.float64) / _SRGB_LUT_N
    return np.clip(np.round(linear_to_srgb(x) * 255.0), 0, 255).astype(np.uint8)


def linear_to_srgb_u8(c: np.ndarray) -> np.ndarray:
    """Linear (0..1) to 8-bit sRGB through a 65537-entry table (the exact curve, rounded)."""
    idx = (np.clip(c, 0.0, 1.0) * np.float32(_SRGB_LUT_N) + np.float32(0.5)).astype(np.int32)
    return _srgb_lut()[idx]


def _rgb(*hexes: str) -> np.ndarray:
    cols = [[int(h[i : i + 2], 16) / 255 for i in (1, 3, 5)] for h in hexes]
    return srgb_to_linear(np.array(cols, np.float32))


@dataclass(frozen=True)
class Palette:
    """Linear-RGB colour sets used by the textures (rows = alternatives picked per object)."""

    name: str
    asphalt: np.ndarray = field(default_factory=lambda: _rgb("#4a4a4c"))
    paint: np.ndarray = field(default_factory=lambda: _rgb("#e8e8e0", "#e8c440"))
    sidewalk: np.ndarray = field(default_factory=lambda: _rgb("#9a968e"))
    curb: np.ndarray = field(default_factory=lambda: _rgb("#b8b4aa"))
    grass: np.ndarray = field(default_factory=lambda: _rgb("#5f7f3a", "#76873f", "#4d6b33"))
    dirt: np.ndarray = field(default_factory=lambda: _rgb("#7d6a4f", "#8f7b5c"))
    rock: np.ndarray = field(default_factory=lambda: _rgb("#7c7872", "#8e8a84"))
    building: np.ndarray = field(
        default_factory=lambda: _rgb("#b9a48a", "#c8c0b0", "#9f6d55", "#d9d2c3", "#8c8f94", "#b5876a")
    )
    roof: np.ndarray = field(default_factory=lambda: _rgb("#5b514c", "#7a3f31", "#4c4f55"))
    glass: np.ndarray = field(default_factory=lambda: _rgb("#3a4856"))
    car: np.ndarray = field(
        default_factory=lambda: _rgb("#b8bcc2", "#1e2a44", "#8a1c1c", "#f0f0f0", "#2b2b2e", "#5a6e7a", "#c9b27a")
    )
    bark: np.ndarray = field(default_factory=lambda: _rgb("#4f3b2a"))
    foliage: np.ndarray = field(default_factory=lambda: _rgb("#3f6b2a", "#567d2e", "#2f5524", "#6b8a3a"))
    metal: np.ndarray = field(default_factory=lambda: _rgb("#7d8084"))
    sign: np.ndarray = field(default_factory=lambda: _rgb("#1f4fa0", "#c22020", "#e0e0e0"))
    wall: np.ndarray = field(default_factory=lambda: _rgb("#a09a90", "#8a7a66"))
    sky_zenith: np.ndarray = field(default_factory=lambda: _rgb("#4f7fc4"))
    sky_horizon: np.ndarray = field(default_factory=lambda: _rgb("#c4d6ea"))


def default_palette() -> Palette:
    """The in-distribution palette."""
    return Palette(name="default")


def blend_palettes(a: Palette, b: Palette, t: float, name: str) -> Palette:
    """The palette ``t`` of the way from ``a`` to ``b`` (linear RGB; t = 0 is a, 1 is b).

    A field whose colour lists differ in length takes b's colours cycled to a's length, so
    every material keeps as many variants as in ``a``.
    """
    fields = {}
    for f in dataclasses.fields(a):
        if f.name == "name":
            continue
        x, y = np.asarray(getattr(a, f.name)), np.asarray(getattr(b, f.name))
        if y.shape != x.shape:
            y = y[np.arange(len(x)) % len(y)]
        fields[f.name] = ((1.0 - t) * x + t * y).astype(x.dtype)
    return Palette(name=name, **fields)


def domain_palette() -> Palette:
    """The other-camera domain's palette: another city's materials and another sensor's colours."""
    base = default_palette()
    return replace(
        base,
        name="domain",
        asphalt=_rgb("#6b625c"),
        paint=_rgb("#f4f0d8", "#f0a030"),
        sidewalk=_rgb("#b07c66"),
        curb=_rgb("#d0c8bc"),
        grass=_rgb("#8a8a3c", "#9c8a44", "#6f7a36"),
        dirt=_rgb("#9a6a48", "#a8805a"),
        building=_rgb("#e6dcc6", "#f2efe6", "#d9b48c", "#a9b7c2", "#e0c9a0", "#c9a08a"),
        roof=_rgb("#9c4a32", "#b0603c", "#6a6e74"),
        car=_rgb("#d8d8d2", "#c24a1a", "#2a5a3a", "#e8d040", "#404448", "#7aa0c0"),
        foliage=_rgb("#7a7a2a", "#9a7a2a", "#5a6a2a", "#a06a2a"),
        sky_zenith=_rgb("#6c8fb8"),
        sky_horizon=_rgb("#e2dcd0"),
    )


@dataclass(frozen=True)
class Material:
    """A texture kind and the palette attribute its base colour comes from."""

    kind: int
    slot: str


# The material table shared by both worlds (index = material id stored on primitives).
MATERIALS: tuple[Material, ...] = (
    Material(GROUND, "asphalt"),
    Material(FACADE, "building"),
    Material(CAR_PAINT, "car"),
    Material(CAR_GLASS, "glass"),
    Material(CAR_DARK, "asphalt"),
    Material(BARK, "bark"),
    Material(FOLIAGE, "foliage"),
    Material(METAL, "metal"),
    Material(SIGN, "sign"),
    Material(LAMP, "metal"),
    Material(HEDGE, "foliage"),
    Material(WALL, "wall"),
    Material(ROCK, "rock"),
)
MAT = {KIND_NAMES[m.kind]: i for i, m in enumerate(MATERIALS)}


def pick(colors: np.ndarray, variant) -> np.ndarray:
    """Colour rows chosen by a variant in [0, 1) (scalar or (N,)): (3, N) or (3,)."""
    v = np.asarray(variant)
    idx = np.minimum((v * len(colors)).astype(np.int64), len(colors) - 1)
    return colors[idx].T


@dataclass
class SurfaceInfo:
    """What the object textures need for N pixels of one texture kind (planar arrays)."""

    p: np.ndarray  # (3, N) world points
    n: np.ndarray  # (3, N) unit normals
    footprint: np.ndarray  # (N,) metres per pixel
    center: np.ndarray  # (3, N) primitive centres
    size: np.ndarray  # (3, N) primitive sizes
    cos: np.ndarray  # (N,) cos(yaw)
    sin: np.ndarray  # (N,) sin(yaw)
    variant: np.ndarray  # (N,) per-object random in [0, 1)
    pid: np.ndarray  # (N,) primitive index


def box_face_coords(s: SurfaceInfo) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u along the face, height above the box bottom, is_top) for box surface points."""
    c, sn = s.cos, s.sin
    dx, dy = s.p[0] - s.center[0], s.p[1] - s.center[1]
    lx, ly = c * dx + sn * dy, c * dy - sn * dx
    nlx = c * s.n[0] + sn * s.n[1]
    on_x = np.abs(nlx) > 0.5
    u = np.where(on_x, ly + s.size[1], lx + s.size[0])
    h = s.p[2] - (s.center[2] - s.size[2])
    top = s.n[2] > 0.5
    return u, h, top


def _frac(a) -> np.ndarray:
    return (a % 1.0).astype(np.float32)


def facade(s: SurfaceInfo, pal: Palette, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Building walls with a window grid and a roof: albedo (3, N) and lit-window weight (N,)."""
    u, h, top = box_face_coords(s)
    var = s.variant
    base = pick(pal.building, var) * (0.85 + 0.3 * _frac(var * 7.31))
    grain = fbm2(u * 0.7, h * 0.7 + s.pid * 13.1, seed + 11, octaves=3, footprint=s.footprint * 0.7)
    wall = base * (0.8 + 0.4 * grain)
    spacing = 2.2 + 1.6 * _frac(var * 3.7)
    floor_h = 3.0 + 0.6 * _frac(var * 5.3)
    cu, ch = np.floor(u / spacing), np.floor(h / floor_h)
    fu, fh = u / spacing - cu, h / floor_h - ch
    win = (fu > 0.22) & (fu < 0.78) & (fh > 0.3) & (fh < 0.82) & (h > 1.0) & (u > 0.8)
    # Fade the window grid where it falls below ~2 px per period instead of aliasing.
    fade = np.clip(spacing / np.maximum(s.footprint, 1e-6) / 4.0 - 0.5, 0.0, 1.0)
    pid64 = s.pid.astype(np.int64)
    cell = hash01(cu, ch, seed + pid64)
    glass = pal.glass[0][:, None] * (0.8 + 0.5 * cell)
    winf = (win * fade).astype(np.float32)
    mix = winf + (1 - fade) * 0.3  # distant facades: the average of wall and glass
    alb = wall * (1 - mix) + glass * mix
    roof = pick(pal.roof, _frac(var * 11.7)) * (0.8 + 0.4 * grain)
    alb = np.where(top, roof, alb)
    lit = hash01(cu, ch, seed + 977 + pid64) < 0.35  # stable per window across frames
    return alb.astype(np.float32), np.where(top, 0.0, winf * lit).astype(np.float32)


def texture(kind: int, s: SurfaceInfo, pal: Palette, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Albedo (3, N) and an emissive weight (N,) for object pixels of one texture kind."""
    n = s.p.shape[1]
    emit = np.zeros(n, np.float32)
    x, y, z = s.p[0], s.p[1], s.p[2]
    fp = s.footprint
    if kind == FACADE:
        return facade(s, pal, seed)
    if kind == CAR_PAINT:
        g = fbm2(x * 3 + y * 3, z * 3, seed + 21, octaves=2, footprint=fp * 3)
        alb = pick(pal.car, s.variant) * (0.9 + 0.15 * g)
    elif kind == CAR_GLASS:
        g = fbm2(x * 2 + y * 2, z * 6, seed + 22, octaves=2, footprint=fp * 2)
        glass = pal.glass[0][:, None] * (0.6 + 0.6 * g)
        alb = np.where(s.n[2] > 0.5, pick(pal.car, s.variant), glass)
    elif kind == CAR_DARK:
        alb = np.broadcast_to(np.float32([0.025, 0.025, 0.028])[:, None], (3, n))
    elif kind == BARK:
        ang = np.arctan2(y - s.center[1], x - s.center[0]) * s.size[0]
        g = fbm2(ang * 6, z * 1.5, seed + 31, octaves=3, footprint=fp * 6)
        alb = pal.bark[0][:, None] * (0.6 + 0.8 * g)
    elif kind in (FOLIAGE, HEDGE):
        g = fbm3(x * 2.5, y * 2.5, z * 2.5, seed + 41, octaves=3, footprint=fp * 2.5)
        low = (z - (s.center[2] - s.size[2])) / np.maximum(2 * s.size[2], 0.1)
        alb = pick(pal.foliage, s.variant) * ((0.45 + 1.0 * g) * (0.75 + 0.25 * np.clip(low, 0, 1)))
    elif kind == METAL:
        g = fbm2(z * 4, x + y, seed + 51, octaves=2, footprint=fp * 4)
        alb = pal.metal[0][:, None] * (0.8 + 0.3 * g)
    elif kind == SIGN:
        alb = pick(pal.sign, s.variant)
    elif kind == LAMP:
        alb = np.broadcast_to(np.float32([0.6, 0.6, 0.55])[:, None], (3, n))
        emit = (s.n[2] < -0.5).astype(np.float32)  # the lamp's underside glows at night
    elif kind == WALL:
        u, h, _ = box_face_coords(s)
        g = fbm2(u * 1.5, h * 1.5, seed + 61, octaves=3, footprint=fp * 1.5)
        row = np.floor(h / 0.25)
        brick = ((row + np.floor(u / 0.5 + 0.5 * (row % 2))) % 2).astype(np.float32)
        bfade = np.clip(0.25 / np.maximum(fp, 1e-6) / 4.0 - 0.5, 0, 1)
        alb = pick(pal.wall, s.variant) * (0.75 + 0.35 * g + 0.1 * brick * bfade)
    else:  # ROCK
        g = fbm3(x * 0.8, y * 0.8, z * 0.8, seed + 71, octaves=4, footprint=fp * 0.8)
        alb = pick(pal.rock, s.variant) * (0.6 + 0.7 * g)
    return np.asarray(alb, np.float32), emit
