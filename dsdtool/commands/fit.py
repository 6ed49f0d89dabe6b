"""`dsdtool fit NAME`: fit any registered detector on an ID training cache, and its alias
`dsdtool train-i2i` (= `fit i2i`); `baselines fit NAME` (commands/baselines.py) is the other.

The aliases call :func:`fit` itself: the same config, the same fit, the same lines. The
detector-specific flags (``--decay-epochs``, ``--kl-weight``, ...) are not written here: each
detector class declares its own (``cli_flags``) and the commands take those of the registry,
generated when the command line is built.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dsdtool.commands.common import (
    AMP_HELP,
    CUDNN_HELP,
    DEVICE_HELP,
    MODEL,
    RESTART_HELP,
    SEED_HELP,
    TPR_HELP,
    VAL_CACHE_HELP,
    Amp,
    Opt,
    Quiet,
    alias_args,
    build,
    default_of,
    detector_names,
    echo_main,
    opt,
    option,
    quiet,
    show,
    with_detector_flags,
)
from dsdtool.core.config import parse_opt_pairs
from dsdtool.detectors.fitting import (
    BaselineFitConfig,
    FitConfig,
    TrainI2IConfig,
    fit_config,
    run_fit,
)
from dsdtool.detectors.flags import detector_options
from dsdtool.models.layers import parse_layers

app = typer.Typer()  # fit: a top-level command
aliases = typer.Typer()  # train-i2i: top-level, listed after score (dsdtool.cli)

I2I = "i2i"
TRAIN_CACHE_HELP = "ID training cache (HDF5 from `dsdtool extract`)."
LAYER_HELP = "I2I input: 0..4, X0..X4, a comma list, or all."
INIT_FROM_HELP = "Start from a published pix2pix latest_net_G.pth (--layer 0 only)."
SPLIT_LAYERS_HELP = ("Under torchrun: each process trains whole layers (rank r: layers r, r+N, ...; no DDP) "
                     "instead of all processes sharing each layer's batches.")
FIT_OUT_HELP = (f"Model folder (default: {show(default_of(TrainI2IConfig, 'out'))} for i2i, one sub-folder per "
                f"layer; {show(default_of(BaselineFitConfig, 'out'))} for the others).")

# The options of every fit command (fit, train-i2i, baselines fit): the fields of FitConfig.
FitCache = Annotated[Path, option("--cache", help=TRAIN_CACHE_HELP)]
FitValCache = Annotated[Path | None, opt(FitConfig, "val_cache", "--val-cache", help=VAL_CACHE_HELP)]
FitTpr = Annotated[float | None, opt(FitConfig, "tpr", "--tpr", help=TPR_HELP)]
FitRestart = Annotated[bool | None, opt(FitConfig, "restart", "--restart", help=RESTART_HELP)]
FitDevice = Annotated[str | None, opt(FitConfig, "device", "--device", help=DEVICE_HELP)]
FitSeed = Annotated[int | None, opt(FitConfig, "seed", "--seed", help=SEED_HELP)]
FitAmp = Annotated[Amp | None, opt(FitConfig, "amp", "--amp", help=AMP_HELP)]
FitCudnn = Annotated[bool | None, opt(FitConfig, "cudnn_benchmark", "--cudnn-benchmark", help=CUDNN_HELP)]
DETERMINISTIC_HELP = ("CUDA: deterministic kernels and cuBLAS workspace, so a seeded fit repeats bit for bit "
                      "(slower; a few ops still vary: docs/scale_out.md). The CPU always is.")
FitDeterministic = Annotated[bool | None, opt(FitConfig, "deterministic", "--deterministic", help=DETERMINISTIC_HELP)]


def fit_line(name: str, r: dict) -> str:
    """What a fit prints for one model folder: the I2I's per layer, a baseline's once."""
    extra = f"; thresholds {r['thresholds']}" if "thresholds" in r else ""
    if "layer" in r:
        last = r.get("last_epoch", {})
        return f"{r['layer']}: {r['folder']} (L1_disp {last.get('L1_disp', float('nan')):.4f} in the last epoch){extra}"
    return f"{name}: fitted into {r['folder']} in {r['fit_seconds']} s{extra}"


@app.command("fit")
@with_detector_flags(detector_names, "fit",
                     choose={"name": lambda: typer.Argument(metavar="NAME", help="The detector to fit.")})
def fit(
    name: str,
    cache: FitCache,
    val_cache: FitValCache = None,
    tpr: FitTpr = None,
    layer: Annotated[str | None, opt(TrainI2IConfig, "layers", "--layer", help=f"i2i only. {LAYER_HELP}", panel=MODEL)] = None,
    init_from: Annotated[Path | None, opt(TrainI2IConfig, "init_from", "--init-from", help=f"i2i only. {INIT_FROM_HELP}")] = None,
    opt_: Opt = None,
    device: FitDevice = None,
    seed: FitSeed = None,
    amp: FitAmp = None,
    cudnn_benchmark: FitCudnn = None,
    deterministic: FitDeterministic = None,
    split_layers: Annotated[bool | None, opt(TrainI2IConfig, "split_layers", "--split-layers", help=f"i2i only. {SPLIT_LAYERS_HELP}")] = None,
    out: Annotated[Path | None, option("--out", help=FIT_OUT_HELP)] = None,
    restart: FitRestart = None,
    quiet_: Quiet = False,
    _among: tuple[str, ...] | None = None,
    **flags,
):
    """Fit a detector on an ID training cache (i2i: one pix2pix translator per --layer).

    Each detector's own flags are under "Detector options", with the detectors that take them
    and their defaults. Under torchrun (`torchrun --nproc-per-node N -m dsdtool fit NAME ...`)
    the processes share the training (DDP; --batch-size is the global batch) and rank 0
    writes --out.
    """
    # _among: the detectors whose flags the command has (an alias's: a flag of another one of
    # them is refused naming its owners there)
    name = getattr(name, "value", name)
    options = {**parse_opt_pairs(opt_), **detector_options(name, flags, "fit", _among or detector_names())}
    cfg = build(fit_config, name=name, options=options, layers=None if layer is None else parse_layers(layer),
                cache=cache, out=out, val_cache=val_cache, tpr=tpr, init_from=init_from, restart=restart,
                device=device, seed=seed, amp=amp, cudnn_benchmark=cudnn_benchmark, deterministic=deterministic,
                split_layers=split_layers)
    for r in run_fit(cfg, quiet=quiet(quiet_)):
        echo_main(fit_line(name, r))


@aliases.command("train-i2i")
@with_detector_flags(lambda: (I2I,), "fit")
def train_i2i_command(
    cache: FitCache,
    val_cache: FitValCache = None,
    tpr: FitTpr = None,
    layer: Annotated[str | None, opt(TrainI2IConfig, "layers", "--layer", help=LAYER_HELP, panel=MODEL)] = None,
    init_from: Annotated[Path | None, opt(TrainI2IConfig, "init_from", "--init-from", help=INIT_FROM_HELP)] = None,
    opt_: Opt = None,
    device: FitDevice = None,
    seed: FitSeed = None,
    amp: FitAmp = None,
    cudnn_benchmark: FitCudnn = None,
    deterministic: FitDeterministic = None,
    split_layers: Annotated[bool | None, opt(TrainI2IConfig, "split_layers", "--split-layers", help=SPLIT_LAYERS_HELP)] = None,
    out: Annotated[Path | None, opt(TrainI2IConfig, "out", "--out", help="Model folder (one sub-folder per layer).")] = None,
    restart: FitRestart = None,
    quiet_: Quiet = False,
    **flags,
):
    """Alias of `dsdtool fit i2i`: one pix2pix image-to-image translator per chosen layer.

    Under torchrun (`torchrun --nproc-per-node N -m dsdtool train-i2i ...`) the processes share
    each layer's training (DDP; --batch-size is the global batch) and rank 0 writes --out.
    """
    fit(I2I, **alias_args(locals()), _among=(I2I,))
