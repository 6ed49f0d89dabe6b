"""Deterministic procedural noise: integer-lattice hashing, value noise and fBm.

Everything is a pure function of the coordinates and an integer seed, so a surface point gets
the same texture in every frame and in both views of a stereo pair (what self-supervised depth
training and block-matching stereo rely on). Octaves finer than the pixel footprint are faded
out to their mean, which is the renderer's only antialiasing.
"""

from __future__ import annotations

import numpy as np

_M1 = np.uint32(0x8DA6B343)
_M2 = np.uint32(0xD8163841)
_M3 = np.uint32(0xCB1AB31F)
_MIX = np.uint32(0x5BD1E995)
_INV24 = np.float32(1.0 / 16777216.0)


def _seed_mix(seed) -> np.ndarray:
    return ((np.asarray(seed, np.int64) * 0x9E3779B1 + 0x7F4A7C15) & 0xFFFFFFFF).astype(np.uint32)


def _finish(h: np.ndarray) -> np.ndarray:
    """Avalanche a uint32 lattice key and map it to float32 [0, 1)."""
    h = h ^ (h >> np.uint32(15))
    h *= _MIX
    h ^= h >> np.uint32(13)
    h *= _MIX
    h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) * _INV24


def _lattice(a: np.ndarray) -> np.ndarray:
    """floor(a) as wrapped uint32 (float32 in, any magnitude the world uses)."""
    return np.floor(a).astype(np.int32).view(np.uint32)


def hash01(ix: np.ndarray, iy: np.ndarray, seed, iz: np.ndarray | None = None) -> np.ndarray:
    """Hash of integer lattice coordinates (any int dtype, broadcast) to float32 in [0, 1)."""
    with np.errstate(over="ignore"):
        h = np.asarray(ix).astype(np.int64).astype(np.uint32) * _M1
        h ^= np.asarray(iy).astype(np.int64).astype(np.uint32) * _M2
        if iz is not None:
            h ^= np.asarray(iz).astype(np.int64).astype(np.uint32) * _M3
        h ^= _seed_mix(seed)
        return _finish(h)


def _smooth(f: np.ndarray) -> np.ndarray:
    return f * f * (np.float32(3.0) - np.float32(2.0) * f)


def value2(x: np.ndarray, y: np.ndarray, seed) -> np.ndarray:
    """2-D value noise in [0, 1] with a unit lattice (float32, shape of x)."""
    x = np.asarray(x, np.float32)
    y = np.asarray(y, np.float32)
    fx, fy = np.floor(x), np.floor(y)
    u, v = _smooth(x - fx), _smooth(y - fy)
    with np.errstate(over="ignore"):
        hx0 = fx.astype(np.int32).view(np.uint32) * _M1
        hx1 = hx0 + _M1  # (ix + 1) * M1 without a second multiply
        hy0 = fy.astype(np.int32).view(np.uint32) * _M2
        hy1 = (hy0 + _M2) ^ _seed_mix(seed)
        hy0 ^= _seed_mix(seed)
        a = _finish(hx0 ^ hy0)
        b = _finish(hx1 ^ hy0)
        c = _finish(hx0 ^ hy1)
        d = _finish(hx1 ^ hy1)
    ab = a + (b - a) * u
    cd = c + (d - c) * u
    return ab + (cd - ab) * v


def value3(x: np.ndarray, y: np.ndarray, z: np.ndarray, seed) -> np.ndarray:
    """3-D value noise in [0, 1] with a unit lattice (float32)."""
    x, y, z = (np.asarray(a, np.float32) for a in (x, y, z))
    fx, fy, fz = np.floor(x), np.floor(y), np.floor(z)
    u, v, w = _smooth(x - fx), _smooth(y - fy), _smooth(z - fz)
    out = None
    with np.errstate(over="ignore"):
        hx0 = fx.astype(np.int32).view(np.uint32) * _M1
        hx1 = hx0 + _M1
        hy0 = fy.astype(np.int32).view(np.uint32) * _M2
        hy1 = hy0 + _M2
        hzb = fz.astype(np.int32).view(np.uint32) * _M3
        sm = _seed_mix(seed)
        for hz in (hzb ^ sm, (hzb + _M3) ^ sm):
            a = _finish(hx0 ^ hy0 ^ hz)
            b = _finish(hx1 ^ hy0 ^ hz)
            c = _finish(hx0 ^ hy1 ^ hz)
            d = _finish(hx1 ^ hy1 ^ hz)
            ab = a + (b - a) * u
            cd = c + (d - c) * u
            layer = ab + (cd - ab) * v
            out = layer if out is None else out + (layer - out) * w
    return out


def octave_weight(freq: float, footprint: np.ndarray | None) -> np.ndarray | float:
    """Weight of an octave of spatial frequency ``freq`` (cycles per unit) given the pixel footprint.

    1 while a cycle spans >= 4 pixels, 0 below 2 pixels (the Nyquist limit), linear between.
    """
    if footprint is None:
        return 1.0
    return np.clip(np.float32(2.0) - np.float32(4.0 * freq) * footprint, 0.0, 1.0)


def _fbm(noise, coords, seed, octaves, base_freq, gain, footprint):
    total = np.zeros(np.shape(coords[0]), np.float32)
    amp, norm, freq = 1.0, 0.0, base_freq
    for k in range(octaves):
        w = octave_weight(freq, footprint)
        if np.isscalar(w):
            n = noise(*[c * np.float32(freq) for c in coords], seed + 101 * k)
            total += np.float32(amp) * n
        else:
            live = w > 0
            frac = float(live.mean()) if live.size else 0.0
            if frac > 0.6:
                n = noise(*[c * np.float32(freq) for c in coords], seed + 101 * k)
                total += np.float32(amp) * (0.5 + (n - 0.5) * w)
            elif frac > 0:
                n = noise(*[c[live] * np.float32(freq) for c in coords], seed + 101 * k)
                total += np.float32(amp * 0.5)
                total[live] += np.float32(amp) * (n - 0.5) * w[live]
            else:
                total += np.float32(amp * 0.5)
        norm += amp
        amp *= gain
        freq *= 2.0
    return total / np.float32(norm)


def fbm2(x, y, seed, *, octaves=4, base_freq=1.0, gain=0.5, footprint=None) -> np.ndarray:
    """Fractal 2-D value noise in [0, 1]; ``footprint`` (units per pixel) fades sub-pixel octaves.

    x, y: float32 arrays of one shape in world units; base_freq: cycles per unit of octave 0.
    """
    return _fbm(value2, (np.asarray(x, np.float32), np.asarray(y, np.float32)), seed, octaves, base_freq, gain, footprint)


def fbm3(x, y, z, seed, *, octaves=3, base_freq=1.0, gain=0.5, footprint=None) -> np.ndarray:
    """Fractal 3-D value noise in [0, 1] (see :func:`fbm2`)."""
    coords = tuple(np.asarray(a, np.float32) for a in (x, y, z))
    return _fbm(value3, coords, seed, octaves, base_freq, gain, footprint)
