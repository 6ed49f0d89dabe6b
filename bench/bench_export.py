"""Export: per-frame latency of an exported i2i (X3) through onnxruntime vs the PyTorch path, batch 1, CPU.

Lines (each measured side by side in this run, on the same frames, the two paths taking turns in
blocks of BLOCK frames, so a change of the host's speed hits both alike and neither runs while the
other's idle threads still spin):
- export i2i X3 @WxH: p50 / p99 ms of ``OnnxEngine`` (the file ``dsdtool export --format onnx``
  writes, run by ``dsdtool monitor --model FILE.onnx``) vs ``FrameScorer`` (the PyTorch path of
  ``dsdtool monitor``: the network, the taps rounded to float16, the detector's own ``score`` on
  a one-row cache). Both include the frame's resize to the network's input. No goal: the line
  says what deploying the file costs or saves on this CPU.

Random Monodepth2-18 weights (seed 0) at 640x192 and 320x96; the I2I (pix2pix defaults: ngf 64)
fit for one epoch on four random frames (latency does not depend on what it learnt).
DSD_BENCH_QUICK=1: 30 frames a size instead of 200.
"""

from __future__ import annotations

import logging
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

QUICK = os.environ.get("DSD_BENCH_QUICK") == "1"
FRAMES = 30 if QUICK else 200
WARMUP = 3
BLOCK = 10
SIZES = ((192, 640), (96, 320))  # (H, W)


def _world(root: Path, height: int, width: int):
    """A random Monodepth2 at height x width, a cache of four random frames, an i2i X3 fit on it."""
    from dsdtool.cache.reader import FeatureCache
    from dsdtool.cache.spec import CacheSpec
    from dsdtool.cache.writer import CacheWriter
    from dsdtool.detectors.fitting import fit_detector
    from dsdtool.detectors.i2i import I2IConfig, I2IDetector
    from dsdtool.models import load_mde
    from dsdtool.models.monodepth2 import Monodepth2, save_monodepth2

    torch.manual_seed(0)
    mde_dir = save_monodepth2(Monodepth2(18).eval(), root / "mde", height=height, width=width, use_stereo=False)
    mde = load_mde(mde_dir)
    x = torch.rand(4, 3, height, width, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        f = mde.features(x)
    spec = CacheSpec(dataset="bench", split="train", model=str(mde_dir), model_sha256=mde.sha256, height=height,
                     width=width, layer_shapes={"X3": tuple(f["X3"].shape[1:])}, has_gt=False, row_start=0,
                     row_stop=4, n_total=4)
    wr = CacheWriter.open(root / "train.h5", spec, [f"k{i}" for i in range(4)])
    wr.append({"X3": f["X3"].numpy(), "disp": f["disp"].numpy(), "native_hw": np.tile([[height, width]], (4, 1)).astype(np.int32),
               "K": np.tile(np.eye(3), (4, 1, 1))})
    path = wr.finalize()
    wr.close()
    fit_detector(I2IDetector(I2IConfig(layer="X3", epochs=1, decay_epochs=0, batch_size=2)), FeatureCache.open(path),
                 root / "i2i", seed=0)
    return mde_dir, root / "i2i"


def _percentiles(ms: list[float]) -> tuple[float, float]:
    p50, p99 = np.percentile(np.asarray(ms), [50, 99])
    return float(p50), float(p99)


def bench_size(height: int, width: int) -> None:
    from dsdtool.models import load_mde
    from dsdtool.monitor.export import ExportConfig, export
    from dsdtool.monitor.model import load_detector
    from dsdtool.monitor.onnx_engine import OnnxEngine
    from dsdtool.monitor.run import MonitorConfig
    from dsdtool.monitor.scorer import FrameScorer

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        mde_dir, model = _world(root, height, width)
        t0 = time.perf_counter()
        s = export(ExportConfig(mde=mde_dir, detector="i2i", model=model, out=root / "i2i.onnx", format="onnx",
                                threshold=1.0))
        export_s = time.perf_counter() - t0
        onnx = OnnxEngine(MonitorConfig(source=".", out=root / "m", model=root / "i2i.onnx"))
        det, _ = load_detector(model, "i2i", None)
        torch_path = FrameScorer(load_mde(mde_dir), det)
        rng = np.random.default_rng(2)
        frames = [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(FRAMES + WARMUP)]
        times: dict[str, list[float]] = {"onnx": [], "torch": []}
        got: dict[str, dict[int, float]] = {"onnx": {}, "torch": {}}
        for _, engine in (("onnx", onnx), ("torch", torch_path)):  # warm-up
            for i in range(WARMUP):
                engine(frames[i], i, "f")
        for start in range(WARMUP, len(frames), BLOCK):
            for name, engine in (("onnx", onnx), ("torch", torch_path)):
                for i in range(start, min(start + BLOCK, len(frames))):
                    t0 = time.perf_counter()
                    got[name][i] = engine(frames[i], i, "f").scores["X3-mean"]
                    times[name].append(1e3 * (time.perf_counter() - t0))
        diffs = [abs(got["onnx"][i] - r) / max(abs(r), 1e-12) for i, r in got["torch"].items()]
        o50, o99 = _percentiles(times["onnx"])
        t50, t99 = _percentiles(times["torch"])
        print(f"export i2i X3 @{width}x{height} (cpu, batch 1, {FRAMES} frames, torch {torch.get_num_threads()} threads): "
              f"onnxruntime p50 {o50:.1f} ms p99 {o99:.1f} ms vs PyTorch path p50 {t50:.1f} ms p99 {t99:.1f} ms "
              f"-> ratio {o50 / t50:.2f}x at p50, {o99 / t99:.2f}x at p99 (no goal); score max relative diff "
              f"{max(diffs):.1e}; file {s['bytes'] / 2**20:.0f} MiB, exported in {export_s:.1f} s; "
              f"host load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs", flush=True)


def main() -> None:
    logging.disable(logging.WARNING)
    warnings.simplefilter("ignore")
    for h, w in SIZES:
        bench_size(h, w)


if __name__ == "__main__":
    main()
