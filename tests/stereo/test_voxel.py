"""Voxel grid: Open3D's semantics against a plain Python loop; PLY round trips in both layouts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dsdtool.stereo import read_voxel_ply, voxelize, write_voxel_ply, write_voxel_ply_open3d
from dsdtool.stereo.ply import read_ply, read_ply_header


def _loop_voxelize(points, colors, size):
    """Open3D VoxelGrid::CreateFromPointCloud written out point by point."""
    origin = [min(p[i] for p in points) - size / 2 for i in range(3)]
    acc = {}
    for p, c in zip(points, colors, strict=True):
        key = tuple(int(math.floor((p[i] - origin[i]) / size)) for i in range(3))
        s = acc.setdefault(key, [0, 0.0, 0.0, 0.0])
        s[0] += 1
        for i in range(3):
            s[1 + i] += c[i] / 255.0
    keys = sorted(acc)
    return origin, keys, [[acc[k][1 + i] / acc[k][0] for i in range(3)] for k in keys], [acc[k][0] for k in keys]


def test_indices_colours_and_origin_match_the_loop():
    rng = np.random.default_rng(1)
    pts = rng.normal(0, 1.0, (400, 3)) * [3, 1, 5] + [0, 0, 10]
    col = rng.integers(0, 256, (400, 3), dtype=np.uint8)
    grid = voxelize(pts, col, 0.5)
    origin, keys, colors, counts = _loop_voxelize(pts.tolist(), col.tolist(), 0.5)
    np.testing.assert_allclose(grid.origin, origin)
    np.testing.assert_array_equal(grid.indices, np.array(keys))
    np.testing.assert_allclose(grid.colors, colors)
    np.testing.assert_array_equal(grid.counts, counts)
    assert grid.indices.dtype == np.int64 and grid.indices.min() >= 0


def test_centres_and_a_point_on_a_voxel_border():
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.75, 0.0, 0.0]])
    grid = voxelize(pts, None, 0.5)
    # origin = min - 0.25; 0.75 lies exactly on the border between voxels 1 and 2 -> floor gives 2.
    np.testing.assert_allclose(grid.origin, [-0.25, -0.25, -0.25])
    np.testing.assert_array_equal(grid.indices[:, 0], [0, 2])
    np.testing.assert_allclose(grid.centers()[:, 0], [0.0, 1.0])
    assert grid.colors is None


def test_ply_round_trips(tmp_path):
    rng = np.random.default_rng(2)
    pts = rng.uniform(-5, 5, (2000, 3))
    col = rng.integers(0, 256, (2000, 3), dtype=np.uint8)
    grid = voxelize(pts, col, 0.25)
    p = write_voxel_ply(tmp_path / "voxels.ply", grid)
    comments = read_ply_header(p).comments
    assert comments[0] == "voxel_size 0.25" and comments[1].startswith("origin ")
    centres, ccol = read_ply(p)  # a plain point cloud for any viewer
    np.testing.assert_allclose(centres, grid.centers(), atol=1e-5)
    for path in (p, write_voxel_ply_open3d(tmp_path / "voxels_o3d.ply", grid)):
        back = read_voxel_ply(path)
        np.testing.assert_array_equal(back.indices, grid.indices)
        np.testing.assert_allclose(back.origin, grid.origin)
        assert back.voxel_size == 0.25
        np.testing.assert_allclose(back.colors, grid.colors, atol=0.5 / 255 + 1e-9)


def test_bad_input():
    with pytest.raises(ValueError, match="empty"):
        voxelize(np.zeros((0, 3)), None, 0.1)
    with pytest.raises(ValueError, match="voxel_size"):
        voxelize(np.zeros((3, 3)), None, 0.0)
    with pytest.raises(ValueError, match="NaN"):
        voxelize(np.array([[0, 0, np.nan]]), None, 0.1)
    with pytest.raises(ValueError, match="larger voxel size"):
        voxelize(np.array([[0, 0, 0], [1e6, 0, 0]]), None, 0.01)
