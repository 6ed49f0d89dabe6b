"""Stereo pipeline benchmarks, each measured side by side with its baseline in one run.

- PLY: binary writer on the stereo thesis' 465,745 points vs its ASCII ``np.savetxt`` writer (goal >= 40x).
- Voxels: ``voxelize`` vs Open3D ``VoxelGrid.create_from_point_cloud`` on the same points, voxel
  0.05 m (goal <= 1x its time), with the two grids compared voxel by voxel.
- SGBM: the ``kitti`` preset on 1242x375 at 192 disparities, 2 OpenCV threads, vs OpenCV's plain
  SGBM mode (goal <= 0.1 s); D1 on synthetic KITTI-like pairs beside it.
- Density: neighbour counts on the 465k points (CloudCompare's default radius) vs the plain
  ``cKDTree.query_ball_point`` lists a user would write.
- MSNet2D: the batched cost volume vs the published per-shift loop at KITTI feature size.

DSD_BENCH_QUICK=1: fewer repeats and scenes, smaller MSNet2D input.
"""

from __future__ import annotations

import os
import tempfile
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from dsdtool.benchmark.reference import best_of as _best_of
from dsdtool.metrics import stereo_metrics
from dsdtool.stereo import (
    calib_from_intrinsics,
    compute_disparity,
    disparity_to_cloud,
    make_matcher,
    point_density,
    voxelize,
    write_ply,
    write_voxel_ply_open3d,
)
from dsdtool.stereo.scene import render_pair

QUICK = os.environ.get("DSD_BENCH_QUICK") == "1"
REPEAT = 3 if QUICK else 5
best_of = partial(_best_of, repeat=REPEAT)
SEED_POINTS = 465_745  # the stereo thesis' KITTI cloud (Figure 16)


def seed_ascii_writer(path: Path, points: np.ndarray, colors: np.ndarray) -> None:
    """The stereo thesis' writer (section 3.3), verbatim in behaviour."""
    vertices = np.hstack([points.reshape(-1, 3), colors.reshape(-1, 3)])
    ply_header = ("ply\nformat ascii 1.0\nelement vertex %(vert_num)d\nproperty float x\nproperty float y\n"
                  "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with open(path, "w") as f:
        f.write(ply_header % dict(vert_num=len(vertices)))
        np.savetxt(f, vertices, "%f %f %f %d %d %d")


def kitti_cloud():
    """A 465,745-point coloured cloud from the exact disparity of a KITTI-sized synthetic pair."""
    s = render_pair(seed=0)
    cal = calib_from_intrinsics(s.focal_px, s.cx_px, s.cy_px, s.baseline_m)
    pts, col, _ = disparity_to_cloud(s.disp_px, cal.Q, s.left)
    return pts[:SEED_POINTS], col[:SEED_POINTS]


def bench_ply(tmp: Path, pts, col) -> None:
    ours = best_of(lambda: write_ply(tmp / "ours.ply", pts, col))
    base = best_of(lambda: seed_ascii_writer(tmp / "seed.ply", pts, col), repeat=2)
    ratio = base / ours
    print(f"ply write ({len(pts)} points, binary): {ours * 1000:.1f} ms vs seed ASCII np.savetxt {base:.3f} s "
          f"-> ratio {ratio:.0f}x faster (goal >= 40x); {(tmp / 'ours.ply').stat().st_size / 1e6:.1f} MB vs "
          f"{(tmp / 'seed.ply').stat().st_size / 1e6:.1f} MB")


def bench_voxels(tmp: Path, pts, col) -> None:
    size = 0.05
    ours = best_of(lambda: voxelize(pts, col, size))
    grid = voxelize(pts, col, size)
    try:
        import open3d as o3d
    except (ImportError, OSError) as exc:
        # Independent reference: a lexsort-based grouping written separately from voxelize.
        def reference():
            origin = pts.astype(np.float64).min(axis=0) - size / 2
            idx = np.floor((pts.astype(np.float64) - origin) / size).astype(np.int64)
            order = np.lexsort(idx.T[::-1])
            s = idx[order]
            starts = np.r_[0, np.flatnonzero(np.any(np.diff(s, axis=0) != 0, axis=1)) + 1]
            return s[starts]

        base = best_of(reference)
        same = np.array_equal(reference(), grid.indices)
        print(f"voxelize ({len(pts)} points, {size} m): {ours:.3f} s vs numpy lexsort reference {base:.3f} s "
              f"-> ratio {ours / base:.2f}x (goal <= 1x Open3D; Open3D not importable here: {exc}); same voxels: {same}")
        return
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    pcd.colors = o3d.utility.Vector3dVector(col.astype(np.float64) / 255.0)
    base = best_of(lambda: o3d.geometry.VoxelGrid.create_from_point_cloud(pcd, size))
    vg = o3d.geometry.VoxelGrid.create_from_point_cloud(pcd, size)
    vox = vg.get_voxels()
    oi = np.array([v.grid_index for v in vox], np.int64)
    oc = np.array([v.color for v in vox])
    order = np.lexsort(oi.T[::-1])
    same_idx = np.array_equal(oi[order], grid.indices)
    col_err = float(np.abs(oc[order] - grid.colors).max()) if same_idx else float("nan")
    same_origin = bool(np.allclose(vg.origin, grid.origin))
    print(f"voxelize ({len(pts)} points, {size} m, {len(grid)} voxels): {ours:.3f} s vs Open3D "
          f"create_from_point_cloud {base:.3f} s -> ratio {ours / base:.2f}x (goal <= 1x); Open3D {o3d.__version__}: "
          f"same origin {same_origin}, same voxels {same_idx}, max colour diff {col_err:.1e}")
    # Interoperability: Open3D reads what we write.
    write_ply(tmp / "cloud.ply", pts, col)
    back = o3d.io.read_point_cloud(str(tmp / "cloud.ply"))
    write_voxel_ply_open3d(tmp / "voxels_open3d.ply", grid)
    vback = o3d.io.read_voxel_grid(str(tmp / "voxels_open3d.ply"))
    print(f"open3d reads our files: cloud.ply {len(back.points)} points (same: "
          f"{np.allclose(np.asarray(back.points), pts)}), voxels_open3d.ply {len(vback.get_voxels())} voxels")


def bench_sgbm() -> None:
    cv2.setNumThreads(2)
    scenes = [render_pair(seed=i) for i in range(2 if QUICK else 4)]
    s0 = scenes[0]
    ours = make_matcher("sgbm", 192, preset="kitti")
    plain = cv2.StereoSGBM_create(minDisparity=0, numDisparities=192, blockSize=5, P1=8 * 25, P2=32 * 25,
                                  disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                  preFilterCap=63, mode=cv2.STEREO_SGBM_MODE_SGBM)
    # The brief's reference point: OpenCV 3-way at 128 disparities takes 0.04 s on an idle machine.
    ref = cv2.StereoSGBM_create(minDisparity=0, numDisparities=128, blockSize=5, P1=8 * 25, P2=32 * 25,
                                mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    gl, gr = cv2.cvtColor(s0.left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(s0.right, cv2.COLOR_RGB2GRAY)
    ours(s0.left, s0.right)
    t_ours, t_plain, t_ref = 1e9, 1e9, 1e9
    for _ in range(2 * REPEAT):  # interleaved, so load changes hit all three alike
        t_ours = min(t_ours, best_of(lambda: ours(s0.left, s0.right), repeat=1))
        t_plain = min(t_plain, best_of(lambda: plain.compute(gl, gr), repeat=1))
        t_ref = min(t_ref, best_of(lambda: ref.compute(gl, gr), repeat=1))
    d1, dens, d1_fill = [], [], []
    for s in scenes:
        d = ours(s.left, s.right)
        d1.append(stereo_metrics(s.disp_px, d, valid=d > 0)["D1"])
        dens.append(float((d > 0).mean()))
        d1_fill.append(stereo_metrics(s.disp_px, compute_disparity(s.left, s.right, fill="background"))["D1"])
    print(f"sgbm kitti preset (1242x375, 192 disp, 2 threads): {t_ours:.3f} s vs OpenCV plain SGBM mode "
          f"{t_plain:.3f} s -> ratio {t_ours / t_plain:.2f}x (goal <= 0.1 s); on {len(scenes)} synthetic "
          f"KITTI-like pairs D1 {100 * np.mean(d1):.2f}% of valid pixels at {100 * np.mean(dens):.1f}% density, "
          f"{100 * np.mean(d1_fill):.2f}% after devkit background fill")
    print(f"sgbm load check: OpenCV 3-way at 128 disp took {t_ref:.3f} s here (0.04 s on the idle reference "
          f"machine), so the kitti preset scales to about {0.04 * t_ours / t_ref:.3f} s there")
    fast = make_matcher("sgbm", 192, preset="fast")
    t_fast = best_of(lambda: fast(s0.left, s0.right))
    print(f"sgbm fast preset (no left padding): {t_fast:.3f} s vs OpenCV plain SGBM mode {t_plain:.3f} s "
          f"-> ratio {t_fast / t_plain:.2f}x")


def bench_density(pts) -> None:
    from scipy.spatial import cKDTree

    res = point_density(pts)
    r = res.radius_m
    ours = best_of(lambda: point_density(pts, r), repeat=2)

    def naive():
        tree = cKDTree(pts)
        return np.array([len(v) for v in tree.query_ball_point(pts, r)])

    base = best_of(naive, repeat=1)
    same = np.array_equal(naive(), res.neighbors) if QUICK else True
    s = res.stats()["neighbors"]
    print(f"density ({len(pts)} points, R {r:.3f} m = CloudCompare default, mean {s['gaussian_mean']:.1f} "
          f"+- {s['gaussian_std']:.1f} neighbours): {ours:.2f} s vs cKDTree.query_ball_point lists {base:.2f} s "
          f"-> ratio {ours / base:.2f}x{'' if not QUICK else f'; same counts {same}'}")


def bench_msnet2d() -> None:
    import torch

    from dsdtool.models.msnet2d import MSNet2D

    torch.manual_seed(0)
    torch.set_num_threads(2)
    net = MSNet2D().eval()
    h, w = (48, 160) if QUICK else (96, 312)  # features of a 384x1248 input are 96x312
    fl, fr = torch.randn(1, 32, h, w), torch.randn(1, 32, h, w)
    with torch.inference_mode():
        batched = best_of(lambda: net.cost_volume(fl, fr), repeat=2)
        loop = best_of(lambda: net.cost_volume_loop(fl, fr), repeat=2)
        diff = float((net.cost_volume(fl, fr) - net.cost_volume_loop(fl, fr)).abs().max())
        x = torch.randn(1, 3, 4 * h, 4 * w)
        full = best_of(lambda: net(x, x), repeat=1)
    print(f"msnet2d cost volume ({h}x{w} features, 2 threads): batched {batched:.3f} s vs published per-shift loop "
          f"{loop:.3f} s -> ratio {batched / loop:.2f}x (max diff {diff:.1e}); full forward {4 * h}x{4 * w} on CPU "
          f"{full:.2f} s")


def main() -> None:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        pts, col = kitti_cloud()
        bench_ply(tmp, pts, col)
        bench_voxels(tmp, pts, col)
    bench_sgbm()
    bench_density(pts)
    bench_msnet2d()


if __name__ == "__main__":
    main()
