"""`dsdtool train-mde` and `dsdtool extract`: the depth network and its feature cache."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dsdtool.cache.extract import ExtractConfig, extract
from dsdtool.cache.spec import LAYER_DTYPES
from dsdtool.commands.common import (
    AMP_HELP,
    BATCH_HELP,
    CUDNN_HELP,
    DEVICE_HELP,
    MDE_FORMAT_HELP,
    MDE_HELP,
    MDE_NORMALIZE_HELP,
    MDE_OUTPUT_HELP,
    MDE_SIZE_HELP,
    SEED_HELP,
    TAPS_HELP,
    TRAIN_BATCH_HELP,
    Amp,
    DatasetOption,
    Quiet,
    build,
    choice,
    echo_main,
    opt,
    option,
    quiet,
)
from dsdtool.core.config import parse_shard
from dsdtool.data.base import DatasetRef, dataset_names
from dsdtool.models.layers import parse_extract_layers
from dsdtool.models.train_mde import (
    MDE_ARCHS,
    MDE_DEPTH_LOSSES,
    MDE_SCHEDULES,
    MDE_SUPERVISIONS,
    TrainMDEConfig,
    train_mde,
)

LOADER_WORKERS_HELP = ("Decoding worker processes; the default is this machine's: min(8, CPUs per rank - 1), "
                       "0 with 2 CPUs or fewer per rank.")

app = typer.Typer()  # joined into the root app: its commands are top-level

Arch = choice("Arch", MDE_ARCHS)
Supervision = choice("Supervision", MDE_SUPERVISIONS)
DepthLoss = choice("DepthLoss", MDE_DEPTH_LOSSES)
Schedule = choice("Schedule", MDE_SCHEDULES)
LayerDtype = choice("LayerDtype", LAYER_DTYPES)
DATASET_HELP = f"Dataset format ({', '.join(dataset_names())}, or one registered at run time)."


@app.command("train-mde")
def train_mde_command(
    dataset: Annotated[str, option("--dataset", help=DATASET_HELP)],
    root: Annotated[Path, option("--root", help="Dataset root folder.")],
    split: Annotated[str | None, option("--split", help="Training split name or file (default: every sample).")] = None,
    val_split: Annotated[str | None, opt(TrainMDEConfig, "val_split", "--val-split", help="Validation split (Abs Rel per epoch).")] = None,
    val_images: Annotated[int | None, opt(TrainMDEConfig, "val_images", "--val-images", help="Validate on at most this many images of --val-split, evenly spread (0 = all).")] = None,
    arch: Annotated[Arch | None, opt(TrainMDEConfig, "arch", "--arch", help='resnet (Monodepth2: ResNet encoder + depth decoder) or vit-dpt (a small ViT + DPT as transformers\' Depth Anything, patch 8, metric depth; needs the hf extra: pip install "dsdtool\\[hf]").')] = None,
    supervision: Annotated[Supervision | None, opt(TrainMDEConfig, "supervision", "--supervision", help="depth (GT) or stereo (photometric, rectified pairs).")] = None,
    depth_loss: Annotated[DepthLoss | None, opt(TrainMDEConfig, "depth_loss", "--depth-loss", help="Loss with --supervision depth.")] = None,
    epochs: Annotated[int | None, opt(TrainMDEConfig, "epochs", "--epochs", help="Training epochs.")] = None,
    lr: Annotated[float | None, opt(TrainMDEConfig, "lr", "--lr", help="Adam learning rate (the one-cycle peak).")] = None,
    schedule: Annotated[Schedule | None, opt(TrainMDEConfig, "schedule", "--schedule", help="LR schedule (step: x0.1 at 3/4).")] = None,
    warmup: Annotated[float | None, opt(TrainMDEConfig, "warmup", "--warmup", help="One-cycle: fraction of the steps rising to --lr.")] = None,
    crop_width: Annotated[int | None, opt(TrainMDEConfig, "crop_width", "--crop-width", help="Train on random full-height crops this wide (cheaper steps).")] = None,
    height: Annotated[int | None, opt(TrainMDEConfig, "height", "--height", help="Input height (multiple of 32; vit-dpt: of 8).")] = None,
    width: Annotated[int | None, opt(TrainMDEConfig, "width", "--width", help="Input width (multiple of 32; vit-dpt: of 8).")] = None,
    num_layers: Annotated[int | None, opt(TrainMDEConfig, "num_layers", "--num-layers", help="ResNet depth: 18, 34 or 50 (--arch resnet).")] = None,
    max_samples: Annotated[int | None, opt(TrainMDEConfig, "max_samples", "--max-samples", help="Train on a random subset of this size.")] = None,
    augment: Annotated[bool | None, opt(TrainMDEConfig, "augment", "--augment/--no-augment", help="Flip + colour jitter (Monodepth2's).")] = None,
    option: DatasetOption = None,
    out: Annotated[Path | None, opt(TrainMDEConfig, "out", "--out", help="Checkpoint folder.")] = None,
    device: Annotated[str | None, opt(TrainMDEConfig, "device", "--device", help=DEVICE_HELP)] = None,
    seed: Annotated[int | None, opt(TrainMDEConfig, "seed", "--seed", help=SEED_HELP)] = None,
    batch_size: Annotated[int | None, opt(TrainMDEConfig, "batch_size", "--batch-size", help=TRAIN_BATCH_HELP)] = None,
    workers: Annotated[int | None, opt(TrainMDEConfig, "workers", "--workers", help=LOADER_WORKERS_HELP)] = None,
    amp: Annotated[Amp | None, opt(TrainMDEConfig, "amp", "--amp", help=AMP_HELP)] = None,
    cudnn_benchmark: Annotated[bool | None, opt(TrainMDEConfig, "cudnn_benchmark", "--cudnn-benchmark", help=CUDNN_HELP)] = None,
    quiet_: Quiet = False,
):
    """Train the depth network: the Monodepth2 architecture (ResNet-18 encoder) or, with
    --arch vit-dpt, a small ViT + DPT written as a transformers save_pretrained folder (the hf extra).

    Under torchrun (`torchrun --nproc-per-node N -m dsdtool train-mde ...`) the processes share
    every batch (DDP; --batch-size is the global batch) and rank 0 writes --out.
    """
    cfg = build(TrainMDEConfig, data=DatasetRef.parse(dataset, root, split, option or []), out=out,
                val_split=val_split, val_images=val_images, arch=arch, supervision=supervision, depth_loss=depth_loss, epochs=epochs, lr=lr,
                schedule=schedule, warmup=warmup, crop_width=crop_width, height=height, width=width,
                batch_size=batch_size, num_layers=num_layers, augment=augment, max_samples=max_samples,
                device=device, seed=seed, workers=workers, amp=amp, cudnn_benchmark=cudnn_benchmark)
    summary = train_mde(cfg, quiet=quiet(quiet_))
    last = summary["history"][-1] if summary.get("history") else {}
    val = last.get("val") or {}
    msg = f"{cfg.out}: {summary.get('epochs_done', 0)} epochs"
    if val:
        msg += f", val abs_rel {val['abs_rel']:.4f} (median-scaled {val['abs_rel_median']:.4f}) on {val['n']} images"
    echo_main(msg)


@app.command("extract")
def extract_command(
    dataset: Annotated[str, option("--dataset", help=DATASET_HELP)],
    root: Annotated[Path, option("--root", help="Dataset root folder.")],
    mde: Annotated[str | None, opt(ExtractConfig, "mde", "--mde", help=MDE_HELP)] = None,
    mde_format: Annotated[str | None, opt(ExtractConfig, "mde_format", "--mde-format", help=MDE_FORMAT_HELP)] = None,
    taps: Annotated[str | None, opt(ExtractConfig, "taps", "--taps", help=TAPS_HELP)] = None,
    mde_size: Annotated[str | None, opt(ExtractConfig, "mde_size", "--mde-size", help=MDE_SIZE_HELP)] = None,
    mde_output: Annotated[str | None, opt(ExtractConfig, "mde_output", "--mde-output", help=MDE_OUTPUT_HELP)] = None,
    mde_normalize: Annotated[str | None, opt(ExtractConfig, "mde_normalize", "--mde-normalize", help=MDE_NORMALIZE_HELP)] = None,
    split: Annotated[str | None, option("--split", help="Split name or split file (default: every sample).")] = None,
    layers: Annotated[str | None, opt(ExtractConfig, "layers", "--layers", help="Layers to cache: 0..4 / X0..X4 / stem, comma-separated, or all.")] = None,
    dtype: Annotated[LayerDtype | None, opt(ExtractConfig, "dtype", "--dtype", help="Storage type of the layers.")] = None,
    shard: Annotated[str | None, opt(ExtractConfig, "shard", "--shard", help="K/N: process shard K of N (merged when all are done).")] = None,
    merge: Annotated[bool | None, opt(ExtractConfig, "merge", "--merge", help="Join finished --shard files into the one cache.")] = None,
    overwrite: Annotated[bool | None, opt(ExtractConfig, "overwrite", "--overwrite", help="Replace an existing cache made with other settings.")] = None,
    compression: Annotated[str | None, opt(ExtractConfig, "compression", "--compression", help="HDF5 filter of the cache: none, lzf or gzip[:LEVEL] (0..9; a resume keeps the file's).")] = None,
    amp: Annotated[Amp | None, opt(ExtractConfig, "amp", "--amp", help=AMP_HELP)] = None,
    cudnn_benchmark: Annotated[bool | None, opt(ExtractConfig, "cudnn_benchmark", "--cudnn-benchmark", help=CUDNN_HELP)] = None,
    option: DatasetOption = None,
    out: Annotated[Path | None, opt(ExtractConfig, "out", "--out", help="Cache folder (writes OUT/DATASET/SPLIT.h5).")] = None,
    device: Annotated[str | None, opt(ExtractConfig, "device", "--device", help=DEVICE_HELP)] = None,
    batch_size: Annotated[int | None, opt(ExtractConfig, "batch_size", "--batch-size", help=BATCH_HELP)] = None,
    workers: Annotated[int | None, opt(ExtractConfig, "workers", "--workers", help=LOADER_WORKERS_HELP)] = None,
    quiet_: Quiet = False,
):
    """Run the depth network over a split and cache X0..X4 and its prediction to HDF5.

    Any depth network (docs/mde_and_cache.md): a Monodepth2 folder, a transformers
    save_pretrained folder (Depth Anything, DPT, ...), a released Depth Anything V2 .pth, or
    py:MODULE:FACTORY with --taps, --mde-size and --mde-output.

    Under torchrun (`torchrun --nproc-per-node N -m dsdtool extract ...`) each rank extracts
    its share of the samples and rank 0 merges them into the one cache (docs/scale_out.md).
    """
    cfg = build(ExtractConfig, data=DatasetRef.parse(dataset, root, split, option or []),
                mde=None if mde is None else Path(mde), mde_format=mde_format, taps=taps, mde_size=mde_size,
                mde_output=mde_output, mde_normalize=mde_normalize, out=out,
                layers=None if layers is None else parse_extract_layers(layers), dtype=dtype,
                batch_size=batch_size, workers=workers, device=device, shard=parse_shard(shard), merge=merge,
                overwrite=overwrite, compression=compression, amp=amp, cudnn_benchmark=cudnn_benchmark)
    echo_main(str(extract(cfg, quiet=quiet(quiet_))))
