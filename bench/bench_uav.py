"""UAV scale recovery, per frame at 640x192 on 2 OpenCV threads (a drone flight over textured ground).

1. scale step (vectorised) vs the same math as a per-match Python loop; goal <= 2 ms/frame
   (the UAV paper reports 97.7 ms).
2. SIFT matching + scale step as `uav scale` runs it (each frame detected once, its features
   reused as the next frame's reference) vs a plain pipeline (detect both frames, ratio test,
   RANSAC, then the same scale step); goal <= 60 ms/frame (the UAV paper: 112.3 + 97.7 ms).
3. ORB in the same pipeline: time and scale accuracy against SIFT.

Oracle relative depth (ground truth / 7.3) and exact poses, so the scale error is the
matcher's. Frames: 40 (DSD_BENCH_QUICK=1: 12). Each timing is the best of 3 passes; the CPU
time with one OpenCV thread is printed beside the wall time, since wall times on a shared,
loaded machine move with the load.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dsdtool.benchmark.reference import best_of  # noqa: E402
from dsdtool.uav.geometry import ScaleOptions, estimate_scale  # noqa: E402
from dsdtool.uav.matching import FeatureMatcher  # noqa: E402
from tests._helpers.uav import scene  # noqa: E402

H, W = 192, 640
TRUE_SCALE = 7.3


def loop_scale(xy_ref, xy_cur, d_ref, d_cur, K, pose_ref, pose_cur) -> float:
    """The scale step written match by match (what a direct transcription of the method does)."""
    Kinv = np.linalg.inv(K)
    t_abs = pose_cur[:3, 3] - pose_ref[:3, 3]
    u = t_abs / np.linalg.norm(t_abs)
    lengths = []
    for (x0, y0), (x1, y1) in zip(xy_ref, xy_cur, strict=True):
        z0 = bilinear(d_ref, x0, y0)
        z1 = bilinear(d_cur, x1, y1)
        if not (z0 > 0 and z1 > 0):
            continue
        X0 = z0 * (Kinv @ np.array([x0, y0, 1.0]))
        X1 = z1 * (Kinv @ np.array([x1, y1, 1.0]))
        t = pose_ref[:3, :3] @ X0 - pose_cur[:3, :3] @ X1
        lengths.append(float(t @ u))
    lengths = np.array(lengths)
    med = np.median(lengths)
    mad = 1.4826 * np.median(np.abs(lengths - med))
    return float(np.linalg.norm(t_abs) / lengths[np.abs(lengths - med) <= 3 * mad].mean())


def bilinear(d, x, y) -> float:
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    fx, fy = x - x0, y - y0
    if x0 < 0 or y0 < 0 or x0 + 1 >= d.shape[1] or y0 + 1 >= d.shape[0]:
        return 0.0
    return float((d[y0, x0] * (1 - fx) + d[y0, x0 + 1] * fx) * (1 - fy)
                 + (d[y0 + 1, x0] * (1 - fx) + d[y0 + 1, x0 + 1] * fx) * fy)


def plain_pair(img0, img1, K, sift, bf):
    """Textbook SIFT pipeline for one pair: detect both, k-NN, ratio 0.8, essential RANSAC."""
    g0, g1 = cv2.cvtColor(img0, cv2.COLOR_RGB2GRAY), cv2.cvtColor(img1, cv2.COLOR_RGB2GRAY)
    k0, d0 = sift.detectAndCompute(g0, None)
    k1, d1 = sift.detectAndCompute(g1, None)
    good = [m for m, n in bf.knnMatch(d0, d1, k=2) if m.distance < 0.8 * n.distance]
    p0 = np.float64([k0[m.queryIdx].pt for m in good])
    p1 = np.float64([k1[m.trainIdx].pt for m in good])
    _, mask = cv2.findEssentialMat(p0, p1, K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
    keep = mask.ravel().astype(bool)
    return p0[keep], p1[keep]


def cpu_single_thread(fn, repeat: int = 3) -> float:
    """CPU seconds of ``fn`` with one OpenCV thread: on a shared, loaded machine the stable figure
    (an upper bound of the wall time on a free core; two threads only lower the wall time)."""
    cv2.setNumThreads(1)
    try:
        return best_of(fn, repeat, clock=time.process_time)
    finally:
        cv2.setNumThreads(2)


def main() -> None:
    cv2.setNumThreads(2)
    quick = os.environ.get("DSD_BENCH_QUICK") == "1"
    n = 12 if quick else 40
    K = scene.intrinsics(W, H, 371.0, 369.0)
    tex = scene.make_texture(0)
    poses = scene.flight(n + 1, pitch_amp_deg=5, roll_amp_deg=8, yaw_rate_dps=10, period_s=1.2)
    frames = [scene.render(tex, K, p, (H, W)) for p in poses]
    imgs = [f[0] for f in frames]
    rels = [f[1] / TRUE_SCALE for f in frames]

    def ours(method):
        fm = FeatureMatcher(method)
        out = []

        def run():
            out.clear()
            ref = fm.detect(imgs[0], mask=rels[0] > 0)
            for i in range(1, n + 1):
                cur = fm.detect(imgs[i], mask=rels[i] > 0)
                m = fm.match(ref, cur, K)
                out.append(estimate_scale(m.xy_ref, m.xy_cur, rels[i - 1], rels[i], K, poses[i - 1], poses[i]))
                ref = cur
        return run, out

    sift = cv2.SIFT_create(nfeatures=1000)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    plain_out = []

    def plain():
        plain_out.clear()
        for i in range(1, n + 1):
            a, b = plain_pair(imgs[i - 1], imgs[i], K, sift, bf)
            plain_out.append(estimate_scale(a, b, rels[i - 1], rels[i], K, poses[i - 1], poses[i]))

    run_sift, res_sift = ours("sift")
    run_orb, res_orb = ours("orb")
    t_sift = best_of(run_sift) / n * 1e3
    t_plain = best_of(plain) / n * 1e3
    t_orb = best_of(run_orb) / n * 1e3
    c_sift = cpu_single_thread(run_sift) / n * 1e3
    c_plain = cpu_single_thread(plain) / n * 1e3
    c_orb = cpu_single_thread(run_orb) / n * 1e3

    # Scale step alone on the SIFT matches of every pair.
    fm = FeatureMatcher("sift")
    feats = [fm.detect(im) for im in imgs]
    matches = [fm.match(feats[i - 1], feats[i], K) for i in range(1, n + 1)]
    n_match = int(np.mean([len(m) for m in matches]))

    def vec():
        for i, m in enumerate(matches, start=1):
            estimate_scale(m.xy_ref, m.xy_cur, rels[i - 1], rels[i], K, poses[i - 1], poses[i])

    def loop():
        for i, m in enumerate(matches, start=1):
            loop_scale(m.xy_ref, m.xy_cur, rels[i - 1], rels[i], K, poses[i - 1], poses[i])

    t_vec = best_of(vec) / n * 1e3
    t_loop = best_of(loop, repeat=1) / n * 1e3
    c_vec = cpu_single_thread(vec) / n * 1e3
    agree = abs(loop_scale(matches[0].xy_ref, matches[0].xy_cur, rels[0], rels[1], K, poses[0], poses[1])
                / estimate_scale(matches[0].xy_ref, matches[0].xy_cur, rels[0], rels[1], K, poses[0], poses[1],
                                 ScaleOptions(weighting="none")).scale - 1)

    def err(results):
        e = [abs(r.scale / TRUE_SCALE - 1) if r.ok else 1.0 for r in results]
        return 100 * float(np.median(e)), 100 * float(np.max(e))

    e_sift, e_orb, e_plain = err(res_sift), err(res_orb), err(plain_out)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"(640x192, {n} frames; wall = best of 3 with 2 OpenCV threads; cpu = CPU time with 1 thread, "
          f"stable under load; 1-min load average {load:.1f} on {os.cpu_count()} cores)")
    print(f"scale step ({n_match} matches/frame): {t_vec:.2f} ms/frame vs per-match loop {t_loop:.1f} ms/frame "
          f"-> ratio {t_vec / t_loop:.3f}x (goal <= 2 ms/frame; seed 97.7 ms); cpu {c_vec:.2f} ms; "
          f"loop agrees to {agree:.1e}")
    print(f"sift matching + scale: {t_sift:.1f} ms/frame vs plain sift+ratio+ransac+scale {t_plain:.1f} ms/frame "
          f"-> ratio {t_sift / t_plain:.2f}x (goal <= 60 ms/frame; seed 112.3 + 97.7 ms); cpu {c_sift:.1f} vs "
          f"{c_plain:.1f} ms -> {c_sift / c_plain:.2f}x; scale error median {e_sift[0]:.2f} % max {e_sift[1]:.2f} % "
          f"(plain {e_plain[0]:.2f} %)")
    print(f"orb matching + scale: {t_orb:.1f} ms/frame vs sift {t_sift:.1f} ms/frame -> ratio {t_orb / t_sift:.2f}x "
          f"(faster option); cpu {c_orb:.1f} vs {c_sift:.1f} ms; scale error median {e_orb[0]:.2f} % "
          f"max {e_orb[1]:.2f} % vs sift {e_sift[0]:.2f} % max {e_sift[1]:.2f} %")

if __name__ == "__main__":
    main()
