"""Detectors: I2I training throughput per layer at 320x96, scoring throughput of every detector,
and the likelihood-regret cost per image vs K.

Lines (each measured side by side in this run, same device):
- i2i train X<i>: samples/s of one pix2pix step (G + D) with dsdtool's U-Net depth chosen from
  the size vs the released unet_256 on the input padded to 256-multiples (what pix2pix needs).
- score <detector>: images/s of ``Detector.score`` on a cache (HDF5 reads, aggregation, all
  variants) vs the bare network forward on tensors already in memory (goal: overhead <= 1.25x);
  the two warmed up, then run alternately, the faster of each kept.
- lr regret: seconds per image with ``parallel_images`` encoder copies at once vs the
  reference's one-image-at-a-time loop, and the cost per image for K = 0, 10, 100.

DSD_BENCH_QUICK=1: 192x64, fewer repeats, smaller importance-sample counts.
Set DSD_BENCH_DEVICE=cuda to run on a GPU.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dsdtool.benchmark.reference import interleaved  # noqa: E402
from dsdtool.detectors import get_detector  # noqa: E402
from dsdtool.detectors.i2i import I2IConfig
from dsdtool.detectors.likelihood_regret import LRConfig
from dsdtool.detectors.self_teaching import TSConfig
from dsdtool.detectors.ssd import SSDConfig
from dsdtool.detectors.vae import VAEConfig
from dsdtool.models.pix2pix import (  # noqa: E402
    ConditionalDiscriminator,
    I2IGenerator,
    init_weights,
)

QUICK = os.environ.get("DSD_BENCH_QUICK") == "1"
DEVICE = os.environ.get("DSD_BENCH_DEVICE", "cpu")
H, W = (64, 192) if QUICK else (96, 320)
SHAPES = {"X0": (3, H, W), "X1": (64, H // 4, W // 4), "X2": (128, H // 8, W // 8),
          "X3": (256, H // 16, W // 16), "X4": (512, H // 32, W // 32)}


def sync():
    if DEVICE.startswith("cuda"):
        torch.cuda.synchronize()


def timed(fn, repeat: int) -> float:
    """Best wall time of ``repeat`` runs after a warm-up (repeat 0: the warm-up run itself)."""
    t0 = time.perf_counter()
    fn()
    sync()
    best = time.perf_counter() - t0 if repeat == 0 else float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        sync()
        best = min(best, time.perf_counter() - t0)
    return best


def gan_step_fn(layer: str, num_downs: int | None, batch: int):
    c, h, w = SHAPES[layer]
    torch.manual_seed(0)
    G = I2IGenerator(c, (h, w), (H, W), num_downs=num_downs).to(DEVICE)
    D = ConditionalDiscriminator(c, (h, w), (H, W)).to(DEVICE)
    init_weights(G)
    init_weights(D)
    og = torch.optim.Adam(G.parameters(), 2e-4, betas=(0.5, 0.999))
    od = torch.optim.Adam(D.parameters(), 2e-4, betas=(0.5, 0.999))
    bce = torch.nn.BCEWithLogitsLoss()
    a = torch.randn(batch, c, h, w, device=DEVICE)
    b = torch.rand(batch, 1, H, W, device=DEVICE) * 2 - 1

    def step():
        fake = G(a)
        od.zero_grad()
        pf, pr = D(a, fake.detach()), D(a, b)
        (0.5 * (bce(pf, torch.zeros_like(pf)) + bce(pr, torch.ones_like(pr)))).backward()
        od.step()
        og.zero_grad()
        p = D(a, fake)
        (bce(p, torch.ones_like(p)) + 100 * (fake - b).abs().mean()).backward()
        og.step()

    return step


def bench_i2i_training():
    batch = 2 if QUICK else 4
    for layer in SHAPES:
        ours = timed(gan_step_fn(layer, None, batch), 1 if QUICK else 2)
        base = timed(gan_step_fn(layer, 8, batch), 1 if QUICK else 2)  # unet_256: pads to 256 x 512
        print(f"i2i train {layer} @{W}x{H} (batch {batch}, {DEVICE}): {batch / ours:.2f} samples/s vs "
              f"unet_256 padded {batch / base:.2f} samples/s -> ratio {base / ours:.2f}x (goal >= 1.0x)", flush=True)


def make_cache(path: Path, n: int):
    from dsdtool.cache.spec import CacheSpec
    from dsdtool.cache.writer import CacheWriter

    rng = np.random.default_rng(0)
    spec = CacheSpec(dataset="bench", split="b", model="random", model_sha256="0" * 64, height=H, width=W,
                     layer_shapes=SHAPES, has_gt=False, row_start=0, row_stop=n, n_total=n)
    wr = CacheWriter.open(path, spec, [f"k{i}" for i in range(n)])
    arrays = {k: rng.random((n, *s), dtype=np.float32) for k, s in SHAPES.items()}
    arrays.update(disp=rng.random((n, 1, H, W), dtype=np.float32), native_hw=np.tile([[H, W]], (n, 1)).astype(np.int32),
                  K=np.tile(np.eye(3), (n, 1, 1)))
    wr.append(arrays)
    wr.finalize()
    wr.close()


def forward_only(name: str, det, data: dict):
    """The bare network forward of a fitted detector on in-memory tensors (the baseline)."""
    with torch.no_grad():
        if name == "i2i":
            g = det.generator.to(DEVICE).eval()
            return lambda: g(data[det.cfg.layer] * 1.0)
        if name == "vae":
            m = det.model.to(DEVICE).eval()
            from dsdtool.detectors.vae import resize_images

            return lambda: m(resize_images(data["X0"], 80, 160), sample=False)
        if name == "ssd":
            e = det.encoder.to(DEVICE).eval()
            from dsdtool.detectors.vae import resize_images

            return lambda: e(resize_images(data["disp"], 96, 320))
        if name == "ts":
            s = det.student.to(DEVICE).eval()
            return lambda: s(data["X0"])
    raise ValueError(name)


def bare_batches(name: str, det, data: dict, n: int, bs: int) -> None:
    """The bare forward over the same images in batches of ``bs`` (the scoring baseline)."""
    with torch.no_grad():
        for i in range(0, n, bs):
            forward_only(name, det, {k: v[i:i + bs] for k, v in data.items()})()


def bench_scoring(folder: Path):
    from dsdtool.cache.reader import FeatureCache

    n = 16 if QUICK else 64
    make_cache(folder / "bench.h5", n)
    cache = FeatureCache.open(folder / "bench.h5")
    data = {k: torch.from_numpy(cache.read(k, slice(None))).to(DEVICE) for k in ("X0", "X3", "disp")}
    one_epoch = {"epochs": 1}
    configs = {
        "i2i": dataclasses.replace(I2IConfig(), decay_epochs=0, **one_epoch),
        "vae": dataclasses.replace(VAEConfig(), **one_epoch),
        "ssd": dataclasses.replace(SSDConfig(), batch_size=8, **one_epoch),
        "ts": dataclasses.replace(TSConfig(), **one_epoch),
    }
    bs = 16
    for name, cfg in configs.items():
        det = get_detector(name)(cfg).fit(cache, device=DEVICE)
        # side by side: each warmed up once, then the two alternately, the faster of each kept
        t_base, ours = interleaved(lambda name=name, d=det: bare_batches(name, d, data, n, bs),
                                   lambda d=det: d.score(cache, device=DEVICE, batch_size=bs),
                                   1 if QUICK else 3, warmup=True, sync=sync)
        print(f"score {name} (defaults, {W}x{H}, {DEVICE}): {n / ours:.1f} images/s vs bare forward "
              f"{n / t_base:.1f} images/s -> ratio {ours / t_base:.2f}x (goal <= 1.25x)", flush=True)


def bench_lr(folder: Path):
    from dsdtool.cache.reader import FeatureCache

    cache = FeatureCache.open(folder / "bench.h5")
    S = 100 if QUICK else 1000
    cfg = dataclasses.replace(LRConfig(), epochs=1, batch_size=8, importance_samples=S)
    det = get_detector("lr")(cfg).fit(cache, device=DEVICE)
    nb = 8 if DEVICE.startswith("cuda") else 4
    x = torch.from_numpy(cache.read("X0", slice(0, nb)))
    rows = list(range(nb))
    for k in (0, 10, 100):
        det.cfg = dataclasses.replace(det.cfg, steps=k)
        batched = timed(lambda: det.regret(x, rows, device=DEVICE), 0) / nb
        if k == 100:
            single = timed(lambda: [det.regret(x[i:i + 1], [i], device=DEVICE) for i in range(2)], 0) / 2
            print(f"lr regret K=100 S={S} (32x32, {DEVICE}): {batched:.3f} s/image with {nb} encoder copies at once vs "
                  f"one image at a time (reference loop) {single:.3f} s/image -> ratio {batched / single:.2f}x "
                  f"(goal <= 1.0x)", flush=True)
        else:
            print(f"lr regret cost K={k} S={S} (32x32, {DEVICE}): {batched:.3f} s/image ({nb} images at once)", flush=True)


def main() -> None:
    logging.disable(logging.WARNING)
    torch.manual_seed(0)
    if os.environ.get("DSD_BENCH_SKIP_TRAIN") != "1":
        bench_i2i_training()
    with tempfile.TemporaryDirectory() as tmp:
        bench_scoring(Path(tmp))
        bench_lr(Path(tmp))


if __name__ == "__main__":
    main()
