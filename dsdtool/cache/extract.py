"""`dsdtool extract`: run the depth network over a dataset split and cache its tensors.

Writes ``<out>/<dataset>/<split>.h5`` (schema in :mod:`dsdtool.cache.reader`). Samples are decoded
by a torch DataLoader (``workers`` processes: by default this machine's,
:func:`~dsdtool.compute.devices.default_workers`; read once, so not persistent), resized to the model input with PIL LANCZOS
(as Monodepth2), pushed through the network in batches, and written by a background thread
while the next batch runs, so memory is bounded by a few batches whatever the split size.
Killed at any moment, the same command resumes where the last committed batch ended; the
result is the same as an uninterrupted run. ``shard=(K, N)`` processes the K-th of N
batch-aligned row ranges into its own file; the run that completes the last shard merges them
(or run ``--merge``).

Under ``torchrun`` (``WORLD_SIZE`` > 1) rank R runs shard R+1 of WORLD_SIZE on its own device,
then rank 0 merges while the others wait: one cache, the same content as one process makes
(docs/scale_out.md). ``compression`` (h5py's lzf or gzip) shrinks the file; ``amp`` changes
the compute dtype only (the layers are stored in ``dtype`` whatever it is).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dsdtool.cache.shards import cache_path, merge_shards, shard_path, shard_rows
from dsdtool.cache.spec import LAYER_DTYPES, CacheSpec, parse_compression
from dsdtool.cache.writer import CacheWriter
from dsdtool.compute import distributed
from dsdtool.compute.devices import (
    autocast,
    channels_last,
    check_amp,
    check_device,
    default_workers,
    pin_memory,
    setup_backends,
    to_device,
)
from dsdtool.compute.prefetch import prefetch
from dsdtool.core.errors import BusyError, ConfigError, DatasetError
from dsdtool.core.lock import lock_path, read_holder
from dsdtool.core.outputs import ensure_out_dir
from dsdtool.core.progress import bar
from dsdtool.data.base import DatasetRef, split_name
from dsdtool.models.layers import FEATURE_NAMES
from dsdtool.models.mde import FITS, check_load_options, load_options, load_record

if TYPE_CHECKING:
    import torch

    from dsdtool.models.mde import MDEProtocol as MDE


@dataclass(frozen=True)
class ExtractConfig:
    """`dsdtool extract`: run the MDE over a split and cache the chosen layers to HDF5."""

    data: DatasetRef
    out: Path = Path("cache")
    mde: Path | None = None
    mde_format: str | None = None
    taps: str | None = None
    mde_size: str | None = None
    mde_output: str | None = None
    mde_normalize: str | None = None
    layers: tuple[str, ...] = ("X0", "X1", "X2", "X3", "X4")
    dtype: str = "float16"
    batch_size: int = 8
    workers: int = dataclasses.field(default_factory=default_workers)  # this machine's (compute.devices)
    device: str = "cpu"
    shard: tuple[int, int] | None = None
    merge: bool = False
    overwrite: bool = False
    compression: str = "none"
    amp: str = "off"
    cudnn_benchmark: bool = False

    def __post_init__(self):
        bad = [x for x in self.layers if x not in FEATURE_NAMES]
        if bad or not self.layers:
            raise ConfigError(f"--layers: expected names among {', '.join(FEATURE_NAMES)}, got {list(self.layers)}")
        if self.dtype not in LAYER_DTYPES:
            raise ConfigError(f"--dtype: expected one of {', '.join(LAYER_DTYPES)}, got {self.dtype!r}")
        if self.batch_size < 1:
            raise ConfigError(f"--batch-size: expected >= 1, got {self.batch_size}")
        if self.workers < 0:
            raise ConfigError(f"--workers: expected >= 0, got {self.workers}")
        if self.merge and self.shard is not None:
            raise ConfigError("--merge and --shard: merge joins finished shards; run it without --shard")
        if self.mde is None and not self.merge:
            raise ConfigError(f"--mde: required; pass {FITS}")
        check_load_options(self.mde_format, self.taps, self.mde_size, self.mde_output, self.mde_normalize)
        object.__setattr__(self, "compression", parse_compression(self.compression))  # gzip -> gzip:4
        check_device(self.device)
        check_amp(self.amp, self.device)



log = logging.getLogger(__name__)


@dataclass
class _Prepared:
    """One sample turned into model-resolution arrays."""

    index: int
    image: np.ndarray      # (3, H, W) float32 in [0, 1]
    gt: np.ndarray | None  # (1, H, W) float32 metres, 0 = invalid
    native_hw: np.ndarray  # (2,) int32
    K: np.ndarray          # (3, 3) float64 at (H, W)


class _SampleRows:
    """Rows [start, stop) of a dataset, prepared for the model (runs inside loader workers).

    A map-style dataset for torch's DataLoader, which needs only ``__len__`` and ``__getitem__``
    (no ``torch.utils.data.Dataset`` base, so this module imports without torch).
    """

    def __init__(self, ds, start: int, stop: int, height: int, width: int, has_gt: bool):
        self.ds, self.start, self.stop = ds, start, stop
        self.height, self.width, self.has_gt = height, width, has_gt

    def __len__(self) -> int:
        return self.stop - self.start

    def __getitem__(self, j: int) -> _Prepared:
        from dsdtool.models.monodepth2 import image_to_input, resize_gt, scale_intrinsics

        i = self.start + j
        s = self.ds[i]
        hw = s.image.shape[:2]
        gt = None
        if self.has_gt:
            if s.depth_m is None:
                gt = np.zeros((1, self.height, self.width), np.float32)
            else:
                gt = resize_gt(s.depth_m, self.height, self.width)[None]
        return _Prepared(index=i, image=image_to_input(s.image, self.height, self.width), gt=gt,
                         native_hw=np.asarray(hw, dtype=np.int32),
                         K=scale_intrinsics(s.K, hw, self.height, self.width))


def _collate(items: list[_Prepared]) -> dict:
    import torch

    out = {
        "index": np.array([p.index for p in items]),
        "image": torch.from_numpy(np.stack([p.image for p in items])),
        "native_hw": np.stack([p.native_hw for p in items]),
        "K": np.stack([p.K for p in items]),
    }
    if items[0].gt is not None:
        out["gt_depth"] = np.stack([p.gt for p in items])
    return out


def make_loader(ds, start: int, stop: int, height: int, width: int, has_gt: bool,
                batch_size: int, workers: int, pin: bool = False) -> torch.utils.data.DataLoader:
    """A DataLoader over rows [start, stop) in order, batches aligned to ``start``; ``pin``:
    page-locked batches (for CUDA: the host-to-device copy is then asynchronous)."""
    import torch

    return torch.utils.data.DataLoader(
        _SampleRows(ds, start, stop, height, width, has_gt), batch_size=batch_size, shuffle=False,
        num_workers=workers, collate_fn=_collate, persistent_workers=False, pin_memory=pin,
    )


class _BackgroundWriter:
    """Appends batches on a thread so HDF5 writes overlap the next forward pass."""

    def __init__(self, writer: CacheWriter, depth: int = 2):
        self.writer = writer
        self.q: queue.Queue = queue.Queue(maxsize=depth)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="cache-writer", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while True:
            item = self.q.get()
            if item is None:
                return
            if self.error is None:
                try:
                    self.writer.append(item)
                except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
                    self.error = exc

    def put(self, arrays: dict) -> None:
        if self.error is not None:
            raise self.error
        self.q.put(arrays)

    def close(self) -> None:
        self.q.put(None)
        self.thread.join()
        if self.error is not None:
            raise self.error


def _spec_for(mde: MDE, cfg: ExtractConfig, ds, name: str, split: str, rows: tuple[int, int], has_gt: bool,
              gt_kind: str) -> CacheSpec:
    from dsdtool.models.monodepth2 import GT_RESIZE, IMAGE_RESIZE

    shapes = mde.layer_shapes()
    missing = [n for n in cfg.layers if n not in shapes]
    if missing:
        raise ConfigError(f"--layers {','.join(missing)}: the {mde.family} network {mde.source} has no such tap "
                          f"(it gives {', '.join(shapes)}); leave {','.join(missing)} out")
    k = cfg.shard
    return CacheSpec(
        dataset=name, split=split, model=mde.source, model_sha256=mde.sha256,
        height=mde.height, width=mde.width, layer_shapes={n: shapes[n] for n in cfg.layers},
        has_gt=has_gt, dtype=cfg.dtype, row_start=rows[0], row_stop=rows[1], n_total=len(ds),
        shard="" if k is None else f"{k[0]}/{k[1]}",
        dataset_options=json.dumps(cfg.data.option_dict, sort_keys=True, default=str), compression=cfg.compression,
        provenance={
            "image_resize": IMAGE_RESIZE, "gt_resize": GT_RESIZE if has_gt else "",
            "gt_source": gt_kind, "split_ref": "" if cfg.data.split is None else str(cfg.data.split),
            **_model_provenance(mde, cfg),
        },
    )


def _model_provenance(mde: MDE, cfg: ExtractConfig) -> dict:
    """The cache attributes that say which network made it (and how to load it again)."""
    desc = mde.describe()
    norm = desc.get("normalize")
    if mde.family == "monodepth2":
        x0 = "the encoder input, RGB in [0, 1] (normalised inside the encoder)"
    else:
        x0 = "the network input, RGB in [0, 1] (normalised before the network)"
    out = {"x0": x0, "mde_family": mde.family, "mde_output_kind": mde.output_kind,
           "mde_tap_sources": ",".join(desc.get("tap_sources", [])),
           "mde_normalize": "" if norm is None else json.dumps(norm, sort_keys=True),
           "mde_load": load_record(mde, load_options(cfg)),
           "mde_describe": json.dumps(desc, sort_keys=True, default=str)}
    if mde.family == "monodepth2":
        out["model_num_layers"] = int(mde.num_layers)
        out["model_use_stereo"] = "" if mde.use_stereo is None else str(bool(mde.use_stereo)).lower()
    return out


def _outputs_to_numpy(feats: dict, layers: tuple[str, ...], dtype: str, pred_key: str = "disp") -> dict[str, np.ndarray]:
    import torch

    # cast on the device first: halves the transfer for float16 and frees the batch early
    tdtype = torch.float16 if dtype == "float16" else torch.float32
    out = {name: feats[name].to(tdtype).contiguous().cpu().numpy() for name in layers}
    # the prediction of any family is the cache's "disp" dataset (X_N; its kind: attribute mde_output_kind)
    out["disp"] = feats[pred_key].float().contiguous().cpu().numpy()
    return out


def write_features(ds, mde: MDE, writer: CacheWriter, layers: tuple[str, ...], *, batch_size: int = 8,
                   workers: int = 0, dtype: str = "float16", quiet: bool = False, amp: str = "off") -> dict:
    """Fill ``writer`` (from its ``done`` row on) with the tensors of ``ds``; returns timing stats.

    ``amp``: the autocast dtype of the forward pass (off, bf16, fp16); the stored ``dtype`` stays.
    """
    spec = writer.spec
    start = spec.row_start + writer.done
    loader = make_loader(ds, start, spec.row_stop, mde.height, mde.width, spec.has_gt, batch_size, workers,
                         pin=pin_memory(mde.device))
    stats = {"images": 0, "seconds": 0.0, "forward_seconds": 0.0}
    bg = _BackgroundWriter(writer)
    t0 = time.perf_counter()
    try:
        with bar(f"extract {spec.dataset}/{spec.split}", spec.n, quiet=quiet, completed=writer.done) as b:
            for batch in (prefetch(loader) if workers == 0 else loader):
                tf = time.perf_counter()
                with autocast(mde.device, amp):
                    feats = mde.features(to_device(batch["image"], mde.device))
                arrays = _outputs_to_numpy(feats, layers, dtype, mde.pred_key)
                stats["forward_seconds"] += time.perf_counter() - tf
                arrays["native_hw"] = batch["native_hw"]
                arrays["K"] = batch["K"]
                if spec.has_gt:
                    arrays["gt_depth"] = batch["gt_depth"]
                bg.put(arrays)
                k = len(batch["index"])
                stats["images"] += k
                elapsed = time.perf_counter() - t0
                b.advance(k, info=f"{stats['images'] / max(elapsed, 1e-9):.1f} img/s")
    finally:
        bg.close()
    stats["seconds"] = time.perf_counter() - t0
    return stats


def extract(cfg: ExtractConfig, *, quiet: bool = False) -> Path:
    """Run ``dsdtool extract``; returns the path of the finished cache (or of the shard file).

    Under torchrun every rank extracts its shard, rank 0 merges them, and every rank returns
    the merged cache once it exists (a failure on any rank raises on all of them).
    """
    dist = distributed.context()
    if not dist.active:
        return _extract_one(cfg, quiet=quiet)
    if cfg.shard is not None:
        raise ConfigError(f"--shard {cfg.shard[0]}/{cfg.shard[1]} under torchrun: each rank takes its own shard; "
                          "drop --shard, or run the shards without torchrun")
    with distributed.session(cfg.device):  # a caller's process group stays the caller's
        if not cfg.merge:
            mine = dataclasses.replace(cfg, shard=dist.shard, device=distributed.rank_device(cfg.device, dist))
            distributed.gather_or_raise(lambda: _extract_one(mine, quiet=quiet or not dist.is_main, merge=False),
                                        "extract")
        merged = dataclasses.replace(cfg, merge=True)
        return distributed.gather_or_raise(lambda: _extract_one(merged) if dist.is_main else None,
                                           "extract (rank 0 merging the shards)")[0]


def _extract_one(cfg: ExtractConfig, *, quiet: bool = False, merge: bool = True) -> Path:
    """One process's extract: the whole split, one shard (``merge``: merge when it is the last), or ``--merge``."""
    from dsdtool.models.loader import load_mde

    ensure_out_dir(cfg.out, create=False)  # before the slow part: a file in the way is a usage error
    ds = cfg.data.open()
    split = split_name(cfg.data.split if cfg.data.split is not None else getattr(ds, "split", None))
    final = cache_path(cfg.out, cfg.data.name, split)
    if cfg.merge:
        merged = merge_shards(final, batch_size=max(cfg.batch_size, 16))
        if merged is None:
            pid = read_holder(lock_path(final)).get("pid", "?")
            raise BusyError(f"{final}: process {pid} is merging the shards right now; wait for it to finish")
        return merged
    n = len(ds)
    if n == 0:
        raise DatasetError(f"{cfg.data.root}: split {cfg.data.split!r} of {cfg.data.name} has no samples; check the split file and the root")
    setup_backends(cfg.device, cfg.cudnn_benchmark)
    mde = load_mde(cfg.mde, cfg.device, **load_options(cfg))
    channels_last(mde.net, cfg.device)
    first = ds[0]
    has_gt = first.depth_m is not None
    gt_kind = str(first.meta.get("gt_depth_kind", first.meta.get("gt_source", ""))) if has_gt else ""
    keys = list(ds.keys)
    if cfg.shard is None:
        rows, target = (0, n), final
    else:
        rows = shard_rows(n, cfg.batch_size, *cfg.shard)
        target = shard_path(final, *cfg.shard)
    spec = _spec_for(mde, cfg, ds, cfg.data.name, split, rows, has_gt, gt_kind)
    if cfg.shard is not None and final.exists() and not cfg.overwrite:
        full = dataclasses.replace(spec, row_start=0, row_stop=n, shard="")
        CacheWriter.open(final, full, keys).close()  # refuses a mismatch; a match is done already
        log.info("%s: already merged; nothing to do for shard %d/%d", final, *cfg.shard)
        return final
    writer = CacheWriter.open(target, spec, keys[rows[0]:rows[1]], overwrite=cfg.overwrite)
    try:
        if writer.complete:
            log.info("%s: already complete (same model, resolution, layers); nothing to do", target)
        else:
            stats = write_features(ds, mde, writer, cfg.layers, batch_size=cfg.batch_size,
                                   workers=cfg.workers, dtype=cfg.dtype, quiet=quiet, amp=cfg.amp)
            writer.finalize()
            if stats["images"]:
                log.info("%s: %d images in %.1f s (%.1f img/s)", target, stats["images"], stats["seconds"],
                         stats["images"] / max(stats["seconds"], 1e-9))
    finally:
        writer.close()
    if cfg.shard is not None and merge:
        merged = merge_shards(final, batch_size=max(cfg.batch_size, 16), wait=True)
        if merged is not None:
            log.info("all %d shards done: merged into %s", cfg.shard[1], merged)
            return merged
    return target
