"""Dataset loaders: samples/s through ``ds[i]`` vs reading the same files with cv2 (and np) alone.

For each format a small dataset is written to a temporary folder at the real resolution
(KITTI 1242x375, KITTI 2015 1242x375 pairs, Cityscapes 2048x1024, DDAD 1936x1216 JPEG +
40k-point LiDAR, Mid-Air 1024x1024 JPEG + float16 depth, a folder of 640x480 PNGs). The
baseline decodes exactly the files the loader reads (cv2.imread / IMREAD_UNCHANGED, np.load for
the point cloud) and nothing else; the loader also converts to RGB, decodes units, builds K,
depth, masks and poses. Goal: loader throughput >= 0.8x the baseline's. A second figure times
the Velodyne projection against Monodepth2's generate_depth_map logic (duplicate loop) on a
120k-point scan; the two maps are also checked to be identical.

Frames per format: 24 (DSD_BENCH_QUICK=1: 6). Each timing is the best of 5 passes, loader and
baseline alternating.
"""

from __future__ import annotations

import os

# One BLAS/OpenMP thread for both sides: the machine's cores are shared, and a per-scan
# BLAS call with many threads measures thread start-up rather than the code.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from collections import Counter  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import h5py  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dsdtool.benchmark.reference import best_of, interleaved  # noqa: E402
from dsdtool.data import open_dataset  # noqa: E402
from dsdtool.data.kitti import project_velodyne  # noqa: E402

QUICK = os.environ.get("DSD_BENCH_QUICK") == "1"
N = 6 if QUICK else 24
RNG = np.random.default_rng(0)


def texture(h: int, w: int) -> np.ndarray:
    """A natural-ish image: smooth colour blobs plus fine noise (compresses like a photo, roughly)."""
    low = RNG.integers(0, 255, (max(h // 16, 2), max(w // 16, 2), 3), dtype=np.uint8)
    img = cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC).astype(np.int16)
    img += RNG.integers(-12, 12, (h, w, 3), dtype=np.int16)
    return np.clip(img, 0, 255).astype(np.uint8)


def sparse_u16(h: int, w: int, frac: float, lo: int, hi: int) -> np.ndarray:
    m = np.zeros((h, w), np.uint16)
    mask = RNG.random((h, w)) < frac
    m[mask] = RNG.integers(lo, hi, int(mask.sum()))
    return m


# --- writers (the real layouts, minimal content) ---------------------------------------------


KITTI_P2 = [721.5377, 0, 609.5593, 44.85728, 0, 721.5377, 172.854, 0.2163791, 0, 0, 1, 0.002745884]
KITTI_P3 = [721.5377, 0, 609.5593, -339.5242, 0, 721.5377, 172.854, 2.199936, 0, 0, 1, 0.002729905]
VELO_R = [7.533745e-03, -9.999714e-01, -6.166020e-04, 1.480249e-02, 7.280733e-04, -9.998902e-01, 9.998621e-01, 7.523790e-03, 1.480755e-02]
VELO_T = [-4.069766e-03, -7.631618e-02, -2.717806e-01]


def write_kitti(root: Path) -> tuple[list[tuple[Path, ...]], Path]:
    date, drive = "2011_09_26", "2011_09_26_drive_0001_sync"
    d = root / date
    (d / drive / "image_02" / "data").mkdir(parents=True)
    (d / drive / "proj_depth" / "groundtruth" / "image_02").mkdir(parents=True)
    (d / drive / "velodyne_points" / "data").mkdir(parents=True)
    j = lambda a: " ".join(map(str, a))  # noqa: E731
    (d / "calib_cam_to_cam.txt").write_text(
        f"calib_time: 09-Jan-2012 13:57:47\nS_rect_02: 1.242000e+03 3.750000e+02\n"
        f"R_rect_00: {j([9.999239e-01, 9.837760e-03, -7.445048e-03, -9.869795e-03, 9.999421e-01, -4.278459e-03, 7.402527e-03, 4.351614e-03, 9.999631e-01])}\n"
        f"P_rect_02: {j(KITTI_P2)}\nP_rect_03: {j(KITTI_P3)}\n"
    )
    (d / "calib_velo_to_cam.txt").write_text(f"R: {j(VELO_R)}\nT: {j(VELO_T)}\n")
    files = []
    for f in range(N):
        img = d / drive / "image_02" / "data" / f"{f:010d}.png"
        gt = d / drive / "proj_depth" / "groundtruth" / "image_02" / f"{f:010d}.png"
        cv2.imwrite(str(img), texture(375, 1242))
        cv2.imwrite(str(gt), sparse_u16(375, 1242, 0.05, 256, 80 * 256))
        files.append((img, gt))
    scan = d / drive / "velodyne_points" / "data" / "0000000000.bin"
    n = 120_000
    az = RNG.uniform(-np.pi, np.pi, n)
    el = RNG.uniform(-0.43, 0.035, n)
    r = RNG.uniform(3, 80, n)
    pts = np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el) - 1.7, RNG.random(n)])
    pts.astype(np.float32).tofile(scan)
    split = root / "split.txt"
    split.write_text("".join(f"{date}/{drive} {f} l\n" for f in range(N)))
    return files, split


def write_kitti2015(root: Path) -> list[tuple[Path, ...]]:
    tr = root / "training"
    for s in ("image_2", "image_3", "disp_occ_0", "obj_map", "calib_cam_to_cam"):
        (tr / s).mkdir(parents=True)
    files = []
    for i in range(N):
        k = f"{i:06d}_10"
        paths = tuple(tr / s / f"{k}.png" for s in ("image_2", "image_3", "disp_occ_0", "obj_map"))
        cv2.imwrite(str(paths[0]), texture(375, 1242))
        cv2.imwrite(str(paths[1]), texture(375, 1242))
        cv2.imwrite(str(paths[2]), sparse_u16(375, 1242, 0.4, 256, 150 * 256))
        cv2.imwrite(str(paths[3]), (RNG.random((375, 1242)) < 0.1).astype(np.uint8))
        (tr / "calib_cam_to_cam" / f"{i:06d}.txt").write_text(
            f"P_rect_02: {' '.join(map(str, KITTI_P2))}\nP_rect_03: {' '.join(map(str, KITTI_P3))}\n"
        )
        files.append(paths)
    return files


def write_cityscapes(root: Path) -> list[tuple[Path, ...]]:
    cam = {"extrinsic": {"baseline": 0.209313, "pitch": 0.038, "roll": 0, "x": 1.7, "y": 0.1, "z": 1.18, "yaw": -0.0195},
           "intrinsic": {"fx": 2262.52, "fy": 2265.30, "u0": 1096.98, "v0": 513.137}}
    files = []
    for i in range(N):
        name = f"frankfurt_000000_{i:06d}"
        paths = []
        for t, ext in (("leftImg8bit", "png"), ("disparity", "png"), ("camera", "json")):
            p = root / t / "val" / "frankfurt" / f"{name}_{t}.{ext}"
            p.parent.mkdir(parents=True, exist_ok=True)
            paths.append(p)
        cv2.imwrite(str(paths[0]), texture(1024, 2048))
        cv2.imwrite(str(paths[1]), sparse_u16(1024, 2048, 0.8, 1, 120 * 256))
        paths[2].write_text(json.dumps(cam))
        files.append(tuple(paths[:2]))
    return files


def write_ddad(root: Path) -> list[tuple[Path, ...]]:
    scene = root / "000000"
    (scene / "rgb" / "CAMERA_01").mkdir(parents=True)
    (scene / "point_cloud" / "lidar").mkdir(parents=True)
    (scene / "calibration").mkdir()
    ident = {"rotation": {"qw": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0}, "translation": {"x": 0.0, "y": 0.0, "z": 0.0}}
    # camera looking along the vehicle x axis: x_cam = -y_veh, y_cam = -z_veh, z_cam = x_veh
    cam_pose = {"rotation": {"qw": 0.5, "qx": -0.5, "qy": 0.5, "qz": -0.5}, "translation": {"x": 1.6, "y": 0.0, "z": 1.4}}
    (scene / "calibration" / "c.json").write_text(json.dumps({
        "names": ["lidar", "CAMERA_01"],
        "intrinsics": [{"fx": 0, "fy": 0, "cx": 0, "cy": 0, "skew": 0}, {"fx": 2181.5, "fy": 2181.5, "cx": 928.0, "cy": 615.7, "skew": 0}],
        "extrinsics": [ident, cam_pose],
    }))
    samples, data, files = [], [], []
    for i in range(N):
        img = scene / "rgb" / "CAMERA_01" / f"{i}.jpg"
        pc = scene / "point_cloud" / "lidar" / f"{i}.npz"
        cv2.imwrite(str(img), texture(1216, 1936), [cv2.IMWRITE_JPEG_QUALITY, 92])
        n = 40_000
        arr = np.zeros(n, dtype=[("X", "<f8"), ("Y", "<f8"), ("Z", "<f8"), ("INTENSITY", "<f8")])
        arr["X"], arr["Y"], arr["Z"] = RNG.uniform(-100, 100, n), RNG.uniform(-100, 100, n), RNG.uniform(-1, 5, n)
        np.savez_compressed(pc, data=arr)
        samples.append({"calibration_key": "c", "datum_keys": [f"l{i}", f"c{i}"], "id": {"timestamp": "2019-06-27T14:04:10Z"}})
        data.append({"key": f"l{i}", "id": {"name": "lidar"}, "datum": {"point_cloud": {"filename": f"point_cloud/lidar/{i}.npz", "pose": ident}}})
        data.append({"key": f"c{i}", "id": {"name": "CAMERA_01", "timestamp": "2019-06-27T14:04:10Z"},
                     "datum": {"image": {"filename": f"rgb/CAMERA_01/{i}.jpg", "pose": cam_pose, "height": 1216, "width": 1936}}})
        files.append((img, pc))
    (scene / "scene_x.json").write_text(json.dumps({"samples": samples, "data": data}))
    (root / "ddad.json").write_text(json.dumps({"scene_splits": {"1": {"filenames": ["000000/scene_x.json"]}}}))
    return files


def write_midair(root: Path) -> list[tuple[Path, ...]]:
    c = root / "sunny"
    (c / "color_left" / "trajectory_0000").mkdir(parents=True)
    (c / "depth" / "trajectory_0000").mkdir(parents=True)
    files, left, depth = [], [], []
    for i in range(N):
        img = c / "color_left" / "trajectory_0000" / f"{i:06d}.JPEG"
        dp = c / "depth" / "trajectory_0000" / f"{i:06d}.PNG"
        cv2.imwrite(str(img), texture(1024, 1024), [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(dp), RNG.uniform(5, 400, (1024, 1024)).astype(np.float16).view(np.uint16))
        left.append(f"color_left/trajectory_0000/{i:06d}.JPEG".encode())
        depth.append(f"depth/trajectory_0000/{i:06d}.PNG".encode())
        files.append((img, dp))
    n_gt = 4 * N + 4
    with h5py.File(c / "sensor_records.hdf5", "w") as h5:
        g = h5.create_group("trajectory_0000")
        g.create_dataset("camera_data/color_left", data=np.array(left))
        g.create_dataset("camera_data/depth", data=np.array(depth))
        g.create_dataset("groundtruth/position", data=RNG.normal(size=(n_gt, 3)))
        g.create_dataset("groundtruth/attitude", data=np.tile([1.0, 0, 0, 0], (n_gt, 1)))
        g.create_dataset("imu/accelerometer", data=np.zeros((n_gt, 3)))
        g.create_dataset("gps/position", data=np.zeros((2, 3)))
    return files


def write_folder(root: Path) -> list[tuple[Path, ...]]:
    root.mkdir(parents=True)
    files = []
    for i in range(N):
        p = root / f"{i:04d}.png"
        cv2.imwrite(str(p), texture(480, 640))
        files.append((p,))
    (root / "intrinsics.json").write_text(json.dumps({"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0}))
    return files


def cv2_only(files):
    def run():
        for group in files:
            for p in group:
                p = str(p)
                if p.endswith(".npz"):
                    with np.load(p) as z:
                        z["data"]
                elif "depth" in p or "disp" in p or "groundtruth" in p or "obj_map" in p:
                    cv2.imread(p, cv2.IMREAD_UNCHANGED)
                else:
                    cv2.imread(p, cv2.IMREAD_COLOR)
    return run


def loader(ds):
    def run():
        for i in range(len(ds)):
            ds[i]
    return run


def monodepth2_loop(velo, P, shape, vel_depth):
    """Monodepth2's generate_depth_map after the calibration reads (its duplicate loop included)."""
    velo = velo.astype(np.float64).copy()
    velo[:, 3] = 1.0
    velo = velo[velo[:, 0] >= 0, :]
    pts = np.dot(P, velo.T).T
    pts[:, :2] = pts[:, :2] / pts[:, 2][..., np.newaxis]
    if vel_depth:
        pts[:, 2] = velo[:, 0]
    pts[:, 0] = np.round(pts[:, 0]) - 1
    pts[:, 1] = np.round(pts[:, 1]) - 1
    ok = (pts[:, 0] >= 0) & (pts[:, 1] >= 0) & (pts[:, 0] < shape[1]) & (pts[:, 1] < shape[0])
    pts = pts[ok, :]
    depth = np.zeros(shape)
    depth[pts[:, 1].astype(int), pts[:, 0].astype(int)] = pts[:, 2]
    inds = pts[:, 1] * (shape[1] - 1) + pts[:, 0] - 1
    for dd in [item for item, count in Counter(inds).items() if count > 1]:
        g = np.where(inds == dd)[0]
        depth[int(pts[g[0], 1]), int(pts[g[0], 0])] = pts[g, 2].min()
    depth[depth < 0] = 0
    return depth


def main() -> None:
    with tempfile.TemporaryDirectory(prefix="dsd_bench_loaders_") as tmp:
        tmp = Path(tmp)
        kitti_files, kitti_split = write_kitti(tmp / "kitti")
        cases = [
            ("kitti (annotated GT)", open_dataset("kitti", tmp / "kitti", str(kitti_split), gt="annotated", pose=False), kitti_files),
            ("kitti2015", open_dataset("kitti2015", tmp / "sf", None) if write_kitti2015(tmp / "sf") else None, None),
            ("cityscapes", None, write_cityscapes(tmp / "cs")),
            ("ddad", None, write_ddad(tmp / "ddad")),
            ("midair", None, write_midair(tmp / "midair")),
            ("folder", None, write_folder(tmp / "folder")),
        ]
        kitti2015_files = sorted(
            [tuple(tmp / "sf" / "training" / s / p.name for s in ("image_2", "image_3", "disp_occ_0", "obj_map"))
             for p in (tmp / "sf" / "training" / "image_2").glob("*.png")]
        )
        opened = {
            "cityscapes": lambda: open_dataset("cityscapes", tmp / "cs"),
            "ddad": lambda: open_dataset("ddad", tmp / "ddad"),
            "midair": lambda: open_dataset("midair", tmp / "midair"),
            "folder": lambda: open_dataset("folder", tmp / "folder"),
        }
        for name, ds, files in cases:
            if name == "kitti2015":
                files = kitti2015_files
            if ds is None:
                ds = opened[name]()
            base, ours = cv2_only(files), loader(ds)
            base()  # warm the page cache for both
            t_base, t_ours = interleaved(base, ours)
            n = len(ds)
            print(f"loader {name} ({n} samples): {n / t_ours:.1f} samples/s vs cv2/np alone {n / t_base:.1f} samples/s "
                  f"-> ratio {t_base / t_ours:.2f}x (goal >= 0.8x)", flush=True)

        scan = next((tmp / "kitti").glob("*/*/velodyne_points/data/*.bin"))
        velo = np.fromfile(scan, np.float32).reshape(-1, 4)
        rect = np.eye(4)
        rect[:3, :3] = np.array([9.999239e-01, 9.837760e-03, -7.445048e-03, -9.869795e-03, 9.999421e-01, -4.278459e-03,
                                 7.402527e-03, 4.351614e-03, 9.999631e-01]).reshape(3, 3)
        v2c = np.eye(4)
        v2c[:3, :3], v2c[:3, 3] = np.reshape(VELO_R, (3, 3)), VELO_T
        P = np.reshape(KITTI_P2, (3, 4)) @ rect @ v2c
        same = np.array_equal(project_velodyne(velo, P, (375, 1242), vel_depth=True), monodepth2_loop(velo, P, (375, 1242), True).astype(np.float32))
        t_ours = best_of(lambda: project_velodyne(velo, P, (375, 1242), vel_depth=True))
        t_ref = best_of(lambda: monodepth2_loop(velo, P, (375, 1242), True))
        print(f"velodyne projection (120k points, 1242x375): {1e3 * t_ours:.1f} ms vs Monodepth2 loop {1e3 * t_ref:.1f} ms "
              f"-> ratio {t_ref / t_ours:.2f}x faster (goal >= 1.0x); identical maps: {same}", flush=True)


if __name__ == "__main__":
    main()
