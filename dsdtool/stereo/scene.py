"""Procedural rectified stereo scenes with exact disparity (for checks, tests and benches).

A KITTI-like world seen by a rectified pair: a textured ground plane, a far wall and a few
fronto-parallel boxes ("cars"). Each surface carries a continuous texture defined in world
coordinates, and both views are ray-cast against the same surfaces, so the left ground truth
disparity f·B/Z is exact (occlusions included) and the right view is a true second view, not a
warped copy. The default geometry matches KITTI's rectified colour pair (f = 721.5377 px,
B = 0.5327 m, 1242x375).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates

KITTI_FOCAL_PX = 721.5377
KITTI_BASELINE_M = 0.5327
KITTI_CX_PX = 609.5593
KITTI_CY_PX = 172.854


@dataclass(frozen=True)
class StereoScene:
    """A rendered pair: left/right (H, W, 3) uint8 RGB, disp_px (H, W) float32 of the left view
    (0 = no surface), fg_mask (H, W) bool (boxes = foreground, as KITTI's obj_map), and the camera."""

    left: np.ndarray
    right: np.ndarray
    disp_px: np.ndarray
    fg_mask: np.ndarray
    focal_px: float
    cx_px: float
    cy_px: float
    baseline_m: float


class _Texture:
    """A smooth random RGB texture on a world-plane grid, sampled bilinearly (continuous)."""

    def __init__(self, rng: np.random.Generator, size: int, cell_m: float, contrast: float):
        base = rng.uniform(0.0, 1.0, (size, size, 3))
        # Two octaves: blobs for regions, fine grain for matchable detail at any distance.
        coarse = gaussian_filter(base, sigma=(3, 3, 0))
        fine = rng.uniform(-0.5, 0.5, (size, size, 3))
        tex = 0.5 + contrast * ((coarse - coarse.mean()) * 3.0 + fine * 0.6)
        self.tex = np.clip(tex, 0.0, 1.0).astype(np.float32)
        self.size = size
        self.cell_m = cell_m
        self.offset = rng.uniform(0, size * cell_m)

    def sample(self, u_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
        gu = np.mod((u_m + self.offset) / self.cell_m, self.size - 1)
        gv = np.mod((v_m + self.offset) / self.cell_m, self.size - 1)
        out = np.empty(u_m.shape + (3,), np.float32)
        for c in range(3):
            out[..., c] = map_coordinates(self.tex[..., c], [gv, gu], order=1, mode="wrap")
        return out


def render_pair(
    height: int = 375,
    width: int = 1242,
    *,
    focal_px: float = KITTI_FOCAL_PX,
    baseline_m: float = KITTI_BASELINE_M,
    cx_px: float | None = None,
    cy_px: float | None = None,
    camera_height_m: float = 1.65,
    n_boxes: int = 4,
    wall_depth_m: float = 60.0,
    noise_sigma: float = 2.0,
    seed: int = 0,
) -> StereoScene:
    """Render one rectified pair with exact left disparity.

    Returns a :class:`StereoScene`; images (H, W, 3) uint8, disparity in px (float32, 0 = none).
    The camera looks along +z (OpenCV axes: x right, y down), the ground is y = camera_height_m.
    """
    rng = np.random.default_rng(seed)
    cx = width * KITTI_CX_PX / 1242.0 if cx_px is None else cx_px
    cy = height * KITTI_CY_PX / 375.0 if cy_px is None else cy_px
    ground_tex = _Texture(rng, 512, 0.04, 0.35)
    wall_tex = _Texture(rng, 512, 0.12, 0.35)
    boxes = []
    for _ in range(n_boxes):
        z = rng.uniform(6.0, 30.0)
        x0 = rng.uniform(-6.0, 4.0)
        w = rng.uniform(1.6, 4.0)
        h = rng.uniform(1.2, 2.2)
        boxes.append((z, x0, x0 + w, camera_height_m - h, camera_height_m, _Texture(rng, 256, 0.03, 0.45)))

    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    rays_y = (ys - cy) / focal_px

    def view(cam_x_m: float):
        rays_x = (xs - cx) / focal_px
        depth = np.full((height, width), np.inf)
        rgb = np.zeros((height, width, 3), np.float32)
        fg = np.zeros((height, width), bool)
        # Far wall, fronto-parallel.
        zw = np.full_like(depth, wall_depth_m)
        xw, yw = cam_x_m + rays_x * zw, rays_y * zw
        hit = zw < depth
        depth[hit] = zw[hit]
        rgb[hit] = wall_tex.sample(xw[hit], yw[hit])
        # Ground plane y = camera_height_m: z = h / ray_y for rays below the horizon.
        with np.errstate(divide="ignore", invalid="ignore"):
            zg = np.where(rays_y > 1e-6, camera_height_m / rays_y, np.inf)
        hit = zg < depth
        depth[hit] = zg[hit]
        rgb[hit] = ground_tex.sample(cam_x_m + rays_x[hit] * zg[hit], zg[hit])
        for z, bx0, bx1, by0, by1, tex in boxes:
            xw, yw = cam_x_m + rays_x * z, rays_y * z
            hit = (xw >= bx0) & (xw < bx1) & (yw >= by0) & (yw < by1) & (z < depth)
            depth[hit] = z
            rgb[hit] = tex.sample(xw[hit], yw[hit])
            fg[hit] = True
        return depth, rgb, fg

    depth_l, rgb_l, fg_l = view(0.0)
    _, rgb_r, _ = view(baseline_m)
    # Sensor noise and a small photometric gain difference, as between two real cameras.
    noise = rng.normal(0.0, noise_sigma, rgb_l.shape)
    left = np.clip(rgb_l * 255.0 + noise, 0, 255).astype(np.uint8)
    noise = rng.normal(0.0, noise_sigma, rgb_r.shape)
    right = np.clip(rgb_r * 255.0 * 0.97 + 3.0 + noise, 0, 255).astype(np.uint8)
    disp = np.where(np.isfinite(depth_l), focal_px * baseline_m / depth_l, 0.0).astype(np.float32)
    return StereoScene(left, right, disp, fg_l, float(focal_px), float(cx), float(cy), float(baseline_m))
