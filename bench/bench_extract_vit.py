"""`extract` through Depth Anything (the transformers family), against the bare forward, in one run.

1. `extract` end to end (PNG decode, LANCZOS resize, ImageNet normalisation, forward with the
   neck's four inputs caught by a hook, float16 cast, HDF5 write) vs the bare
   ``model(pixel_values=x)`` forward of the same model over the same, already decoded and
   normalised, batches (goal >= 0.9x throughput, as for the ResNet; each side the faster of
   interleaved repeats). Two shapes, random
   weights: a tiny config at 266x98 and the ViT-S shape of Depth Anything V2 Small (384 wide,
   12 blocks, 6 heads, DPT head 64) at 518x182 (37 x 13 patches).
2. The cache size per frame of the ViT taps (X0..X4 float16 + the float32 prediction) and what
   ``--compression`` lzf / gzip:4 do to size and extraction time.

DSD_BENCH_QUICK=1: fewer images. Needs the ``hf`` extra (transformers); without it, says so.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from bench_extract import make_images, timed_extract

from dsdtool.cache.extract import ExtractConfig
from dsdtool.data import open_dataset
from dsdtool.data.base import DatasetRef
from dsdtool.models import load_mde


def depth_anything(transformers, *, width: int, depth: int, heads: int, neck, fusion: int, head: int):
    """A random Depth Anything of the given shape (taps at the blocks the released models use)."""
    taps = {12: [3, 6, 9, 12], 4: [1, 2, 3, 4]}[depth]
    backbone = transformers.Dinov2Config(hidden_size=width, num_hidden_layers=depth, num_attention_heads=heads,
                                         image_size=518, patch_size=14, out_indices=taps, reshape_hidden_states=False)
    config = transformers.DepthAnythingConfig(backbone_config=backbone, neck_hidden_sizes=list(neck),
                                              fusion_hidden_size=fusion, head_hidden_size=head,
                                              reassemble_hidden_size=width, patch_size=14)
    torch.manual_seed(0)
    return transformers.DepthAnythingForDepthEstimation(config).eval()


def _timed_extract(cfg: ExtractConfig) -> tuple[float, Path]:
    t_loop, _, path = timed_extract(cfg)
    return t_loop, path


def bare_forward(model, batches) -> float:
    t0 = time.perf_counter()
    with torch.no_grad():
        for xb in batches:
            model(pixel_values=xb)
    return time.perf_counter() - t0


def bench_shape(tmp: Path, name: str, model, height: int, width: int, n: int, batch: int,
                workers: tuple[int, ...] = (0,)) -> tuple[Path, float]:
    folder = tmp / name
    model.save_pretrained(folder)
    root = tmp / f"images_{name}"
    make_images(root, n)
    mde = load_mde(folder, size=(height, width))
    ds = open_dataset("folder", root)
    mean, std = (torch.tensor(v).view(1, 3, 1, 1) for v in mde.normalize)
    t0 = time.perf_counter()
    images = [mde.prepare(ds[i].image) for i in range(n)]  # what extract does per image before the network
    t_decode = time.perf_counter() - t0
    batches = [(torch.from_numpy(np.stack(images[s:s + batch])) - mean) / std for s in range(0, n, batch)]
    bare_forward(model, batches[:1])  # warm-up (allocator, oneDNN kernels)
    t_before = bare_forward(model, batches)
    first = None
    for w in workers:
        # two extractions and two more bare passes, interleaved, the faster of each kept: on a shared
        # host the speed moves by more than the effect measured between one minute and the next
        loops, bares = [], [t_before]
        for k in range(2):
            cfg = ExtractConfig(data=DatasetRef("folder", root), mde=folder, mde_size=f"{height}x{width}",
                                out=tmp / f"cache_{name}_w{w}_{k}", batch_size=batch, workers=w)
            t_k, path_k = _timed_extract(cfg)
            loops.append((t_k, path_k))
            bares.append(bare_forward(model, batches))
        t_loop, path = min(loops)
        t_bare = min(bares)
        print(f"extract loop through Depth Anything {name} {n} images {width}x{height} X0-X4 float16 (workers={w}): "
              f"{n / t_loop:.2f} img/s vs bare model(pixel_values) {n / t_bare:.2f} img/s -> ratio {t_bare / t_loop:.2f}x "
              f"(goal >= 0.9x); PNG decode + LANCZOS resize alone {n / t_decode:.2f} img/s on one core")
        # the floor no extraction can pass: it must decode every frame and run the network once;
        # where the network is cheaper than the decode (the tiny config) this, not the goal, is the bound
        print(f"  decode + bare forward in sequence {n / (t_decode + t_bare):.2f} img/s -> extract "
              f"{(t_decode + t_bare) / t_loop:.2f}x of the work it cannot skip (the goal's ratio cannot pass "
              f"{t_bare / (t_decode + t_bare):.2f}x in one process on this machine)")
        first = first or (path, t_loop)
    return first


def bench_compression(tmp: Path, name: str, height: int, width: int, n: int, batch: int, plain: Path,
                      t_none: float) -> None:
    from dsdtool.cache.reader import FeatureCache

    with FeatureCache.open(plain) as c:
        shapes = {k: c.shape(k) for k in ("X0", "X1", "X2", "X3", "X4")}
    per = {k: int(np.prod(s)) * 2 for k, s in shapes.items()}
    pred = height * width * 4
    print(f"cache per frame, ViT-S taps at {width}x{height}: " + ", ".join(f"{k} {tuple(s)} {per[k] / 1024:.0f} KiB" for k, s in shapes.items())
          + f", prediction {pred / 1024:.0f} KiB; tensors {(sum(per.values()) + pred) / 2**20:.2f} MiB/frame")
    base = plain.stat().st_size
    print(f"  --compression none: {base / n / 2**20:.2f} MiB/frame on disk, extract {n / t_none:.2f} img/s")
    for comp in ("lzf", "gzip:4"):
        cfg = ExtractConfig(data=DatasetRef("folder", tmp / f"images_{name}"), mde=tmp / name, mde_size=f"{height}x{width}",
                            out=tmp / f"cache_{name}_{comp.replace(':', '')}", batch_size=batch, compression=comp)
        t, path = _timed_extract(cfg)
        size = path.stat().st_size
        print(f"  --compression {comp}: {size / n / 2**20:.2f} MiB/frame on disk ({size / base:.2f}x of none), "
              f"extract {n / t:.2f} img/s ({t_none / t:.2f}x of none)")


def main() -> None:
    try:
        import transformers
    except ImportError:
        print('bench_extract_vit: transformers is not installed (pip install "dsdtool[hf]"); skipped')
        return
    quick = os.environ.get("DSD_BENCH_QUICK") == "1"
    n = 8 if quick else 16
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        tiny = depth_anything(transformers, width=32, depth=4, heads=2, neck=(8, 16, 32, 32), fusion=16, head=8)
        # the tiny network's forward is cheaper than decoding a KITTI-size PNG: extract is decode-bound
        # there, so the decoding worker's run is shown too
        bench_shape(tmp, "tiny", tiny, 98, 266, 4 * n, 8, workers=(0, 1))
        vits = depth_anything(transformers, width=384, depth=12, heads=6, neck=(48, 96, 192, 384), fusion=64, head=32)
        plain, t_none = bench_shape(tmp, "vits", vits, 182, 518, n, 4)
        bench_compression(tmp, "vits", 182, 518, n, 4, plain, t_none)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
