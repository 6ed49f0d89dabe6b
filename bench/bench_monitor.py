"""`dsdtool monitor`'s per-frame latency against the bare depth network, in one run.

For Monodepth2-18 (random weights) at 320x96 (the demo's) and 640x192: a stream of frames at
the network's input size (a camera set to it: the resize is a no-op), batch 1, the I2I on X3
at its default (the paper's ngf 64), fitted briefly on a few frames (latency does not depend on
what it learnt). ``monitor`` latency (frames.csv ``latency_ms``: the network, the detector and
the alarm rule, from the decoded frame to the decision) vs the bare ``net(x)`` forward of the
same decoded frames (goal: p50 <= 1.3x; the I2I's U-Net is the only extra network), p50 and p99
over 200 frames (40 with DSD_BENCH_QUICK=1). The two are run interleaved in blocks of frames
so that a change in the host's speed touches both alike.
"""

from __future__ import annotations

import csv
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from bench_extract import make_images

from dsdtool.cache.extract import ExtractConfig, extract
from dsdtool.data.base import DatasetRef
from dsdtool.models import load_mde
from dsdtool.models.monodepth2 import Monodepth2, image_to_input, save_monodepth2


def _fit_i2i(tmp: Path, weights: Path, height: int, width: int) -> Path:
    from dsdtool.cache.reader import FeatureCache
    from dsdtool.detectors.fitting import fit_detector
    from dsdtool.detectors.i2i import I2IConfig, I2IDetector

    root = tmp / f"train_{width}"
    make_images(root, 8, hw=(height, width))
    cache = extract(ExtractConfig(data=DatasetRef("folder", root), mde=weights, out=tmp / f"cache_{width}",
                                  layers=("X3",)), quiet=True)
    det = I2IDetector(I2IConfig(layer="X3", epochs=1, decay_epochs=1, batch_size=4))
    folder = tmp / f"i2i_{width}"
    fit_detector(det, FeatureCache.open(cache), folder, val=FeatureCache.open(cache), seed=0)
    return folder


def _monitor(weights: Path, model: Path, source: Path, out: Path) -> list[float]:
    from dsdtool.monitor.run import MonitorConfig, run_monitor

    run_monitor(MonitorConfig(source=str(source), out=out, model=model, mde=weights, detector="i2i", overwrite=True),
                quiet=True)
    with open(out / "frames.csv", newline="") as f:
        return [float(r["latency_ms"]) for r in csv.DictReader(f)]


def _bare(mde, source: Path) -> list[float]:
    from PIL import Image

    times = []
    with torch.no_grad():
        for p in sorted(source.glob("*.png")):
            img = np.asarray(Image.open(p).convert("RGB"))
            t0 = time.perf_counter()
            x = torch.from_numpy(image_to_input(img, mde.height, mde.width)[None])
            mde.net(x)
            times.append(1e3 * (time.perf_counter() - t0))
    return times


def bench(tmp: Path, height: int, width: int, n: int, blocks: int = 4) -> None:
    torch.manual_seed(0)
    weights = save_monodepth2(Monodepth2(18), tmp / f"mde_{width}", height=height, width=width, use_stereo=False)
    model = _fit_i2i(tmp, weights, height, width)
    mde = load_mde(weights)
    per = n // blocks
    mon, bare = [], []
    for b in range(blocks):  # interleaved: a block of the monitor, then the same frames bare
        src = tmp / f"stream_{width}_{b}"
        make_images(src, per, hw=(height, width))
        _bare(mde, src)  # warm-up of this block's kernels, not timed
        mon += _monitor(weights, model, src, tmp / f"mon_{width}_{b}")[1:]  # the first frame loads kernels
        bare += _bare(mde, src)[1:]
    pm, pb = np.percentile(mon, [50, 99]), np.percentile(bare, [50, 99])
    print(f"monitor latency, Monodepth2-18 + I2I X3 (ngf 64) at {width}x{height}, batch 1, {len(mon)} frames: "
          f"p50 {pm[0]:.1f} ms, p99 {pm[1]:.1f} ms vs bare net(x) p50 {pb[0]:.1f} ms, p99 {pb[1]:.1f} ms "
          f"-> ratio {pm[0] / pb[0]:.2f}x at p50, {pm[1] / pb[1]:.2f}x at p99 (goal <= 1.3x)")


def main() -> None:
    quick = os.environ.get("DSD_BENCH_QUICK") == "1"
    n = 40 if quick else 200
    torch.set_num_threads(min(2, os.cpu_count() or 1))
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        bench(tmp, 96, 320, n)
        bench(tmp, 192, 640, n)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
