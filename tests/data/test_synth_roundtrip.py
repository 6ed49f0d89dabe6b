"""Every synthetic format read back through ``open_dataset`` equals the renderer's exact truth.

The fixtures (tests/conftest.py) write tiny datasets; :class:`Replay` re-renders the frames
they hold, so the decoded ground truth is compared with the exact depth, to the precision of
each format's encoding.
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from dsdtool.data import open_dataset
from dsdtool.data.synth.build import Replay

pytestmark = pytest.mark.slow  # seconds each: deselected by `make test-quick`


def _root(m):
    return m["root"]


# --- KITTI raw ----------------------------------------------------------------------------------


def test_kitti_velodyne_reproduces_rendered_depth(synth_kitti):
    ds = open_dataset("kitti", _root(synth_kitti), split=str(synth_kitti["splits"]["test_clear"]), gt="velodyne")
    rp = Replay(_root(synth_kitti))
    s = ds[1]
    rgb, truth = rp.render("test_clear", 0, 1)
    assert np.array_equal(s.image, rgb)
    np.testing.assert_allclose(s.K, truth.K, rtol=0, atol=1e-9)
    M = s.depth_m
    r, c = np.nonzero(M > 0)
    assert len(r) > 500
    # Monodepth2's round(u) - 1: the scan point of rendered pixel (r, c) lands on (r - 1, c - 1).
    np.testing.assert_allclose(M[r, c], truth.depth_m[r + 1, c + 1], rtol=1e-6)
    assert (M[:, -1] == 0).all() and (M[-1, :] == 0).all()


def test_kitti_annotated_and_right_view(synth_kitti):
    split = str(synth_kitti["splits"]["test_fog"])
    ds = open_dataset("kitti", _root(synth_kitti), split=split, gt="annotated", with_right=True)
    rp = Replay(_root(synth_kitti))
    s = ds[0]
    _, truth = rp.render("test_fog", 0, 0)
    right, _ = rp.render("test_fog", 0, 0, right=True)
    z = truth.depth_m
    ok = (z > 0) & (z < 255)
    assert np.array_equal(s.depth_m > 0, ok)
    assert np.abs(s.depth_m[ok] - z[ok]).max() <= 1 / 512 + 1e-6
    assert np.array_equal(s.right, right)
    assert s.baseline_m == pytest.approx(0.54, abs=1e-9)


def test_kitti_oxts_poses_match_the_cameras(synth_kitti):
    split = str(synth_kitti["splits"]["train"])
    ds = open_dataset("kitti", _root(synth_kitti), split=split, gt="none")
    rp = Replay(_root(synth_kitti))
    q, c = rp.sequences("train")[0]
    w = rp.writer
    poses = w.camera_poses(w.world_of(q), q, c)
    got = [ds[k].pose for k in range(2)]  # lines 0, 1 are frames 1, 2 (ends are left out)
    # OXTS poses live in a world whose origin is the drive's first IMU position.
    rel_loaded = np.linalg.inv(got[0]) @ got[1]
    rel_true = np.linalg.inv(poses[1]) @ poses[2]
    np.testing.assert_allclose(rel_loaded, rel_true, atol=1e-6)
    np.testing.assert_allclose(got[0][:3, :3], poses[1][:3, :3], atol=1e-9)


def test_kitti_split_lines_skip_drive_ends(synth_kitti):
    lines = synth_kitti["splits"]["train"].read_text().split("\n")
    frames = [int(ln.split()[1]) for ln in lines if ln]
    assert 0 not in frames and max(frames) == 2  # 4-frame drives: lines for frames 1 and 2
    test = synth_kitti["splits"]["test_clear"].read_text().split()
    assert test[1] == "0000000000" and test[2] == "l"


# --- KITTI 2015 -----------------------------------------------------------------------------


def test_kitti2015_disparity_is_exact(synth_kitti2015):
    m = synth_kitti2015
    ds = open_dataset("kitti2015", _root(m), split=str(m["splits"]["test_clear"]))
    noc = open_dataset("kitti2015", _root(m), split=str(m["splits"]["test_clear"]), disp="noc")
    rp = Replay(_root(m))
    s = ds[1]
    rgb, truth = rp.render("test_clear", 0, 2)  # scene 1, frame _10
    assert np.array_equal(s.image, rgb)
    f, B = truth.K[0, 0], 0.54
    z = truth.depth_m
    ok = z > 0
    assert np.array_equal(s.disp_px > 0, ok)
    np.testing.assert_allclose(s.disp_px[ok], f * B / z[ok], atol=1 / 512 + 1e-7)
    assert s.baseline_m == pytest.approx(B) and s.K[0, 0] == pytest.approx(f)
    np.testing.assert_allclose(s.depth_m[ok], z[ok], rtol=(1 / 512) / s.disp_px[ok].min() + 1e-6)
    n = noc[1].disp_px
    assert ((n > 0) <= ok).all() and (n > 0).sum() < ok.sum()
    np.testing.assert_array_equal(s.fg_mask, truth.instance > 0)


def test_kitti2015_has_frame_11_and_calib(synth_kitti2015):
    train = _root(synth_kitti2015) / "training"
    assert (train / "image_2" / "000000_11.png").exists() and (train / "image_3" / "000000_11.png").exists()
    assert (train / "calib_cam_to_cam" / "000000.txt").exists()
    line = synth_kitti2015["splits"]["train"].read_text().split("\n")[0].split()
    assert line == ["training/image_2/000000_10.png", "training/image_3/000000_10.png", "training/disp_occ_0/000000_10.png"]


# --- Cityscapes --------------------------------------------------------------------------------


def test_cityscapes_depth_from_disparity(synth_cityscapes):
    m = synth_cityscapes
    ds = open_dataset("cityscapes", _root(m), split=str(m["splits"]["test_night"]), with_right=True)
    rp = Replay(_root(m))
    s = ds[1]
    rgb, truth = rp.render("test_night", 0, 1)
    assert np.array_equal(s.image, rgb)
    z = truth.depth_m
    ok = z > 0
    d_true = truth.K[0, 0] * 0.209313 / z[ok]
    assert np.array_equal(s.disp_px > 0, ok)
    assert np.abs(s.disp_px[ok] - d_true).max() <= 1 / 512 + 1e-6
    # depth = B f / d: exact to the 1/512 px quantisation of the disparity.
    np.testing.assert_allclose(s.depth_m[ok], z[ok], rtol=0.5 / 256 / d_true.min() + 1e-6)
    assert s.key.startswith("test-night test-night_000000_")
    np.testing.assert_allclose(s.K, truth.K, atol=1e-9)


# --- DDAD ------------------------------------------------------------------------------------


@pytest.mark.parametrize("projection", ["dgp", "nearest"])
def test_ddad_lidar_reproduces_rendered_depth(synth_ddad, projection):
    m = synth_ddad
    ds = open_dataset("ddad", _root(m), split=str(m["splits"]["test_fog"]), projection=projection)
    rp = Replay(_root(m))
    s = ds[1]
    rgb, truth = rp.render("test_fog", 0, 1)
    assert np.array_equal(s.image, rgb)
    M = s.depth_m
    hit = M > 0
    assert hit.sum() > 200
    np.testing.assert_allclose(M[hit], truth.depth_m[hit], rtol=1e-9)
    np.testing.assert_allclose(s.pose, truth.pose, atol=1e-9)
    assert s.meta["n_points"] == hit.sum()


def test_ddad_json_mirrors_dgp(synth_ddad):
    import json

    root = _root(synth_ddad)
    ds = json.loads((root / "ddad.json").read_text())
    assert set(ds) == {"metadata", "scene_splits"} and set(ds["scene_splits"]) == {"0", "1", "2"}
    scene = json.loads((root / ds["scene_splits"]["0"]["filenames"][0]).read_text())
    assert set(scene) == {"data", "description", "log", "metadata", "name", "ontologies", "samples"}
    d = scene["data"][0]
    assert set(d) == {"datum", "id", "key", "next_key", "prev_key"}
    assert d["datum"]["point_cloud"]["point_format"] == ["X", "Y", "Z", "INTENSITY"]
    assert set(scene["samples"][0]) == {"calibration_key", "datum_keys", "id", "metadata"}
    calib = json.loads((root / "000000" / "calibration" / f"{scene['samples'][0]['calibration_key']}.json").read_text())
    assert calib["names"] == ["LIDAR", "CAMERA_01"] and set(calib["intrinsics"][1]) == {"cx", "cy", "fx", "fy", "skew"}
    with np.load(root / "000000" / d["datum"]["point_cloud"]["filename"]) as z:
        assert z.files == ["data"] and z["data"].dtype == np.float64 and z["data"].shape[1] == 4


# --- Mid-Air -----------------------------------------------------------------------------------


def test_midair_range_float16_and_pose(synth_midair):
    m = synth_midair
    ds = open_dataset("midair", _root(m), split=str(m["splits"]["test_fog"]), keep_range=True)
    rp = Replay(_root(m))
    s = ds[3]
    rgb, truth = rp.render("test_fog", 0, 3)
    assert np.abs(s.image.astype(int) - rgb.astype(int)).mean() < 3  # JPEG
    sky = truth.sky
    rng = s.meta["range_m"]
    np.testing.assert_array_equal(rng[~sky], truth.range_m[~sky].astype(np.float16).astype(np.float32))
    assert (rng[sky] == 32000).all()
    np.testing.assert_allclose(s.depth_m[~sky], truth.depth_m[~sky], rtol=2**-10)
    np.testing.assert_allclose(s.K, truth.K, atol=1e-12)
    # The loader's NED camera pose equals the rendered pose mapped into the NED world.
    q, c = rp.sequences("test_fog")[0]
    w = rp.writer
    world = w.world_of(q)
    from dsdtool.data.synth.write_midair import ned_streams

    rows = np.arange(4 * q.n_frames) / 100.0
    A = ned_streams(w.mid_body_poses(world, q, rows, c), world.R_enu, 100.0)["A"]
    np.testing.assert_allclose(s.pose, A @ truth.pose, atol=1e-6)


def test_midair_navigation_streams(synth_midair):
    root = _root(synth_midair)
    with h5py.File(root / "Kite_training" / "sunny" / "sensor_records.hdf5", "r") as h5:
        g = h5["trajectory_0000"]
        assert g["groundtruth"]["position"].attrs["sampling_frequency"] == 100.0
        n = len(g["camera_data"]["color_left"])
        assert len(g["groundtruth"]["position"]) == 4 * n
        assert g["camera_data"]["depth"][0] == b"depth/trajectory_0000/000000.PNG"
        pos = g["groundtruth"]["position"][()]
        att = g["groundtruth"]["attitude"][()]
        acc_gt = g["groundtruth"]["acceleration"][()]
        imu = g["imu"]["accelerometer"][()]
        assert g["imu"]["accelerometer"].attrs["init_bias_est"].shape == (1, 3)
        gps = g["gps"]["position"][()]
    np.testing.assert_allclose(pos[0], 0, atol=1e-12)  # the world starts at the trajectory start
    np.testing.assert_allclose(np.linalg.norm(att, axis=1), 1, atol=1e-12)
    # The accelerometer is q* (a - g) (g = 9.81 down) plus a small bias and noise.
    from dsdtool.data.midair import quat_wxyz_to_matrix

    spec = np.array([quat_wxyz_to_matrix(q).T @ (a - np.array([0, 0, 9.81])) for q, a in zip(att, acc_gt, strict=True)])
    assert np.abs(np.median(imu - spec, axis=0)).max() < 0.2
    assert spec[:, 2].mean() < -5  # thrust holds the drone up: the body z (down) reads negative
    assert gps.shape == (1, 3)  # 32 rows at 100 Hz: one 1 Hz fix
    err = gps - pos[::100]
    assert 0 < np.abs(err).max() < 10


def test_midair_camera_is_body_forward(synth_midair):
    # Mid-Air's camera axes are the body's (y, z, x) and the left camera is 0.5 m ahead of the body.
    ds = open_dataset("midair", _root(synth_midair), split=str(synth_midair["splits"]["train"]))
    s = ds[0]
    T_wb = s.meta["body_pose"]
    np.testing.assert_allclose(T_wb[:3, :3] @ np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]]), s.pose[:3, :3], atol=1e-12)
    np.testing.assert_allclose(np.linalg.inv(T_wb) @ s.pose[:, 3], [0.5, 0, 0, 1], atol=1e-9)
