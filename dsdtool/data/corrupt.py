"""Image corruptions at five severities (ImageNet-C / KITTI-C) and corrupted copies of datasets.

Two layers:

- :func:`corrupt` applies one of the 18 corruption families of RoboDepth's KITTI-C (the 15
  ImageNet-C families as generalised to any image size by ``imagecorruptions``, plus RoboDepth's
  ``dark``, ``color_quant`` and ``iso_noise``) at severity 1..5 to an (H, W, 3) uint8 RGB image.
  Severity tables follow Hendrycks & Dietterich (ICLR 2019), Michaelis et al. (2019,
  ``imagecorruptions``) and Kong et al. (RoboDepth, NeurIPS 2023); where those use ImageMagick
  (motion blur, snow) or bundled frost photographs, numpy/OpenCV equivalents are used (see
  docs/corruptions.md for each table, source and deviation). ``fog`` uses the ground-truth depth
  when given (Koschmieder's law), else ImageNet-C's plasma-fractal fog.
- :func:`corrupt_dataset` writes a corrupted copy of any dataset that
  :func:`dsdtool.data.open_dataset` reads, in the same on-disk format (a mirror of the root with
  hard links, each sample's image file replaced by its corrupted version), plus a split file
  whose name carries the severity (``<split>_<corruption>_s<k>``), so ``dsdtool extract`` and the
  report's severity plots treat it as just another root and split.

Everything is deterministic given the seed; no global random state is used.
"""

from __future__ import annotations

import csv
import dataclasses
import errno
import functools
import hashlib
import io
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dsdtool.errors import ConfigError, DatasetError


@dataclass(frozen=True)
class DatasetsCorruptConfig:
    """`dsdtool datasets corrupt`: corrupted copies of a dataset (ImageNet-C / KITTI-C families).

    corruptions / severities: resolved names and levels (1..5); one pair writes ``out`` itself,
    several write ``out/<corruption>/s<k>/``. options: typed loader options. fog_model: auto
    (depth fog where ground truth exists), depth, or image (plasma fog). link: how the dataset
    tree is mirrored (hard links falling back to copies, symlinks, or copies). workers: 0 =
    corrupt in this process.
    """

    name: str
    root: Path
    out: Path
    corruptions: tuple[str, ...]
    severities: tuple[int, ...]
    split: str | None = None
    seed: int = 0
    options: dict = dataclasses.field(default_factory=dict)
    fog_model: str = "auto"
    link: str = "hard"
    jpeg_quality: int = 95
    workers: int = 0

    def __post_init__(self):
        from dsdtool.data.corrupt import FOG_MODELS, LINK_MODES, check_corruption, check_severity

        if not self.corruptions:
            raise ConfigError("--corruption: expected at least one corruption (or all)")
        for c in self.corruptions:
            check_corruption(c)
        if not self.severities:
            raise ConfigError("--severity: expected at least one of 1..5 (or all)")
        for s in self.severities:
            check_severity(s)
        if self.fog_model not in FOG_MODELS:
            raise ConfigError(f"--fog-model: expected one of {', '.join(FOG_MODELS)}, got {self.fog_model!r}")
        if self.link not in LINK_MODES:
            raise ConfigError(f"--link: expected one of {', '.join(LINK_MODES)}, got {self.link!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"--jpeg-quality: expected 1..100, got {self.jpeg_quality}")
        if self.workers < 0:
            raise ConfigError(f"--workers: expected >= 0 (0 = in this process), got {self.workers}")
        if self.seed < 0:
            raise ConfigError(f"--seed: expected >= 0, got {self.seed}")



log = logging.getLogger(__name__)

SEVERITIES = (1, 2, 3, 4, 5)

# --- severity tables (index = severity - 1) ---------------------------------------------------
# ImageNet-C (hendrycks/robustness, imagenet_c/corruptions.py) unless noted; the
# imagecorruptions package (bethgelab) keeps these for any image size, and RoboDepth builds
# KITTI-C with it (corruptions/utils.py there) plus its own dark / color_quant / iso_noise.

BRIGHTNESS_DV = (0.1, 0.2, 0.3, 0.4, 0.5)                   # added to HSV value
DARK_MAX = (0.60, 0.50, 0.40, 0.30, 0.20)                   # RoboDepth low_light: output range [0, c]
DARK_GAMMA = 2.0
DARK_POISSON = tuple(10 * c for c in (60, 25, 12, 5, 3))    # photons per unit intensity
DARK_GAUSS = tuple(0.1 * c for c in (0.08, 0.12, 0.18, 0.26, 0.38))
CONTRAST_FACTOR = (0.4, 0.3, 0.2, 0.1, 0.05)                # (x - mean) * c + mean
FOG_PLASMA = ((1.5, 2.0), (2.0, 2.0), (2.5, 1.7), (2.5, 1.5), (3.0, 1.4))  # (strength, wibble decay)
# Depth fog (Koschmieder). Foggy Cityscapes (Sakaridis et al., IJCV 2018) uses 0.005, 0.01 and
# 0.02 per metre (visibility 600, 300, 150 m); severities 4 and 5 continue the doubling (75, 37 m).
FOG_BETA_PER_M = (0.005, 0.01, 0.02, 0.04, 0.08)
FOG_MIN_LIGHT = 0.5  # floor of the estimated atmospheric light, so fog stays visible on dark frames
FROST_MIX = ((1.0, 0.4), (0.8, 0.6), (0.7, 0.7), (0.65, 0.7), (0.6, 0.75))  # (image, frost) weights
SNOW = (  # (mean, std, zoom, threshold, blur radius, blur sigma, image mix)
    (0.1, 0.3, 3.0, 0.5, 10, 4, 0.8),
    (0.2, 0.3, 2.0, 0.5, 12, 4, 0.7),
    (0.55, 0.3, 4.0, 0.9, 12, 8, 0.7),
    (0.55, 0.3, 4.5, 0.85, 12, 8, 0.65),
    (0.55, 0.3, 2.5, 0.85, 12, 12, 0.55),
)
DEFOCUS = ((3, 0.1), (4, 0.5), (6, 0.5), (8, 0.5), (10, 0.5))    # (disk radius px, alias blur sigma)
GLASS = ((0.7, 1, 2), (0.9, 2, 1), (1.0, 2, 3), (1.1, 3, 2), (1.5, 4, 2))  # (sigma, max delta px, iterations)
MOTION = ((10, 3), (15, 5), (15, 8), (15, 12), (20, 15))          # (radius px, sigma px)
MOTION_ANGLE_DEG = (-45.0, 45.0)
SNOW_ANGLE_DEG = (-135.0, -45.0)
# np.arange exactly as the reference writes them (so 12, 16, 11, 13 and 11 zoom factors).
ZOOM_RANGES = ((1.0, 1.11, 0.01), (1.0, 1.16, 0.01), (1.0, 1.21, 0.02), (1.0, 1.26, 0.02), (1.0, 1.31, 0.03))
ELASTIC_ALPHA = (250 * 0.05, 250 * 0.065, 250 * 0.085, 250 * 0.1, 250 * 0.12)  # imagecorruptions
ELASTIC_SIGMA_FRAC = 0.01      # Gaussian sigma of the displacement field, fraction of H and W
ELASTIC_MAX_FRAC = 0.005       # uniform displacement range, fraction of H
COLOR_QUANT_BITS = (5, 4, 3, 2, 1)                                 # RoboDepth: PIL posterize
GAUSSIAN_NOISE_STD = (0.08, 0.12, 0.18, 0.26, 0.38)
SHOT_NOISE_PHOTONS = (60, 25, 12, 5, 3)
IMPULSE_AMOUNT = (0.03, 0.06, 0.09, 0.17, 0.27)
ISO_POISSON = 25.0                                                # RoboDepth iso_noise
ISO_GAUSS = tuple(0.7 * c for c in GAUSSIAN_NOISE_STD)
PIXELATE_FACTOR = (0.6, 0.5, 0.4, 0.3, 0.25)
JPEG_QUALITY = (25, 18, 15, 10, 7)

# RoboDepth's three groups, in its order.
GROUPS = {
    "weather & lighting": ("brightness", "dark", "fog", "frost", "snow", "contrast"),
    "sensor & movement": ("defocus_blur", "glass_blur", "motion_blur", "zoom_blur", "elastic_transform", "color_quant"),
    "data & processing": ("gaussian_noise", "impulse_noise", "shot_noise", "iso_noise", "pixelate", "jpeg_compression"),
}


# --- helpers ------------------------------------------------------------------------------------


def _f32(image: np.ndarray) -> np.ndarray:
    return image.astype(np.float32) * np.float32(1.0 / 255.0)


def _u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(np.asarray(x, np.float32) * 255.0), 0, 255).astype(np.uint8)


def _gaussian(x: np.ndarray, sigma_y: float, sigma_x: float | None = None, *, truncate: float = 4.0,
              border: int = cv2.BORDER_REPLICATE) -> np.ndarray:
    """scipy/skimage-style Gaussian (kernel radius int(truncate*sigma + 0.5)) via OpenCV."""
    sigma_x = sigma_y if sigma_x is None else sigma_x
    kx = 2 * int(truncate * sigma_x + 0.5) + 1
    ky = 2 * int(truncate * sigma_y + 0.5) + 1
    return cv2.GaussianBlur(x, (kx, ky), sigmaX=sigma_x, sigmaY=sigma_y, borderType=border)


def _next_pow2(n: int) -> int:
    return 1 if n <= 1 else 1 << (int(n) - 1).bit_length()


def _diamond_square_level(g: np.ndarray, amp: np.float32, rng: np.random.Generator):
    """One refinement of a periodic (n, n) grid: (edge midpoints on rows, on columns, square centres)."""
    n = g.shape[0]
    noise = rng.random((3, n, n), dtype=np.float32)
    noise *= 2 * amp
    noise -= amp
    below = np.roll(g, -1, axis=0)
    cen = g + below
    cen += np.roll(cen, -1, axis=1)
    cen *= 0.25
    cen += noise[0]
    # Edge midpoint between corners (i, j) and (i, j+1): those two corners and the centres above and below.
    top = cen + np.roll(cen, 1, axis=0)
    top += g
    top += np.roll(g, -1, axis=1)
    top *= 0.25
    top += noise[1]
    # Edge midpoint between corners (i, j) and (i+1, j): those two and the centres left and right.
    left = cen + np.roll(cen, 1, axis=1)
    left += g
    left += below
    left *= 0.25
    left += noise[2]
    return top, left, cen


def plasma_fractal(size: int, decay: float, rng: np.random.Generator, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A diamond-square height map in [0, 1] (ImageNet-C's fog noise), float32.

    size: power of two, the side of the periodic square map; shape: (h, w) <= (size, size) to
    return only the top-left crop (normalised by the min and max of the whole map, as the
    reference crops after normalising). At each halving of the step the displacement amplitude
    is divided by ``decay**2`` (ImageNet-C draws ``wibble * U(-wibble, wibble)``, ``wibble``
    starting at 100 and divided by ``decay`` per step).
    """
    if size < 2 or size & (size - 1):
        raise ValueError(f"plasma_fractal: size must be a power of two >= 2, got {size}")
    h, w = (size, size) if shape is None else (int(shape[0]), int(shape[1]))
    if not (0 < h <= size and 0 < w <= size):
        raise ValueError(f"plasma_fractal: shape {shape} does not fit in a {size}x{size} map")
    g = np.zeros((1, 1), np.float32)
    wibble = 100.0
    while True:
        top, left, cen = _diamond_square_level(g, np.float32(wibble * wibble), rng)
        wibble /= decay
        n = g.shape[0]
        if 2 * n >= size:
            break
        nxt = np.empty((2 * n, 2 * n), np.float32)
        nxt[0::2, 0::2], nxt[0::2, 1::2], nxt[1::2, 0::2], nxt[1::2, 1::2] = g, top, left, cen
        g = nxt
    # The last level is assembled only where asked; min and max still cover the whole map.
    parts = (g, top, left, cen)
    lo = min(float(a.min()) for a in parts)
    hi = max(float(a.max()) for a in parts)
    he, we = (h + 1) // 2, (w + 1) // 2
    out = np.empty((2 * he, 2 * we), np.float32)
    out[0::2, 0::2], out[0::2, 1::2], out[1::2, 0::2], out[1::2, 1::2] = (a[:he, :we] for a in parts)
    out = out[:h, :w]
    out -= lo
    return out / np.float32(hi - lo) if hi > lo else out


def _plasma(h: int, w: int, decay: float, rng: np.random.Generator) -> np.ndarray:
    return plasma_fractal(_next_pow2(max(h, w, 2)), decay, rng, (h, w))


def _zoom_about_centre(x: np.ndarray, z: float, border: int = cv2.BORDER_REFLECT) -> np.ndarray:
    """Magnify by ``z`` about the image centre, same size out (bilinear)."""
    h, w = x.shape[:2]
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    M = np.array([[z, 0.0, (1.0 - z) * cx], [0.0, z, (1.0 - z) * cy]], np.float64)
    return cv2.warpAffine(x, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=border)


def _motion_taps(radius: int, sigma: float, angle_deg: float, h: int, w: int) -> list[tuple[int, int, float]]:
    """imagecorruptions' motion-blur taps as (dy, dx, weight): output(p) = sum weight * image(p - (dx, dy)).

    Tap i (0 .. 2*radius) has weight exp(-i^2 / 2 sigma^2), normalised over all 2*radius + 1 taps,
    and an offset of i pixels along ``angle_deg`` rounded as the reference rounds; the list stops
    at the first offset that reaches the image size, as the reference's loop does.
    """
    width = 2 * int(radius) + 1
    weights = np.exp(-(np.arange(width, dtype=np.float64) ** 2) / (2.0 * sigma * sigma))
    weights /= weights.sum()
    sa, ca = math.sin(math.radians(angle_deg)), math.cos(math.radians(angle_deg))
    taps = []
    for i in range(width):
        dy = -math.ceil(i * sa - 0.5)
        dx = -math.ceil(i * ca - 0.5)
        if abs(dy) >= h or abs(dx) >= w:
            break
        taps.append((dy, dx, float(weights[i])))
    return taps


def motion_kernel(radius: int, sigma: float, angle_deg: float, h: int, w: int) -> np.ndarray:
    """The motion-blur taps as one (2R+1, 2R+1) float32 kernel for cv2.filter2D, R = 2*radius.

    With replicated borders, ``cv2.filter2D(x, -1, K, borderType=cv2.BORDER_REPLICATE)`` equals
    imagecorruptions' shift-and-add (tests check it); :func:`motion_blur` sums the same taps directly.
    """
    R = 2 * int(radius)
    K = np.zeros((2 * R + 1, 2 * R + 1), np.float64)
    for dy, dx, wt in _motion_taps(radius, sigma, angle_deg, h, w):
        # filter2D correlates: out(p) = sum K[u] src(p + u - R); the tap reads src(p - d).
        K[R - dy, R - dx] += wt
    return K.astype(np.float32)


def _motion_blur(x: np.ndarray, radius: int, sigma: float, angle_deg: float) -> np.ndarray:
    """Sum of the shifted, weighted copies (edge pixels replicated), one slice per tap."""
    h, w = x.shape[:2]
    taps = _motion_taps(radius, sigma, angle_deg, h, w)
    R = max([max(abs(dy), abs(dx)) for dy, dx, _ in taps] + [0])
    pad = cv2.copyMakeBorder(x, R, R, R, R, cv2.BORDER_REPLICATE)
    out = np.zeros_like(x, dtype=np.float32)
    for dy, dx, wt in taps:
        out += np.float32(wt) * pad[R - dy: R - dy + h, R - dx: R - dx + w]
    return out


def _disk(radius: float, alias_blur: float) -> np.ndarray:
    if radius <= 8:
        L, ksize = np.arange(-8, 8 + 1), (3, 3)
    else:
        L, ksize = np.arange(-radius, radius + 1), (5, 5)
    X, Y = np.meshgrid(L, L)
    disk = ((X ** 2 + Y ** 2) <= radius ** 2).astype(np.float32)
    disk /= disk.sum()
    return cv2.GaussianBlur(disk, ksize, sigmaX=alias_blur)


@functools.lru_cache(maxsize=8)
def _glass_schedule(h: int, w: int, d: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat pixel indices of the glass-blur swap positions, grouped into conflict-free waves.

    ImageNet-C visits (row, col) from (h-d, w-d) down to (d+1, d+1) in reverse raster order and
    swaps each pixel with a random neighbour at offset in [-d, d-1]^2. Two swaps can touch the
    same pixel only if their rows and their columns both differ by less than 2d, so the wave
    number s = (h - d - row) * 2d + (w - d - col) orders every such pair as the sequential loop
    does, and the swaps of one wave are disjoint: running the waves in order gives exactly the
    sequential result. Returns (order, starts): positions sorted by wave and each wave's start.
    """
    rows = np.arange(h - d, d, -1)
    cols = np.arange(w - d, d, -1)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    wave = (h - d - rr) * (2 * d) + (w - d - cc)
    order = np.argsort(wave, axis=None, kind="stable")
    counts = np.bincount(wave.ravel())
    starts = np.concatenate([[0], np.cumsum(counts)])
    return order, starts


def glass_shuffle(x: np.ndarray, d: int, offsets: np.ndarray) -> np.ndarray:
    """ImageNet-C's local pixel shuffle, run wave by wave (identical to the sequential loop).

    x: (H, W, C) array (a shuffled copy is returned). offsets: (iterations, nh, nw, 2) int
    (dx, dy) in [-d, d-1] for the positions rows H-d..d+1, cols W-d..d+1 (reverse raster order).
    """
    h, w = x.shape[:2]
    out = np.ascontiguousarray(x).reshape(h * w, -1).copy()
    order, starts = _glass_schedule(h, w, d)
    nh, nw = h - 2 * d, w - 2 * d
    if nh <= 0 or nw <= 0:
        return out.reshape(x.shape)
    rows = np.arange(h - d, d, -1)
    cols = np.arange(w - d, d, -1)
    base = (rows[:, None] * w + cols[None, :]).ravel()[order]
    for it in range(offsets.shape[0]):
        off = offsets[it].reshape(-1, 2)[order]
        partner = base + off[:, 1] * w + off[:, 0]
        for k in range(len(starts) - 1):
            a, b = starts[k], starts[k + 1]
            p, q = base[a:b], partner[a:b]
            tmp = out[p].copy()
            out[p] = out[q]
            out[q] = tmp
    return out.reshape(x.shape)


def _guided_filter(guide: np.ndarray, src: np.ndarray, radius: int, eps: float) -> np.ndarray:
    """He et al.'s guided filter (grey guide), used to align the fog transmission with image edges."""
    k = (2 * radius + 1, 2 * radius + 1)

    def box(a):
        return cv2.boxFilter(a, -1, k, borderType=cv2.BORDER_REFLECT)

    mean_i, mean_p = box(guide), box(src)
    cov = box(guide * src) - mean_i * mean_p
    var = box(guide * guide) - mean_i * mean_i
    a = cov / (var + eps)
    b = mean_p - a * mean_i
    return box(a) * guide + box(b)


def fill_depth(depth_m: np.ndarray) -> np.ndarray | None:
    """Dense depth for fog from a map with holes (0 / non-finite = no ground truth).

    (H, W) float -> (H, W) float32 metres, or None when no pixel is valid. Holes inside the
    sensor's coverage (between LiDAR rows, stereo holes) take the depth of the nearest valid
    pixel (Euclidean distance transform). Pixels above the coverage, i.e. above the topmost
    valid pixel within W/20 columns (the sky and whatever the sensor never reached), take the
    farthest valid depth of the frame, so the sky fogs like the background rather than in
    vertical stripes copied from the top LiDAR row.
    """
    from scipy import ndimage  # ~0.4 s to import; only fog needs it

    d = np.asarray(depth_m, np.float32)
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        return None
    if valid.all():
        return d.copy()
    h, w = d.shape
    idx = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    filled = d[idx[0], idx[1]]
    has = valid.any(axis=0)
    top = np.where(has, valid.argmax(axis=0), h)
    top = ndimage.minimum_filter1d(top, max(1, w // 20) | 1, mode="nearest")
    top = np.where(top >= h, int(np.median(valid.argmax(axis=0)[has])), top)
    above = (np.arange(h)[:, None] < top[None, :]) & ~valid
    filled[above] = d[valid].max()
    return filled


def atmospheric_light(x: np.ndarray) -> float:
    """Grey atmospheric light in [0.5, 1]: mean intensity of the 0.1 % brightest dark-channel pixels.

    The dark-channel prior of He et al. (CVPR 2009), as Foggy Cityscapes estimates it; x is
    (H, W, 3) float in [0, 1]. Fog is taken to be neutral (the three channels averaged), and
    the estimate is floored at FOG_MIN_LIGHT so a dark frame still gets a visible (grey) fog.
    """
    h, w = x.shape[:2]
    patch = max(1, min(15, h // 10 * 2 + 1, w // 10 * 2 + 1))
    dark = cv2.erode(x.min(axis=2), np.ones((patch, patch), np.uint8))
    n = max(1, int(round(h * w * 0.001)))
    top = np.argpartition(dark.ravel(), -n)[-n:]
    return max(FOG_MIN_LIGHT, float(x.reshape(-1, 3)[top].mean()))


# --- the corruptions ----------------------------------------------------------------------------
# Each takes (image (H, W, 3) uint8 RGB, severity 1..5, rng, depth_m) and returns the same
# shape and dtype; only fog reads depth_m.


def brightness(image, severity, rng, depth_m=None):
    """HSV value + c, hue and saturation kept (ImageNet-C brightness)."""
    hsv = cv2.cvtColor(_f32(image), cv2.COLOR_RGB2HSV)
    hsv[..., 2] = np.minimum(hsv[..., 2] + BRIGHTNESS_DV[severity - 1], 1.0)
    return _u8(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB))


def _normal(rng: np.random.Generator, std: float, shape) -> np.ndarray:
    return rng.standard_normal(shape, dtype=np.float32) * np.float32(std)


def dark(image, severity, rng, depth_m=None):
    """Low light (RoboDepth): gamma-2 range compression to [0, c], then Poisson + Gaussian noise."""
    x = _f32(image)
    lo, hi = float(x.min()), float(x.max())
    y = ((x - lo) / (hi - lo)) ** DARK_GAMMA if hi > lo else np.zeros_like(x)
    y = y * DARK_MAX[severity - 1]
    lam = DARK_POISSON[severity - 1]
    y = np.clip(rng.poisson(y * lam) / lam, 0.0, 1.0)
    y = y + _normal(rng, DARK_GAUSS[severity - 1], y.shape)
    return _u8(y)


def contrast(image, severity, rng, depth_m=None):
    """Per-channel mean kept, deviations scaled by c (ImageNet-C contrast)."""
    x = _f32(image)
    m = x.mean(axis=(0, 1), keepdims=True)
    return _u8((x - m) * CONTRAST_FACTOR[severity - 1] + m)


def fog(image, severity, rng, depth_m=None):
    """Fog: Koschmieder's law on the (filled) depth when depth_m has valid pixels, else plasma fog.

    With depth: I = J t + A (1 - t), t = exp(-beta d), beta = FOG_BETA_PER_M[severity - 1],
    holes filled from the nearest valid pixel, t refined with a guided filter on the image, A
    the dark-channel atmospheric light. Without: ImageNet-C's plasma-fractal fog.
    """
    x = _f32(image)
    h, w = x.shape[:2]
    dense = None if depth_m is None else fill_depth(depth_m)
    if dense is not None:
        t = np.exp(-FOG_BETA_PER_M[severity - 1] * dense).astype(np.float32)
        grey = cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)
        t = np.clip(_guided_filter(grey, t, max(1, min(h, w) // 40), 1e-3), 0.0, 1.0)[..., None]
        a = atmospheric_light(x)
        return _u8(x * t + a * (1.0 - t))
    strength, decay = FOG_PLASMA[severity - 1]
    peak = float(x.max())
    x = x + strength * _plasma(h, w, decay, rng)[..., None]
    return _u8(x * peak / (peak + strength))


def _fern_segments(x, y, ang, length, val, levels: int, rng: np.random.Generator, n_side: int = 6,
                   keep: float = 0.75) -> np.ndarray:
    """Line segments (x0, y0, x1, y1, value) of fern-like ice crystals, all seeds at once.

    Each segment of a level sprouts up to ``2 * n_side`` side branches at +-60 degrees (each kept
    with probability ``keep``), shorter towards the tip and dimmer, down ``levels`` levels.
    """
    out = []
    for level in range(levels + 1):
        x1, y1 = x + length * np.cos(ang), y + length * np.sin(ang)
        out.append(np.stack([x, y, x1, y1, val], axis=1))
        if level == levels or len(x) == 0:
            break
        P = len(x)
        f = np.tile(np.repeat((np.arange(n_side) + 1) / (n_side + 1), 2), P)
        parent = np.repeat(np.arange(P), 2 * n_side)
        side = np.tile([-1.0, 1.0], P * n_side)
        ok = (rng.random(len(parent)) < keep) & (length[parent] >= 4.0)
        f, parent, side = f[ok], parent[ok], side[ok]
        x = x[parent] + f * (x1 - x)[parent]
        y = y[parent] + f * (y1 - y)[parent]
        length = length[parent] * (1.0 - f) * rng.uniform(0.25, 0.5, len(parent))
        ang = ang[parent] + side * (math.pi / 3) + rng.normal(0.0, 0.1, len(parent))
        val = val[parent] * 0.8
    return np.concatenate(out)


def frost_texture(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A procedural frost-on-glass layer, (h, w, 3) float32 in [0, 1] (stands in for ImageNet-C's photos).

    A plasma-fractal thickness map makes the frost patchy; over it a haze, large fern crystals
    (two branching levels, 3-12 % of the longer side) and many small needles (0.4-2 %), drawn
    anti-aliased and brighter where the frost is thick, with a soft glow; tinted pale
    blue-white. Mean about 0.45-0.5, like the photographs (sizes scale with the image).
    """
    L = float(max(h, w))
    area = h * w / (L * L)
    thick = np.clip((_plasma(h, w, 1.8, rng) - 0.25) / 0.5, 0.0, 1.0)

    def seeds(n, lo, hi):
        x, y = rng.uniform(0, w, n), rng.uniform(0, h, n)
        m = thick[np.minimum(y.astype(int), h - 1), np.minimum(x.astype(int), w - 1)]
        return x, y, rng.uniform(0, 2 * math.pi, n), rng.uniform(lo, hi, n) * L, m

    x, y, a, ln, m = seeds(max(3, int(round(60 * area))), 0.03, 0.12)
    big = _fern_segments(x, y, a, ln, 80 + 140 * m, 2, rng)
    x, y, a, ln, m = seeds(int(round(2500 * area)), 0.004, 0.02)
    keep = rng.random(len(x)) < 0.3 + 0.7 * m
    small = _fern_segments(x[keep], y[keep], a[keep], ln[keep], 60 + 120 * m[keep], 1, rng)
    segs = np.concatenate([big, small])
    canvas = np.zeros((h, w), np.uint8)
    level = np.clip(np.round(segs[:, 4] / 16.0) * 16, 0, 255).astype(int)
    pts = np.round(segs[:, :4] * 16).astype(np.int32).reshape(-1, 2, 2)  # 4 fractional bits
    for v in np.unique(level):  # dim first, so bright crystals are drawn over dim ones
        cv2.polylines(canvas, pts[level == v], False, int(v), 1, cv2.LINE_AA, 4)
    crystals = canvas.astype(np.float32) / 255.0
    glow = _gaussian(crystals, max(1.0, L / 300.0))
    grain = _gaussian(rng.random((h, w), dtype=np.float32), 0.7)
    haze = 0.18 + 0.42 * thick + 0.12 * (grain - 0.5) * thick
    layer = np.clip(haze + 0.6 * crystals + glow, 0.0, 1.0)
    return layer[..., None] * np.array([0.88, 0.94, 1.0], np.float32)


def frost(image, severity, rng, depth_m=None):
    """c0 * image + c1 * frost layer (ImageNet-C frost, procedural frost texture)."""
    a, b = FROST_MIX[severity - 1]
    x = _f32(image)
    return _u8(a * x + b * frost_texture(x.shape[0], x.shape[1], rng))


def snow(image, severity, rng, depth_m=None):
    """Zoomed thresholded Gaussian flakes, motion-blurred, over a whitened image (ImageNet-C snow)."""
    mean, std, zoom, thr, radius, sigma, mix = SNOW[severity - 1]
    x = _f32(image)
    h, w = x.shape[:2]
    layer = _normal(rng, std, (h, w)) + np.float32(mean)
    layer = _zoom_about_centre(layer, zoom)
    layer[layer < thr] = 0
    layer = np.clip(layer, 0.0, 1.0)
    layer = _motion_blur(layer, radius, sigma, float(rng.uniform(*SNOW_ANGLE_DEG)))
    layer = (np.round(np.clip(layer, 0.0, 1.0) * 255.0) / 255.0).astype(np.float32)[..., None]
    grey = cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)[..., None]
    x = mix * x + (1.0 - mix) * np.maximum(x, grey * 1.5 + 0.5)
    return _u8(x + layer + layer[::-1, ::-1])


def defocus_blur(image, severity, rng, depth_m=None):
    """Convolution with an anti-aliased disk (ImageNet-C defocus blur)."""
    radius, alias = DEFOCUS[severity - 1]
    return _u8(cv2.filter2D(_f32(image), -1, _disk(radius, alias)))


def glass_blur(image, severity, rng, depth_m=None):
    """Gaussian blur, local pixel shuffling, Gaussian blur (ImageNet-C glass blur)."""
    sigma, d, iters = GLASS[severity - 1]
    x = _gaussian(_f32(image), sigma)
    h, w = x.shape[:2]
    nh, nw = max(h - 2 * d, 0), max(w - 2 * d, 0)
    offsets = rng.integers(-d, d, size=(iters, nh, nw, 2))
    x = glass_shuffle(x, d, offsets)
    return _u8(_gaussian(x, sigma))


def motion_blur(image, severity, rng, depth_m=None):
    """Line-kernel motion blur at a random angle in [-45, 45] degrees (imagecorruptions' kernel)."""
    radius, sigma = MOTION[severity - 1]
    return _u8(_motion_blur(_f32(image), radius, sigma, float(rng.uniform(*MOTION_ANGLE_DEG))))


def zoom_blur(image, severity, rng, depth_m=None):
    """Mean of the image and its centre zooms by each factor of the severity's range (ImageNet-C)."""
    x = _f32(image)
    factors = np.arange(*ZOOM_RANGES[severity - 1])
    acc = x.copy()
    for z in factors:
        acc += _zoom_about_centre(x, float(z))
    return _u8(acc / (len(factors) + 1))


def elastic_transform(image, severity, rng, depth_m=None):
    """Smooth random displacement field, bilinear resampling (imagecorruptions' sized version)."""
    x = _f32(image)
    h, w = x.shape[:2]
    alpha = ELASTIC_ALPHA[severity - 1]
    lim = h * ELASTIC_MAX_FRAC
    sy, sx = h * ELASTIC_SIGMA_FRAC, w * ELASTIC_SIGMA_FRAC
    dx = _gaussian(rng.uniform(-lim, lim, (h, w)).astype(np.float32), sy, sx, truncate=3.0,
                   border=cv2.BORDER_REFLECT) * alpha
    dy = _gaussian(rng.uniform(-lim, lim, (h, w)).astype(np.float32), sy, sx, truncate=3.0,
                   border=cv2.BORDER_REFLECT) * alpha
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    out = cv2.remap(x, gx + dx, gy + dy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return _u8(out)


def color_quant(image, severity, rng, depth_m=None):
    """Keep the top bits of each 8-bit channel (RoboDepth: PIL posterize to 5..1 bits)."""
    bits = COLOR_QUANT_BITS[severity - 1]
    mask = np.uint8((0xFF << (8 - bits)) & 0xFF)
    return np.bitwise_and(image, mask)


def gaussian_noise(image, severity, rng, depth_m=None):
    """Additive N(0, c^2) noise on [0, 1] intensities (ImageNet-C)."""
    x = _f32(image)
    return _u8(x + _normal(rng, GAUSSIAN_NOISE_STD[severity - 1], x.shape))


def shot_noise(image, severity, rng, depth_m=None):
    """Poisson noise with c photons per unit intensity (ImageNet-C)."""
    lam = SHOT_NOISE_PHOTONS[severity - 1]
    return _u8(rng.poisson(_f32(image) * lam) / lam)


def impulse_noise(image, severity, rng, depth_m=None):
    """Salt-and-pepper on a fraction c of the values, each channel independently (skimage 's&p')."""
    x = _f32(image)
    hit = rng.random(x.shape) < IMPULSE_AMOUNT[severity - 1]
    salt = rng.random(x.shape) < 0.5
    x[hit & salt] = 1.0
    x[hit & ~salt] = 0.0
    return _u8(x)


def iso_noise(image, severity, rng, depth_m=None):
    """Poisson (25 photons) then Gaussian noise growing with severity (RoboDepth)."""
    x = np.clip(rng.poisson(_f32(image) * ISO_POISSON) / ISO_POISSON, 0.0, 1.0)
    return _u8(x + _normal(rng, ISO_GAUSS[severity - 1], x.shape))


def pixelate(image, severity, rng, depth_m=None):
    """Box-average down by c, nearest-neighbour back up (imagecorruptions: PIL BOX then NEAREST).

    Pillow's own filters (Pillow comes with matplotlib): exact by construction, and about 3x
    faster than the NumPy re-implementation of its box ranges and rounding used before.
    """
    from PIL import Image

    h, w = image.shape[:2]
    c = PIXELATE_FACTOR[severity - 1]
    small = Image.fromarray(np.ascontiguousarray(image)).resize((max(1, int(w * c)), max(1, int(h * c))), Image.BOX)
    return np.array(small.resize((w, h), Image.NEAREST))  # a writable copy


def jpeg_compression(image, severity, rng, depth_m=None):
    """Encode as baseline JPEG (4:2:0, libjpeg tables) at quality c and decode (ImageNet-C)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY[severity - 1]])
    if not ok:
        raise ValueError("jpeg_compression: OpenCV could not encode the image")
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


CORRUPTIONS: dict[str, Callable[..., np.ndarray]] = {
    "brightness": brightness,
    "dark": dark,
    "contrast": contrast,
    "fog": fog,
    "frost": frost,
    "snow": snow,
    "defocus_blur": defocus_blur,
    "glass_blur": glass_blur,
    "motion_blur": motion_blur,
    "zoom_blur": zoom_blur,
    "elastic_transform": elastic_transform,
    "color_quant": color_quant,
    "gaussian_noise": gaussian_noise,
    "shot_noise": shot_noise,
    "impulse_noise": impulse_noise,
    "iso_noise": iso_noise,
    "pixelate": pixelate,
    "jpeg_compression": jpeg_compression,
}

# Families whose output does not depend on the seed.
DETERMINISTIC = frozenset({"brightness", "contrast", "defocus_blur", "zoom_blur", "color_quant", "pixelate",
                           "jpeg_compression"})


def check_corruption(name: str) -> str:
    """``name`` if it is a registered corruption, else ConfigError listing the valid names."""
    if name not in CORRUPTIONS:
        raise ConfigError(f"--corruption: unknown corruption {name!r}; valid: {', '.join(CORRUPTIONS)} (or all)")
    return name


def check_severity(severity) -> int:
    """``severity`` as an int in 1..5, else ConfigError naming the valid values."""
    if isinstance(severity, bool) or not isinstance(severity, int | np.integer) or int(severity) not in SEVERITIES:
        raise ConfigError(f"--severity: expected 1, 2, 3, 4 or 5 (or all), got {severity!r}")
    return int(severity)


def corrupt(image: np.ndarray, name: str, severity: int, *, seed, depth_m: np.ndarray | None = None) -> np.ndarray:
    """Apply corruption ``name`` at ``severity`` (1..5) to an image.

    image: (H, W, 3) uint8 RGB; returns the same shape and dtype. seed: int (or a numpy
    Generator / SeedSequence); the same seed gives the same output. depth_m: (H, W) metres,
    0 = no ground truth; only ``fog`` uses it (Koschmieder fog instead of plasma fog).
    """
    check_corruption(name)
    severity = check_severity(severity)
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"corrupt: expected an (H, W, 3) uint8 RGB image, got {image.shape} {image.dtype}")
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise ValueError(f"corrupt: image must be at least 2x2 pixels, got {image.shape[1]}x{image.shape[0]}")
    if depth_m is not None:
        depth_m = np.asarray(depth_m)
        if depth_m.shape != image.shape[:2]:
            raise ValueError(f"corrupt: depth_m is {depth_m.shape} but the image is {image.shape[:2]} (H, W)")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    out = CORRUPTIONS[name](np.ascontiguousarray(image), severity, rng, depth_m)
    return np.ascontiguousarray(out, dtype=np.uint8)


def parse_corruptions(text) -> tuple[str, ...]:
    """``"all"`` / ``"fog"`` / ``"fog,snow"`` (or a sequence of names) -> registered names, in order."""
    items = [s.strip() for s in text.split(",")] if isinstance(text, str) else [str(s).strip() for s in text]
    if items == ["all"]:
        return tuple(CORRUPTIONS)
    if not items or any(not s for s in items):
        raise ConfigError(f"--corruption: expected a name, a comma list or all, got {text!r}; valid: {', '.join(CORRUPTIONS)}")
    return tuple(dict.fromkeys(check_corruption(s) for s in items))


def parse_severities(text) -> tuple[int, ...]:
    """``"all"`` / ``"3"`` / ``"1,3,5"`` / ``"2-4"`` (or ints) -> severities in 1..5, in order."""
    if isinstance(text, int | np.integer) and not isinstance(text, bool):
        return (check_severity(int(text)),)
    if not isinstance(text, str):
        return tuple(dict.fromkeys(check_severity(s) for s in text))
    t = text.strip().lower()
    if t == "all":
        return SEVERITIES
    out: list[int] = []
    for part in t.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-") if "-" in part else part.partition("..")
        try:
            vals = range(int(lo), int(hi) + 1) if sep else [int(part)]
        except ValueError:
            raise ConfigError(f"--severity: expected 1..5, a comma list, a range like 2-4, or all; got {text!r}") from None
        out.extend(check_severity(v) for v in vals)
    if not out:
        raise ConfigError(f"--severity: expected 1..5 or all, got {text!r}")
    return tuple(dict.fromkeys(out))


def sample_seed(seed: int, corruption: str, key: str) -> int:
    """The per-sample seed: a hash of (seed, corruption, key), the same for every severity.

    Sharing the random draws across severities (common random numbers) makes a sample's
    severity sweep one noise pattern growing in strength, as a metric-vs-severity plot wants.
    """
    h = hashlib.sha256(f"{int(seed)}|{corruption}|{key}".encode()).digest()
    return int.from_bytes(h[:8], "little")


# --- corrupted copies of datasets -----------------------------------------------------------------

MANIFEST_NAME = "dsdtool_corrupt.json"
INDEX_NAME = "corruptions.csv"
SPLITS_DIR = "splits"
MANIFEST_SCHEMA = 1
FOG_MODELS = ("auto", "depth", "image")
LINK_MODES = ("hard", "symlink", "copy")
_SAVE_EVERY_S = 5.0


@dataclass(frozen=True)
class CorruptTarget:
    """One corrupted copy: its root, the split file to open it with, and what was written."""

    corruption: str
    severity: int
    root: Path
    split_name: str
    split_file: Path | None
    n: int
    written: int
    already_done: int
    fog_depth: int
    options: dict


@dataclass(frozen=True)
class CorruptResult:
    """What :func:`corrupt_dataset` wrote: the targets, the index CSV and the config file."""

    out: Path
    targets: tuple[CorruptTarget, ...]
    index_file: Path
    config_file: Path
    mirror: dict

    def lines(self) -> list[str]:
        """Human-readable summary lines (the CLI prints them)."""
        rows = []
        for t in self.targets:
            split = f"--split {t.split_file}" if t.split_file else "(open with the original split)"
            moved = [f"-o {k}={v}" for k, v in t.options.items() if isinstance(v, Path) and _is_within(v, t.root)]
            split = " ".join([split, *moved])
            rows.append(f"{t.corruption} s{t.severity}: {t.written} written, {t.already_done} already done"
                        f"{f', fog from depth {t.fog_depth}' if t.corruption == 'fog' else ''} -> {t.root} {split}")
        m = self.mirror
        rows.append(f"mirror: {m.get('linked', 0)} hard links, {m.get('symlinked', 0)} symlinks, {m.get('copied', 0)} copies")
        rows.append(f"index: {self.index_file}")
        return rows


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
    # os.replace swaps the directory entry: a hard-linked or symlinked mirror entry is replaced,
    # the source file it pointed to is never written.
    os.replace(tmp, path)


def _atomic_write_text(path: Path, text: str) -> None:
    _atomic_write_bytes(path, text.encode("utf-8"))


def _read_source(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(the image as stored, its 8-bit RGB version) for a source image file."""
    from dsdtool.data.io import read_bytes

    data = read_bytes(path, "image")
    raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"{path}: cannot decode image (corrupt or not an image); re-extract it from the dataset archive")
    x = raw
    if x.dtype == np.uint16:
        x = (x >> 8).astype(np.uint8)
    elif x.dtype != np.uint8:
        raise DatasetError(f"{path}: expected an 8- or 16-bit image, found {x.dtype}")
    if x.ndim == 2:
        rgb = cv2.cvtColor(x, cv2.COLOR_GRAY2RGB)
    elif x.shape[2] == 4:
        rgb = cv2.cvtColor(x, cv2.COLOR_BGRA2RGB)
    elif x.shape[2] == 3:
        rgb = cv2.cvtColor(x, cv2.COLOR_BGR2RGB)
    else:
        raise DatasetError(f"{path}: expected a grey, RGB or RGBA image, found {x.shape[2]} channels")
    return raw, rgb


def _encode_like(rgb: np.ndarray, raw: np.ndarray, suffix: str, jpeg_quality: int) -> bytes:
    """Encode a corrupted RGB image in the stored layout (grey/alpha/16-bit) and format of the source."""
    if raw.ndim == 2:
        out = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    elif raw.shape[2] == 4:
        out = np.dstack([cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), raw[..., 3:4] if raw.dtype == np.uint8
                         else (raw[..., 3:4] >> 8).astype(np.uint8)])
    else:
        out = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    suffix = suffix.lower()
    if raw.dtype == np.uint16 and suffix in (".png", ".tif", ".tiff"):
        out = out.astype(np.uint16) * np.uint16(257)
    if suffix in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality),
                  cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    elif suffix == ".png":
        params = [cv2.IMWRITE_PNG_COMPRESSION, 3]
    elif suffix == ".webp":
        params = [cv2.IMWRITE_WEBP_QUALITY, 101]  # >100 = lossless
    else:
        params = []
    ok, buf = cv2.imencode(suffix, out, params)
    if not ok:
        raise DatasetError(f"cannot encode a {suffix} image with OpenCV; convert the dataset's images to PNG first")
    return buf.tobytes()


def _render(unit: dict) -> list[tuple[int, bool]]:
    """Corrupt one sample for each pending job and write it; returns (job index, fog used depth)."""
    done = []
    for job, corruption, severity, seed, dst, use_depth in unit["jobs"]:
        depth = unit["depth"] if use_depth else None  # already filled: fog's own fill keeps it as is
        out = corrupt(unit["rgb"], corruption, severity, seed=seed, depth_m=depth)
        _atomic_write_bytes(Path(dst), _encode_like(out, unit["raw"], Path(dst).suffix, unit["jpeg_quality"]))
        done.append((job, depth is not None))
    return done


def _worker_init() -> None:
    # One OpenCV thread per worker process: the pool provides the parallelism.
    cv2.setNumThreads(1)


def image_file_of(sample, name: str) -> Path:
    """The left image file a sample was decoded from (``meta['image_file']`` or ``meta['image_path']``)."""
    for k in ("image_file", "image_path"):
        v = sample.meta.get(k) if isinstance(sample.meta, dict) else None
        if v:
            return Path(v)
    raise DatasetError(
        f"{name}: sample {sample.key!r} does not say which file its image came from (meta['image_file']); "
        "this loader cannot be corrupted file by file"
    )


def _aligned_depth(sample, rgb: np.ndarray) -> np.ndarray | None:
    """The sample's depth on the grid of the image file (pads a loader's top-left crop with 0)."""
    d = sample.depth_m
    if d is None:
        return None
    d = np.asarray(d, np.float32)
    H, W = rgb.shape[:2]
    if d.shape == (H, W):
        return d
    h, w = sample.image.shape[:2]
    if h <= H and w <= W and d.shape == (h, w) and np.array_equal(sample.image, rgb[:h, :w]):
        full = np.zeros((H, W), np.float32)
        full[:h, :w] = d
        return full
    log.warning("%s: depth is %dx%d but the image file is %dx%d; depth resized (nearest) for fog",
                sample.key, d.shape[1], d.shape[0], W, H)
    return cv2.resize(d, (W, H), interpolation=cv2.INTER_NEAREST)


def _is_within(path: Path, folder: Path) -> bool:
    try:
        path.relative_to(folder)
        return True
    except ValueError:
        return False


def _mirror(src: Path, dst: Path, link: str, skip_top: frozenset[str]) -> dict:
    """Recreate the tree of ``src`` under ``dst`` with hard links (or symlinks / copies); existing entries are kept."""
    counts = {"linked": 0, "symlinked": 0, "copied": 0, "skipped": 0}
    seen: set[str] = set()
    dst_real = os.path.realpath(dst)
    can_link = link == "hard"
    for dirpath, dirnames, filenames in os.walk(src, followlinks=True):
        real = os.path.realpath(dirpath)
        if real in seen or real == dst_real or real.startswith(dst_real + os.sep):
            dirnames[:] = []
            continue
        seen.add(real)
        rel = os.path.relpath(dirpath, src)
        out_dir = dst if rel == "." else dst / rel
        out_dir.mkdir(parents=True, exist_ok=True)
        dirnames.sort()
        for f in sorted(filenames):
            if rel == "." and f in skip_top:
                continue
            s, d = os.path.join(dirpath, f), out_dir / f
            if os.path.lexists(d):
                continue
            try:
                if link == "symlink":
                    os.symlink(os.path.abspath(s), d)
                    counts["symlinked"] += 1
                    continue
                if can_link:
                    try:
                        os.link(s, d)
                        counts["linked"] += 1
                        continue
                    except OSError as exc:
                        if exc.errno not in (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EACCES):
                            raise
                        if exc.errno == errno.EXDEV:
                            can_link = False  # another file system: every later link fails the same way
                shutil.copy2(s, d)
                counts["copied"] += 1
            except FileNotFoundError:
                log.warning("%s: not mirrored (a broken link?)", s)
                counts["skipped"] += 1
    return counts


def _remap_options(options: dict, src: Path, dst: Path) -> dict:
    """Loader options with paths inside the source root pointed at the same place in the copy."""
    out = {}
    for k, v in options.items():
        if isinstance(v, Path):
            p = Path(os.path.abspath(v))
            if _is_within(p, src):
                v = dst / p.relative_to(src)
        out[k] = v
    return out


class _Target:
    """Book-keeping of one (corruption, severity) output: manifest, done keys, split file."""

    def __init__(self, job: int, corruption: str, severity: int, root: Path, identity: dict, label: str):
        self.job, self.corruption, self.severity, self.root = job, corruption, severity, root
        self.identity = {**identity, "corruption": corruption, "severity": severity}
        self.split_name = f"{label}_{corruption}_s{severity}"
        self.split_file: Path | None = root / SPLITS_DIR / f"{self.split_name}.txt"
        self.manifest_path = root / MANIFEST_NAME
        self.done: set[str] = set()
        self.state = {"mirrored": False, "verified": False, "complete": False, "fog_depth": 0}
        self.written = 0
        self.dirty = False

    def load(self) -> None:
        p = self.manifest_path
        if not p.exists():
            if self.root.exists() and any(self.root.iterdir()):
                raise ConfigError(
                    f"{self.root}: folder exists, is not empty and has no {MANIFEST_NAME}; "
                    "pass an empty or new --out (corrupted copies are never written over other files)"
                )
            return
        try:
            doc = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{p}: unreadable manifest ({exc}); delete the folder {self.root} and run again") from None
        for k, v in self.identity.items():
            if doc.get(k) != v:
                raise ConfigError(
                    f"{p}: field {k!r} is {doc.get(k)!r} but this run has {v!r}; this folder holds another "
                    "corruption run: pass another --out or delete it"
                )
        self.done = set(doc.get("done", []))
        for k in self.state:
            self.state[k] = doc.get(k, self.state[k])
        if doc.get("split_file") is None and self.state["verified"]:
            self.split_file = None

    def save(self) -> None:
        doc = {"schema": MANIFEST_SCHEMA, **self.identity, **self.state, "split_name": self.split_name,
               "split_file": None if self.split_file is None else str(self.split_file),
               "n_done": len(self.done), "done": sorted(self.done)}
        self.root.mkdir(parents=True, exist_ok=True)
        _atomic_write_text(self.manifest_path, json.dumps(doc, indent=1) + "\n")
        self.dirty = False


def _write_split(t: _Target, keys: list[str]) -> None:
    t.split_file.parent.mkdir(parents=True, exist_ok=True)
    header = f"# {t.split_name}: {t.corruption} severity {t.severity}, written by dsdtool datasets corrupt\n"
    _atomic_write_text(t.split_file, header + "".join(k + "\n" for k in keys))


def _verify(t: _Target, name: str, keys: list[str], options: dict) -> None:
    """Open the copy with its split file: same keys, images read from inside the copy."""
    from dsdtool.data.base import open_dataset

    try:
        tds = open_dataset(name, t.root, str(t.split_file), **options)
        same = list(tds.keys) == list(keys)
    except DatasetError as exc:
        log.warning("%s: the copy does not open with its split file (%s)", t.split_file, exc)
        tds, same = None, False
    if not same:
        log.warning("%s: the loader does not read keys back one per line; open %s with the original split instead",
                    t.split_file, t.root)
        t.split_file.unlink(missing_ok=True)
        t.split_file = None
        return
    src = image_file_of(tds[0], name)
    if not _is_within(Path(os.path.abspath(src)), Path(os.path.abspath(t.root))):
        raise DatasetError(
            f"{t.split_file}: opening the copy reads {src}, outside {t.root}; the split or the loader options "
            "point at absolute paths of the source, so the corrupted images would not be read"
        )


def corrupt_dataset(name: str, root, split, corruption, severity, out, seed: int = 0, quiet: bool = False, *,
                    options: dict | None = None, fog_model: str = "auto", link: str = "hard",
                    jpeg_quality: int = 95, workers: int = 0) -> CorruptResult:
    """Write corrupted copies of a dataset in its own format, one root per (corruption, severity).

    corruption: a name, a comma list, a sequence, or "all"; severity: 1..5, a list, or "all".
    One job writes ``out`` itself; several write ``out/<corruption>/s<k>/``. Each copy mirrors the
    dataset root (hard links by default; ``link="symlink"`` / ``"copy"``), replaces every sample's
    image file with its corrupted version in the same encoding (JPEG at ``jpeg_quality``), and
    gets ``splits/<split>_<corruption>_s<k>.txt`` listing the keys plus a resumable manifest.
    fog_model: "auto" (depth fog where the sample has ground truth), "depth" (required) or
    "image" (plasma fog, as KITTI-C). ``workers`` > 0 corrupts in that many processes.
    Returns a :class:`CorruptResult`; the source is never modified.
    """
    from dsdtool.configio import to_dict, write_config
    from dsdtool.data.base import open_dataset, split_name
    from dsdtool.progress import bar

    cfg = DatasetsCorruptConfig(
        name=name, root=Path(root), out=Path(out), corruptions=parse_corruptions(corruption),
        severities=parse_severities(severity), split=None if split is None else str(split), seed=int(seed),
        options=dict(options or {}), fog_model=fog_model, link=link, jpeg_quality=int(jpeg_quality),
        workers=int(workers),
    )
    src = Path(os.path.abspath(cfg.root))
    out_dir = Path(os.path.abspath(cfg.out))
    if out_dir == src or _is_within(out_dir, src) or _is_within(src, out_dir):
        raise ConfigError(f"--out {cfg.out}: must be outside the dataset root {cfg.root} (and not contain it)")
    ds = open_dataset(cfg.name, cfg.root, cfg.split, **cfg.options)
    keys = list(ds.keys)
    if not keys:
        raise DatasetError(f"{cfg.root}: split {cfg.split!r} of {cfg.name} has no samples")
    label = split_name(cfg.split if cfg.split is not None else getattr(ds, "split", None))
    jobs = [(c, s) for c in cfg.corruptions for s in cfg.severities]
    nested = len(jobs) > 1
    identity = {"dataset": cfg.name, "source_root": str(src), "split": cfg.split, "seed": cfg.seed,
                "fog_model": cfg.fog_model, "jpeg_quality": cfg.jpeg_quality,
                "options": to_dict(cfg)["options"], "n": len(keys)}
    targets = [_Target(j, c, s, out_dir / c / f"s{s}" if nested else out_dir, identity, label)
               for j, (c, s) in enumerate(jobs)]
    for t in targets:
        t.load()
    config_name = "config.json"
    if not nested and (src / "config.json").exists():
        config_name = "dsdtool_corrupt_config.json"  # keep the dataset's own config.json
    skip_top = frozenset({MANIFEST_NAME, INDEX_NAME, "dsdtool_corrupt_config.json"})
    mirror_counts = {"linked": 0, "symlinked": 0, "copied": 0, "skipped": 0}
    tgt_options = {}
    for t in targets:
        tgt_options[t.job] = _remap_options(cfg.options, src, t.root)
        if not t.state["mirrored"]:
            t.save()  # a manifest first: an interrupted mirror is recognised as ours on resume
            for k, v in _mirror(src, t.root, cfg.link, skip_top).items():
                mirror_counts[k] += v
            t.state["mirrored"] = True
            t.save()
        if not t.state["verified"]:
            _write_split(t, keys)
            _verify(t, cfg.name, keys, tgt_options[t.job])
            t.state["verified"] = True
            t.save()
    config_file = write_config(cfg, out_dir, config_name)

    pending = [[t for t in targets if k not in t.done] for k in keys]
    n_done0 = sum(1 for p in pending if not p)
    by_job = {t.job: t for t in targets}
    executor = None
    if cfg.workers > 0:
        import multiprocessing
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        executor = ProcessPoolExecutor(cfg.workers, mp_context=multiprocessing.get_context("spawn"),
                                       initializer=_worker_init)
    in_flight: dict = {}
    last_save = time.monotonic()
    seen_files: dict[str, str] = {}

    def finish(key: str, results) -> None:
        for job, used_depth in results:
            t = by_job[job]
            if key not in t.done:
                t.done.add(key)
                t.written += 1
                t.state["fog_depth"] += int(used_depth)
                t.dirty = True

    def save_some(force: bool = False) -> None:
        nonlocal last_save
        if force or time.monotonic() - last_save > _SAVE_EVERY_S:
            for t in targets:
                if t.dirty:
                    t.save()
            last_save = time.monotonic()

    try:
        with bar(f"corrupt {cfg.name}", len(keys), quiet=quiet, completed=n_done0) as b:
            for i, key in enumerate(keys):
                todo = [t for t in pending[i] if key not in t.done]  # a repeated key is done once
                if not todo:
                    if pending[i]:
                        b.advance(1, info=key)
                    continue
                sample = ds[i]
                img_file = Path(os.path.abspath(image_file_of(sample, cfg.name)))
                if not _is_within(img_file, src):
                    raise DatasetError(
                        f"{img_file}: the image of sample {key!r} is not under the dataset root {src}; "
                        "corrupt_dataset copies the root only, so pass the root that holds the images"
                    )
                rel = img_file.relative_to(src)
                prev = seen_files.setdefault(str(rel), key)
                if prev != key:
                    log.warning("%s: samples %r and %r share one image file; the copy keeps the corrupted "
                                "image of the later one", rel, prev, key)
                raw, rgb = _read_source(img_file)
                need_depth = cfg.fog_model != "image" and any(t.corruption == "fog" for t in todo)
                depth = _aligned_depth(sample, rgb) if need_depth else None
                depth = None if depth is None else fill_depth(depth)  # once for every fog severity
                if cfg.fog_model == "depth" and need_depth and depth is None:
                    raise DatasetError(
                        f"{cfg.root}: sample {key!r} has no depth ground truth, but --fog-model depth needs it; "
                        "use --fog-model auto (plasma fog where depth is missing) or image"
                    )
                unit = {"raw": raw, "rgb": rgb, "depth": depth, "jpeg_quality": cfg.jpeg_quality,
                        "jobs": [(t.job, t.corruption, t.severity, sample_seed(cfg.seed, t.corruption, key),
                                  str(t.root / rel), need_depth and t.corruption == "fog") for t in todo]}
                if executor is None:
                    finish(key, _render(unit))
                    b.advance(1, info=key)
                else:
                    in_flight[executor.submit(_render, unit)] = key
                    while len(in_flight) >= 2 * cfg.workers:
                        done, _ = wait(list(in_flight), return_when=FIRST_COMPLETED)
                        for f in done:
                            k = in_flight.pop(f)
                            finish(k, f.result())
                            b.advance(1, info=k)
                save_some()
            while in_flight:
                done, _ = wait(list(in_flight), return_when=FIRST_COMPLETED)
                for f in done:
                    k = in_flight.pop(f)
                    finish(k, f.result())
                    b.advance(1, info=k)
    finally:
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)
        save_some(force=True)

    results = []
    n_unique = len(set(keys))
    for t in targets:
        t.state["complete"] = len(t.done) >= n_unique
        t.save()
        results.append(CorruptTarget(
            corruption=t.corruption, severity=t.severity, root=t.root, split_name=t.split_name,
            split_file=t.split_file, n=len(keys), written=t.written, already_done=n_unique - t.written,
            fog_depth=int(t.state["fog_depth"]), options=tgt_options[t.job],
        ))
    index_file = _write_index(out_dir, results)
    return CorruptResult(out=out_dir, targets=tuple(results), index_file=index_file, config_file=config_file,
                         mirror=mirror_counts)


def _write_index(out_dir: Path, results: Sequence[CorruptTarget]) -> Path:
    """``out/corruptions.csv``: one row per copy (merged with rows of earlier runs into the same out)."""
    path = out_dir / INDEX_NAME
    fields = ["corruption", "severity", "root", "split_name", "split_file", "n", "fog_depth"]
    rows: dict[tuple[str, str], dict] = {}
    if path.exists():
        with open(path, newline="") as fh:
            for r in csv.DictReader(fh):
                rows[(r.get("corruption", ""), r.get("severity", ""))] = r
    for t in results:
        rows[(t.corruption, str(t.severity))] = {
            "corruption": t.corruption, "severity": str(t.severity), "root": str(t.root), "split_name": t.split_name,
            "split_file": "" if t.split_file is None else str(t.split_file), "n": str(t.n), "fog_depth": str(t.fog_depth),
        }
    order = {c: i for i, c in enumerate(CORRUPTIONS)}
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for _, r in sorted(rows.items(), key=lambda kv: (order.get(kv[0][0], 99), kv[0][1])):
        w.writerow(r)
    _atomic_write_text(path, buf.getvalue())
    return path


__all__ = [
    "CORRUPTIONS", "DETERMINISTIC", "GROUPS", "SEVERITIES", "CorruptResult", "CorruptTarget", "atmospheric_light",
    "corrupt", "corrupt_dataset", "fill_depth", "frost_texture", "glass_shuffle", "motion_kernel",
    "parse_corruptions", "parse_severities", "plasma_fractal", "sample_seed",
]

