"""Synthetic world: frames rendered per second at 320x96 and 640x192, and a whole KITTI write.

Goal (the demo's data): about 2,000 frames at 320x96 in a minute or two on 2 cores, i.e. with
the right view as well 2 x 2000 views / (2 cores x 120 s) = 16.7 views per second per core.
The baseline of each line is that needed rate; ratio > 1 means faster than needed.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time

import numpy as np

from dsdtool.data.synth import KITTI_RIG, DrivingWorld, render_frame, write_synthetic

NEEDED_VIEWS_PER_S = 2 * 2000 / (2 * 120.0)  # per core


def views_per_second(height: int, width: int, n: int) -> float:
    world = DrivingWorld(0, length_m=DrivingWorld.length_for(n / 10 + 2))
    poses = world.trajectory(np.arange(n) / 10.0, 0) @ KITTI_RIG.vehicle_to_cam()
    K = KITTI_RIG.K(height, width)
    render_frame(world, poses[0], K, height, width)  # warm-up (lazy tables)
    t0 = time.process_time()
    for p in poses:
        render_frame(world, p, K, height, width)
    return n / (time.process_time() - t0)


def main() -> None:
    quick = os.environ.get("DSD_BENCH_QUICK") == "1"
    for (h, w), n in (((96, 320), 10 if quick else 40), ((192, 640), 4 if quick else 15)):
        r = views_per_second(h, w, n)
        print(f"synth render {w}x{h} (1 view, clear, 1 core CPU time): {r:.1f} views/s vs {NEEDED_VIEWS_PER_S:.1f} needed "
              f"-> ratio {r / NEEDED_VIEWS_PER_S:.2f}x (goal >= 1x at 320x96: 2000 stereo frames in 120 s on 2 cores)", flush=True)
    frames = 20 if quick else 100
    out = tempfile.mkdtemp(prefix="bench_synth_")
    try:
        t0 = time.perf_counter()
        m = write_synthetic(out, fmt="kitti", frames=frames, val_frames=0, test_frames=frames // 5, seq_frames=25,
                            conditions=("clear", "fog", "night", "rain", "domain"), workers=2)
        dt = time.perf_counter() - t0
    finally:
        shutil.rmtree(out, ignore_errors=True)
    n = sum(m["frames"].values())
    per_2000 = dt / n * 2000
    print(f"synth write kitti 320x96 stereo+lidar, 2 workers: {n} frames ({frames} train + {frames // 5} x 5 conditions) "
          f"in {dt:.1f} s = {per_2000:.0f} s per 2000 frames vs 120 s -> ratio {120.0 / per_2000:.2f}x (goal >= 1x)")


if __name__ == "__main__":
    main()
