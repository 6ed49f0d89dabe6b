"""The dsdtool command line (Typer). Commands parse options, build a config, call ONE library
function. A DsdError becomes one line on stderr and exit code 2; any other error exits 1 with
a one-line message (the traceback only under ``--debug``). No logic lives here.
"""

from __future__ import annotations

import enum
import functools
import logging
import sys
import traceback
from pathlib import Path
from typing import Annotated

import typer

from dsdtool import __version__
from dsdtool.errors import DsdError

app = typer.Typer(
    help="Distribution-shift detection for monocular depth estimation.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
datasets_app = typer.Typer(help="Synthetic datasets and dataset checks.", no_args_is_help=True)
baselines_app = typer.Typer(help="The baseline detectors: fit and score.", no_args_is_help=True)
eval_app = typer.Typer(help="OOD, depth and stereo metrics.", no_args_is_help=True)
uav_app = typer.Typer(help="Absolute depth for drones: per-frame scale recovery.", no_args_is_help=True)
report_app = typer.Typer(help="Tables and plots from scores and metrics.", no_args_is_help=True)
app.add_typer(datasets_app, name="datasets")
app.add_typer(baselines_app, name="baselines")
app.add_typer(eval_app, name="eval")
app.add_typer(uav_app, name="uav")
app.add_typer(report_app, name="report")

log = logging.getLogger("dsdtool")

# Options shared by many commands (names fixed by the spec).
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars.")]
Device = Annotated[str, typer.Option("--device", help="cpu (default) or cuda.")]
Seed = Annotated[int, typer.Option("--seed", help="Random seed.")]
BatchSize = Annotated[int, typer.Option("--batch-size", help="Samples per batch.")]
Workers = Annotated[int, typer.Option("--workers", help="Decoding worker processes.")]


# Set by the root callback on every invocation (the CLI's own per-process state).
_STATE = {"quiet": False, "debug": False}


def _state() -> dict:
    return _STATE


def _quiet(local: bool) -> bool:
    return bool(local or _state().get("quiet", False))


def handled(fn):
    """Turn library errors into the CLI's exit codes and one-line messages."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        debug = _state().get("debug", False)
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort):
            raise
        except DsdError as exc:
            if debug:
                traceback.print_exc()
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(exc.exit_code) from None
        except KeyboardInterrupt:
            typer.echo("interrupted: rerun the same command to resume", err=True)
            raise typer.Exit(130) from None
        except Exception as exc:  # noqa: BLE001 - the last line of defence, by design
            if debug:
                traceback.print_exc()
            else:
                typer.echo(
                    f"internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)",
                    err=True,
                )
            raise typer.Exit(1) from None

    return wrapper


@app.callback(invoke_without_command=True)
def root(
    ctx: typer.Context,
    quiet: Quiet = False,
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks on errors.")] = False,
    version: Annotated[bool, typer.Option("--version", help="Print the version and exit.")] = False,
):
    """Distribution-shift detection for monocular depth estimation."""
    _STATE.update(quiet=quiet, debug=debug)
    logging.basicConfig(
        level=logging.DEBUG if debug else logging.WARNING if quiet else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if version:
        typer.echo(f"dsdtool {__version__}")
        raise typer.Exit(0)


# --- datasets ------------------------------------------------------------------------------


@datasets_app.command("synth")
@handled
def datasets_synth(
    out: Annotated[Path, typer.Option("--out", help="Output folder (new, empty, or a previous synth output).")] = Path("synth_data"),
    world: Annotated[str, typer.Option("--world", help="driving or drone.")] = "driving",
    fmt: Annotated[str, typer.Option("--format", help="kitti, kitti2015, cityscapes, ddad or midair.")] = "kitti",
    frames: Annotated[int, typer.Option("--frames", help="Training frames to render.")] = 200,
    val_frames: Annotated[int | None, typer.Option("--val-frames", help="Validation frames (default frames/10).")] = None,
    test_frames: Annotated[int | None, typer.Option("--test-frames", help="Test frames per condition (default frames/5).")] = None,
    seq_frames: Annotated[int, typer.Option("--seq-frames", help="Frames per drive / snippet / flight.")] = 50,
    height: Annotated[int | None, typer.Option("--height", help="Image height (default: the format's).")] = None,
    width: Annotated[int | None, typer.Option("--width", help="Image width (default: the format's).")] = None,
    conditions: Annotated[str, typer.Option("--conditions", help="Test conditions: clear,fog,rain,night,dusk,noise,blur,domain; NAME:SEVERITY or fog_bBETA.")] = "clear,fog,night,rain,domain",
    fog_betas: Annotated[str, typer.Option("--fog-betas", help="Extra fog splits, comma-separated betas in 1/m (e.g. 0.01,0.02,0.05).")] = "",
    rig: Annotated[str | None, typer.Option("--rig", help="Camera rig: kitti, cityscapes, ddad, domain (default: the format's).")] = None,
    stereo: Annotated[bool, typer.Option("--stereo/--no-stereo", help="Render the right view too.")] = True,
    lidar: Annotated[bool, typer.Option("--lidar/--no-lidar", help="Write LiDAR scans (kitti, ddad).")] = True,
    seed: Seed = 0,
    workers: Annotated[int, typer.Option("--workers", help="Rendering processes.")] = 1,
    quiet: Quiet = False,
):
    """Write the built-in synthetic datasets (driving, drone; clear and shifted) in real formats."""
    from dsdtool.data.synth.build import SynthConfig, synthesize
    from dsdtool.errors import ConfigError

    try:
        betas = tuple(float(b) for b in fog_betas.split(",") if b.strip())
    except ValueError:
        raise ConfigError(f"--fog-betas: expected comma-separated numbers (1/m), got {fog_betas!r}") from None
    cfg = SynthConfig(
        out=out, world=world, fmt=fmt, frames=frames, val_frames=val_frames, test_frames=test_frames,
        seq_frames=seq_frames, height=height, width=width,
        conditions=tuple(c.strip() for c in conditions.split(",") if c.strip()), fog_betas=betas, rig=rig,
        stereo=stereo, lidar=lidar, seed=seed, workers=workers, quiet=_quiet(quiet),
    )
    manifest = synthesize(cfg)
    typer.echo(f"{manifest['world']} world as {manifest['format']} ({manifest['width']}x{manifest['height']}) in {manifest['root']}")
    for name, path in manifest["splits"].items():
        typer.echo(f"  {name:<20} {manifest['frames'].get(name, 0):>6} frames  {path}")


@datasets_app.command("inspect")
@handled
def datasets_inspect(
    name: Annotated[str, typer.Argument(help="Dataset format name.")],
    root: Annotated[Path, typer.Argument(help="Dataset root folder.")],
    split: Annotated[str | None, typer.Option("--split", help="Split name or split file.")] = None,
    gt: Annotated[str | None, typer.Option("--gt", help="Ground truth source (kitti: velodyne, annotated, npz, none; cityscapes: disparity, none; midair: depth, stereo_disparity, none).")] = None,
    option: Annotated[list[str] | None, typer.Option("--option", "-o", help="Loader option KEY=VALUE (repeatable), e.g. -o vel_depth=false -o gt_npz=gt_depths.npz.")] = None,
    samples: Annotated[int, typer.Option("--samples", help="Samples to read, evenly spaced (0 = all).")] = 3,
    quiet: Quiet = False,
):
    """Check a dataset root + split: counts, resolution, ground truth present, what is missing."""
    from dsdtool.data.base import DatasetRef
    from dsdtool.data.inspect import DatasetsInspectConfig, inspect_dataset
    from dsdtool.errors import DatasetError

    cfg = DatasetsInspectConfig(data=DatasetRef.parse(name, root, split, [*(option or []), *([f"gt={gt}"] if gt is not None else [])]),
                                samples=samples)
    rep = inspect_dataset(cfg.data.name, cfg.data.root, cfg.data.split, samples=cfg.samples, quiet=_quiet(quiet), **cfg.data.option_dict)
    for line in rep.lines():
        typer.echo(line)
    if not rep.ok:
        first = rep.problems[0] if rep.problems else "no samples"
        raise DatasetError(f"{root}: {len(rep.problems)} sample(s) could not be read; first: {first}")


@datasets_app.command("corrupt")
@handled
def datasets_corrupt(
    name: Annotated[str, typer.Argument(help="Dataset format name (kitti, kitti2015, cityscapes, ddad, midair, folder).")],
    root: Annotated[Path, typer.Argument(help="Dataset root folder (never modified).")],
    corruption: Annotated[str, typer.Option("--corruption", help="Corruption name, comma list, or all (see docs/corruptions.md).")],
    severity: Annotated[str, typer.Option("--severity", help="1..5, a comma list, a range like 2-4, or all.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder; several corruptions/severities go to OUT/<corruption>/s<k>/.")],
    split: Annotated[str | None, typer.Option("--split", help="Split name or split file (default: every sample).")] = None,
    option: Annotated[list[str] | None, typer.Option("--option", "-o", help="Loader option KEY=VALUE (repeatable), e.g. -o gt=velodyne.")] = None,
    fog_model: Annotated[str, typer.Option("--fog-model", help="auto (depth fog where GT exists), depth, or image (plasma fog, as KITTI-C).")] = "auto",
    link: Annotated[str, typer.Option("--link", help="Mirror the tree with hard links (copies across file systems), symlink, or copy.")] = "hard",
    jpeg_quality: Annotated[int, typer.Option("--jpeg-quality", help="Quality for datasets stored as JPEG.")] = 95,
    seed: Seed = 0,
    workers: Workers = 0,
    quiet: Quiet = False,
):
    """Write corrupted copies of a dataset (ImageNet-C / KITTI-C families, severities 1..5) in its own format."""
    from dsdtool.data.base import DatasetRef
    from dsdtool.data.corrupt import DatasetsCorruptConfig, corrupt_dataset
    from dsdtool.data.corruptions import parse_corruptions, parse_severities

    cfg = DatasetsCorruptConfig(  # the corruption names are checked first, as before
        corruptions=parse_corruptions(corruption), severities=parse_severities(severity),
        data=DatasetRef.parse(name, root, split, option or []), out=out, seed=seed, fog_model=fog_model, link=link,
        jpeg_quality=jpeg_quality, workers=workers,
    )
    res = corrupt_dataset(cfg, quiet=_quiet(quiet))
    for line in res.lines():
        typer.echo(line)


# --- depth network and cache ---------------------------------------------------------------


@app.command("train-mde")
@handled
def train_mde(
    dataset: Annotated[str, typer.Option("--dataset", help="Dataset format with depth GT or stereo pairs.")],
    root: Annotated[Path, typer.Option("--root", help="Dataset root folder.")],
    split: Annotated[str | None, typer.Option("--split", help="Training split name or file (default: every sample).")] = None,
    val_split: Annotated[str | None, typer.Option("--val-split", help="Validation split (Abs Rel per epoch).")] = None,
    supervision: Annotated[str, typer.Option("--supervision", help="depth (GT) or stereo (photometric, rectified pairs).")] = "depth",
    depth_loss: Annotated[str, typer.Option("--depth-loss", help="silog, berhu or l1_log (with --supervision depth).")] = "silog",
    epochs: Annotated[int, typer.Option("--epochs", help="Training epochs.")] = 20,
    lr: Annotated[float, typer.Option("--lr", help="Adam learning rate (the one-cycle peak).")] = 1e-4,
    schedule: Annotated[str, typer.Option("--schedule", help="onecycle, step (x0.1 at 3/4) or constant.")] = "onecycle",
    warmup: Annotated[float, typer.Option("--warmup", help="One-cycle: fraction of the steps rising to --lr.")] = 0.3,
    crop_width: Annotated[int | None, typer.Option("--crop-width", help="Train on random full-height crops this wide (cheaper steps).")] = None,
    height: Annotated[int, typer.Option("--height", help="Input height (multiple of 32).")] = 192,
    width: Annotated[int, typer.Option("--width", help="Input width (multiple of 32).")] = 640,
    num_layers: Annotated[int, typer.Option("--num-layers", help="ResNet depth: 18, 34 or 50.")] = 18,
    max_samples: Annotated[int | None, typer.Option("--max-samples", help="Train on a random subset of this size.")] = None,
    augment: Annotated[bool, typer.Option("--augment/--no-augment", help="Flip + colour jitter (Monodepth2's).")] = True,
    option: Annotated[list[str] | None, typer.Option("--option", "-o", help="Loader option KEY=VALUE (repeatable), e.g. -o gt=velodyne.")] = None,
    out: Annotated[Path, typer.Option("--out", help="Checkpoint folder.")] = Path("mde"),
    device: Device = "cpu",
    seed: Seed = 0,
    batch_size: BatchSize = 12,
    workers: Workers = 0,
    quiet: Quiet = False,
):
    """Train the Monodepth2-architecture depth network (ResNet-18 encoder)."""
    from dsdtool.data.base import DatasetRef
    from dsdtool.models.train_mde import TrainMDEConfig
    from dsdtool.models.train_mde import train_mde as run

    cfg = TrainMDEConfig(data=DatasetRef.parse(dataset, root, split, option or []), out=out, val_split=val_split,
                         supervision=supervision, depth_loss=depth_loss, epochs=epochs, lr=lr,
                         schedule=schedule, warmup=warmup, crop_width=crop_width, height=height, width=width, batch_size=batch_size,
                         num_layers=num_layers, augment=augment, max_samples=max_samples,
                         device=device, seed=seed, workers=workers)
    summary = run(cfg, quiet=_quiet(quiet))
    last = summary.get("history", [{}])[-1] if summary.get("history") else {}
    val = last.get("val") or {}
    msg = f"{out}: {summary.get('epochs_done', 0)} epochs"
    if val:
        msg += f", val abs_rel {val['abs_rel']:.4f} (median-scaled {val['abs_rel_median']:.4f}) on {val['n']} images"
    typer.echo(msg)


@app.command("extract")
@handled
def extract(
    dataset: Annotated[str, typer.Option("--dataset", help="Dataset format (kitti, cityscapes, ddad, midair, folder, ...).")],
    root: Annotated[Path, typer.Option("--root", help="Dataset root folder.")],
    mde: Annotated[Path | None, typer.Option("--mde", help="Monodepth2 weights folder (encoder.pth + depth.pth) or a train-mde output.")] = None,
    split: Annotated[str | None, typer.Option("--split", help="Split name or split file (default: every sample).")] = None,
    layers: Annotated[str, typer.Option("--layers", help="Layers to cache: 0..4 / X0..X4 / stem, comma-separated, or all.")] = "0,1,2,3,4",
    dtype: Annotated[str, typer.Option("--dtype", help="float16 (default) or float32 for the layers.")] = "float16",
    shard: Annotated[str | None, typer.Option("--shard", help="K/N: process shard K of N (merged when all are done).")] = None,
    merge: Annotated[bool, typer.Option("--merge", help="Join finished --shard files into the one cache.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing cache made with other settings.")] = False,
    option: Annotated[list[str] | None, typer.Option("--option", "-o", help="Loader option KEY=VALUE (repeatable), e.g. -o gt=velodyne.")] = None,
    out: Annotated[Path, typer.Option("--out", help="Cache folder (writes OUT/DATASET/SPLIT.h5).")] = Path("cache"),
    device: Device = "cpu",
    batch_size: BatchSize = 8,
    workers: Workers = 0,
    quiet: Quiet = False,
):
    """Run the depth network over a split and cache X0..X4 and the disparity to HDF5."""
    from dsdtool.configio import parse_shard
    from dsdtool.data.base import DatasetRef
    from dsdtool.extract import ExtractConfig
    from dsdtool.extract import extract as run
    from dsdtool.features import parse_extract_layers

    cfg = ExtractConfig(data=DatasetRef.parse(dataset, root, split, option or []), mde=mde, out=out,
                        layers=parse_extract_layers(layers), dtype=dtype, batch_size=batch_size,
                        workers=workers, device=device, shard=parse_shard(shard), merge=merge,
                        overwrite=overwrite)
    typer.echo(str(run(cfg, quiet=_quiet(quiet))))


# --- detectors -----------------------------------------------------------------------------


# Detector names for the CLI choices, generated from the registry (no torch imported here).
from dsdtool.detectors.base import BASELINES as _BASELINES  # noqa: E402
from dsdtool.detectors.base import DETECTORS as _DETECTORS  # noqa: E402

DetectorName = enum.Enum("DetectorName", {n: n for n in _DETECTORS}, type=str)
BaselineName = enum.Enum("BaselineName", {n: n for n in _BASELINES}, type=str)

Opt = Annotated[list[str] | None, typer.Option("--opt", help="Any config field as KEY=VALUE (repeatable), e.g. --opt ngf=32.")]
Restart = Annotated[bool, typer.Option("--restart", help="Ignore a finished fit or a resume checkpoint in --out and fit again.")]
ValCache = Annotated[Path | None, typer.Option("--val-cache", help="ID validation cache: scored after fitting; its 95 %-TPR thresholds go to thresholds.json.")]
Tpr = Annotated[float, typer.Option("--tpr", help="ID true-positive rate of the operating point (thresholds).")]


def _set(options: dict, **values) -> dict:
    """Merge explicitly given CLI options (not None) over --opt pairs."""
    out = dict(options)
    out.update({k: v for k, v in values.items() if v is not None})
    return out


def _parse_hw(text: str | None, field: str):
    from dsdtool.errors import ConfigError

    if text is None:
        return None, None
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.isdigit() for p in parts):
        raise ConfigError(f"{field}: expected HEIGHTxWIDTH such as 80x160, got {text!r}")
    return int(parts[0]), int(parts[1])


def _score_options(**values) -> dict:
    return {k: v for k, v in values.items() if v is not None}


def _echo_score(summary: dict) -> None:
    variants = ", ".join(f"{v} {m:.4g}" for v, m in summary["variants"].items())
    typer.echo(f"scored {summary['n']} samples with {summary['detector']} in {summary['seconds']:.2f} s "
               f"({summary['images_per_s']} images/s); mean score: {variants}; appended to {summary['out']}")
    for v, f in summary.get("flagged", {}).items():
        typer.echo(f"  {v}: {100 * f:.1f} % flagged OOD at the validation threshold")


@app.command("train-i2i")
@handled
def train_i2i(
    cache: Annotated[Path, typer.Option("--cache", help="ID training cache (HDF5 from `dsdtool extract`).")],
    layer: Annotated[str, typer.Option("--layer", help="I2I input: 0..4, X0..X4, a comma list, or all.")] = "3",
    out: Annotated[Path, typer.Option("--out", help="Model folder (one sub-folder per layer).")] = Path("i2i"),
    epochs: Annotated[int | None, typer.Option("--epochs", help="Total epochs (default 200, as the seed).")] = None,
    decay_epochs: Annotated[int | None, typer.Option("--decay-epochs", help="Last epochs with linear LR decay (default 100).")] = None,
    batch_size: Annotated[int | None, typer.Option("--batch-size", help="Samples per batch (default 8).")] = None,
    lr: Annotated[float | None, typer.Option("--lr", help="Adam learning rate (default 2e-4).")] = None,
    lambda_l1: Annotated[float | None, typer.Option("--lambda-l1", help="Weight of the L1 term (default 100).")] = None,
    num_downs: Annotated[int | None, typer.Option("--num-downs", help="U-Net downsamplings (default auto from the size; 8 = unet_256).")] = None,
    init_from: Annotated[Path | None, typer.Option("--init-from", help="Start from a published pix2pix latest_net_G.pth (--layer 0 only).")] = None,
    val_cache: ValCache = None,
    tpr: Tpr = 0.95,
    opt: Opt = None,
    restart: Restart = False,
    device: Device = "cpu",
    seed: Seed = 0,
    quiet: Quiet = False,
):
    """Fit one pix2pix image-to-image translator per chosen layer from a cache."""
    from dsdtool.configio import apply_options, parse_opt_pairs
    from dsdtool.detectors.fitting import TrainI2IConfig
    from dsdtool.detectors.fitting import train_i2i as run
    from dsdtool.detectors.i2i import I2IConfig
    from dsdtool.features import parse_layers

    options = _set(parse_opt_pairs(opt), epochs=epochs, decay_epochs=decay_epochs, batch_size=batch_size,
                   lr=lr, lambda_l1=lambda_l1, num_downs=num_downs)
    if epochs is not None and decay_epochs is None and "decay_epochs" not in options:
        options["decay_epochs"] = epochs // 2  # pix2pix: half constant, half decay
    i2i = apply_options(I2IConfig(), options)
    cfg = TrainI2IConfig(cache=cache, out=out, layers=parse_layers(layer), i2i=i2i, val_cache=val_cache,
                         init_from=init_from, tpr=tpr, device=device, seed=seed, restart=restart)
    for r in run(cfg, quiet=_quiet(quiet)):
        last = r.get("last_epoch", {})
        extra = f"; thresholds {r['thresholds']}" if "thresholds" in r else ""
        typer.echo(f"{r['layer']}: {r['folder']} (L1_disp {last.get('L1_disp', float('nan')):.4f} in the last epoch){extra}")


@baselines_app.command("fit")
@handled
def baselines_fit(
    name: Annotated[BaselineName, typer.Argument(help="The baseline to fit.")],
    cache: Annotated[Path, typer.Option("--cache", help="ID training cache (HDF5 from `dsdtool extract`).")],
    out: Annotated[Path, typer.Option("--out", help="Model folder.")] = Path("baseline"),
    epochs: Annotated[int | None, typer.Option("--epochs", help="Training epochs (default: the reference's, see docs/detectors.md).")] = None,
    batch_size: Annotated[int | None, typer.Option("--batch-size", help="Samples per batch.")] = None,
    lr: Annotated[float | None, typer.Option("--lr", help="Learning rate.")] = None,
    image_size: Annotated[str | None, typer.Option("--image-size", help="vae, lr, ssd: network input HEIGHTxWIDTH.")] = None,
    kl_weight: Annotated[float | None, typer.Option("--kl-weight", help="vae: weight of the KL term (default 0 = the reference, no KL).")] = None,
    latent_dim: Annotated[int | None, typer.Option("--latent-dim", help="vae: latent size (default 2).")] = None,
    clusters: Annotated[int | None, typer.Option("--clusters", help="ssd: k-means clusters (default 1).")] = None,
    covariance: Annotated[str | None, typer.Option("--covariance", help="ssd: ledoit_wolf (default) or empirical (the reference's pinv).")] = None,
    variants: Annotated[str | None, typer.Option("--variants", help="ssd: contrastive,pooled (default both).")] = None,
    backbone: Annotated[str | None, typer.Option("--backbone", help="ssd: resnet18 (default) or convnet.")] = None,
    val_cache: ValCache = None,
    tpr: Tpr = 0.95,
    opt: Opt = None,
    restart: Restart = False,
    device: Device = "cpu",
    seed: Seed = 0,
    quiet: Quiet = False,
):
    """Fit a baseline detector on an ID training cache."""
    from dsdtool.configio import apply_options, parse_opt_pairs
    from dsdtool.detectors.base import get_detector
    from dsdtool.detectors.fitting import BaselineFitConfig, fit_baseline

    h, w = _parse_hw(image_size, "--image-size")
    specific = {"kl_weight": ("--kl-weight", kl_weight), "latent_dim": ("--latent-dim", latent_dim),
                "clusters": ("--clusters", clusters), "covariance": ("--covariance", covariance),
                "variants": ("--variants", variants), "backbone": ("--backbone", backbone),
                "image_height": ("--image-size", h), "image_width": ("--image-size", w)}
    cls = get_detector(name.value)
    import dataclasses

    fields = {f.name for f in dataclasses.fields(cls.config_cls)}
    for key, (flag, value) in specific.items():
        if value is not None and key not in fields:
            raise DsdError_(f"{flag}: does not apply to {name.value} (it applies to "
                            + ", ".join(n for n in _BASELINES if key in {f.name for f in dataclasses.fields(get_detector(n).config_cls)})
                            + ")")
    options = _set(parse_opt_pairs(opt), epochs=epochs, batch_size=batch_size, lr=lr,
                   **{k: v for k, (_, v) in specific.items()})
    det_cfg = apply_options(cls.config_cls(), options)
    cfg = BaselineFitConfig(name=name.value, cache=cache, out=out, detector=det_cfg, val_cache=val_cache,
                            tpr=tpr, device=device, seed=seed, restart=restart)
    r = fit_baseline(cfg, quiet=_quiet(quiet))
    extra = f"; thresholds {r['thresholds']}" if "thresholds" in r else ""
    typer.echo(f"{name.value}: fitted into {r['folder']} in {r['fit_seconds']} s{extra}")


@baselines_app.command("score")
@handled
def baselines_score(
    name: Annotated[BaselineName, typer.Argument(help="The baseline to score with.")],
    model: Annotated[Path, typer.Option("--model", help="Folder of the fitted baseline.")],
    cache: Annotated[Path, typer.Option("--cache", help="Cache to score.")],
    out: Annotated[Path, typer.Option("--out", help="scores.csv to append to.")] = Path("scores.csv"),
    steps: Annotated[int | None, typer.Option("--steps", help="lr: encoder optimisation steps per image (default 100).")] = None,
    step_lr: Annotated[float | None, typer.Option("--step-lr", help="lr: Adam learning rate of those steps (default 2e-4).")] = None,
    importance_samples: Annotated[int | None, typer.Option("--importance-samples", help="lr: IWAE samples per NLL (default 1000).")] = None,
    maps: Annotated[Path | None, typer.Option("--maps", help="Folder for per-pixel maps (ts, imgdec, post, drop, log).")] = None,
    threshold_from: Annotated[Path | None, typer.Option("--threshold-from", help="ID validation scores.csv or thresholds.json: flag OOD at its 95 %-TPR threshold.")] = None,
    threshold_split: Annotated[str | None, typer.Option("--threshold-split", help="DATASET:SPLIT of the validation rows when the file holds several.")] = None,
    tpr: Tpr = 0.95,
    opt: Opt = None,
    device: Device = "cpu",
    batch_size: BatchSize = 16,
    seed: Seed = 0,
    quiet: Quiet = False,
):
    """Score a cache with a fitted baseline detector (appends to scores.csv)."""
    from dsdtool.configio import parse_opt_pairs, parse_split_ref
    from dsdtool.scoring import ScoreConfig, run_score

    options = _set(parse_opt_pairs(opt), **_score_options(steps=steps, step_lr=step_lr, importance_samples=importance_samples))
    if options and name.value != "lr" and any(k in options for k in ("steps", "step_lr", "importance_samples")):
        raise DsdError_("--steps/--step-lr/--importance-samples: apply to the lr baseline only")
    cfg = ScoreConfig(cache=cache, detector=name.value, model=model, out=out, maps=maps,
                      threshold_from=threshold_from, tpr=tpr,
                      threshold_split=parse_split_ref(threshold_split, "--threshold-split") if threshold_split else None,
                      options=options, device=device, batch_size=batch_size, seed=seed)
    _echo_score(run_score(cfg, quiet=_quiet(quiet)))


@app.command("score")
@handled
def score(
    cache: Annotated[Path, typer.Option("--cache", help="Cache to score (HDF5 from `dsdtool extract`).")],
    model: Annotated[Path, typer.Option("--model", help="Fitted detector folder (for i2i: the train-i2i --out, one layer's folder, or a pix2pix latest_net_G.pth).")],
    detector: Annotated[DetectorName, typer.Option("--detector", help="Which detector the model is.")] = DetectorName("i2i"),
    out: Annotated[Path, typer.Option("--out", help="scores.csv to append to.")] = Path("scores.csv"),
    maps: Annotated[Path | None, typer.Option("--maps", help="Folder for per-pixel uncertainty maps (float16 .npy per sample + PNGs).")] = None,
    maps_png: Annotated[int, typer.Option("--maps-png", help="Colour PNGs for the first N samples.")] = 8,
    maps_vmax: Annotated[float, typer.Option("--maps-vmax", help="Top of the PNG colour scale (0 = 99th percentile of those maps).")] = 0.0,
    test_mode: Annotated[str | None, typer.Option("--test-mode", help="i2i: eval (default: running BN stats, no dropout) or pix2pix (batch stats, seeded dropout, batch 1).")] = None,
    threshold_from: Annotated[Path | None, typer.Option("--threshold-from", help="ID validation scores.csv or thresholds.json: flag OOD at its 95 %-TPR threshold.")] = None,
    threshold_split: Annotated[str | None, typer.Option("--threshold-split", help="DATASET:SPLIT of the validation rows when the file holds several.")] = None,
    tpr: Tpr = 0.95,
    opt: Opt = None,
    device: Device = "cpu",
    batch_size: BatchSize = 16,
    seed: Seed = 0,
    quiet: Quiet = False,
):
    """Per-image OOD scores (and optional uncertainty maps) for a cache."""
    from dsdtool.configio import parse_opt_pairs, parse_split_ref
    from dsdtool.scoring import ScoreConfig, run_score

    options = _set(parse_opt_pairs(opt), test_mode=test_mode)
    cfg = ScoreConfig(cache=cache, detector=detector.value, model=model, out=out, maps=maps, maps_png=maps_png,
                      maps_vmax=maps_vmax, threshold_from=threshold_from, tpr=tpr,
                      threshold_split=parse_split_ref(threshold_split, "--threshold-split") if threshold_split else None,
                      options=options, device=device, batch_size=batch_size, seed=seed)
    _echo_score(run_score(cfg, quiet=_quiet(quiet)))


# --- evaluation ----------------------------------------------------------------------------


@eval_app.command("ood")
@handled
def eval_ood(
    scores: Annotated[Path, typer.Option("--scores", help="A scores.csv file.")],
    id_: Annotated[str, typer.Option("--id", help="ID split as DATASET:SPLIT.")],
    ood: Annotated[list[str], typer.Option("--ood", help="OOD split(s) as DATASET:SPLIT; repeat or comma-separate.")],
    convention: Annotated[str, typer.Option("--convention", help="dsdtool (default), pytorch-ood or openood.")] = "dsdtool",
    detector: Annotated[str | None, typer.Option("--detector", help="Only this detector.")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="CSV file or folder for the table.")] = None,
):
    """OOD metrics (FPR95, DERR, AUROC, AUIN, AUOUT in %) per detector and variant."""
    from dsdtool.configio import parse_split_ref
    from dsdtool.evaluate import EvalOODConfig
    from dsdtool.evaluate import eval_ood as run
    from dsdtool.metrics.ood import CONVENTIONS, OOD_KEYS

    if convention not in CONVENTIONS:
        raise DsdError_(f"--convention: {convention!r} is not one of {', '.join(CONVENTIONS)}")
    refs = tuple(parse_split_ref(r.strip(), "--ood") for item in ood for r in item.split(",") if r.strip())
    cfg = EvalOODConfig(scores=scores, id_ref=parse_split_ref(id_, "--id"), ood_refs=refs,
                        convention=convention, out=out, detector=detector)
    table = run(cfg)
    shown = table.copy()
    for k in OOD_KEYS:
        shown[k] = (100 * shown[k]).map(lambda v: f"{v:.2f}")
    typer.echo(shown.drop(columns=["convention"]).to_string(index=False))
    typer.echo(f"(percent; convention {convention}; higher score = more OOD)")


def DsdError_(msg: str):  # noqa: N802 - a tiny factory so option checks read as raises
    from dsdtool.errors import ConfigError

    return ConfigError(msg)


@eval_app.command("depth")
@handled
def eval_depth(
    cache: Annotated[Path, typer.Option("--cache", help="A feature cache <out>/<dataset>/<split>.h5 with ground truth.")],
    scaling: Annotated[str, typer.Option("--scaling", help="median (monocular), none (metric), stereo (x5.4) or a number.")] = "median",
    crop: Annotated[str | None, typer.Option("--crop", help="garg or eigen (KITTI Eigen-split crops).")] = None,
    min_depth: Annotated[float, typer.Option("--min-depth", help="Valid ground truth above this (m).")] = 1e-3,
    max_depth: Annotated[float, typer.Option("--max-depth", help="Valid ground truth below this (m); prediction clamp.")] = 80.0,
    gt: Annotated[str, typer.Option("--gt", help="cache (model resolution) or native (re-read from --gt-root).")] = "cache",
    gt_root: Annotated[Path | None, typer.Option("--gt-root", help="Dataset root for --gt native.")] = None,
    option: Annotated[list[str] | None, typer.Option("--option", "-o", help="Loader option KEY=VALUE for --gt native (default: those the cache was made with).")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="CSV file (or folder) for per-image rows + the mean row.")] = None,
):
    """Depth metrics of a cached prediction against the cached ground truth."""
    from dsdtool.evaluate import DEPTH_SCALINGS, EvalDepthConfig
    from dsdtool.evaluate import eval_depth as run

    factor = 1.0
    if scaling not in DEPTH_SCALINGS:
        try:
            factor = float(scaling)
        except ValueError:
            raise DsdError_(f"--scaling: expected median, none, stereo or a positive number, got {scaling!r}") from None
        scaling = "factor"
    from dsdtool.configio import parse_opt_pairs

    cfg = EvalDepthConfig(cache=cache, out=out, scaling=scaling, factor=factor, crop=crop,
                          min_depth=min_depth, max_depth=max_depth, gt=gt, gt_root=gt_root,
                          dataset_options=tuple(sorted(parse_opt_pairs(option, "--option").items())))
    table = run(cfg)
    mean = table[table["key"] == "mean"].iloc[0]
    n = len(table) - 1
    typer.echo(f"{mean['dataset']}/{mean['split']}: {n} images, scaling {mean['scaling']}, gt {mean['gt']}")
    typer.echo("  ".join(f"{k} {mean[k]:.4f}" for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")))


@eval_app.command("stereo")
@handled
def eval_stereo(
    dataset: Annotated[str, typer.Option("--dataset", help="Stereo dataset format (kitti2015, cityscapes, ...).")] = "kitti2015",
    root: Annotated[Path | None, typer.Option("--root", help="Dataset root folder.")] = None,
    split: Annotated[str | None, typer.Option("--split", help="Split name or list file (default: every frame).")] = None,
    matcher: Annotated[str, typer.Option("--matcher", help="sgbm or msnet2d.")] = "sgbm",
    preset: Annotated[str, typer.Option("--preset", help="SGBM preset: kitti, kitti_quality, fast, opencv.")] = "kitti",
    weights: Annotated[Path | None, typer.Option("--weights", help="MSNet2D checkpoint (.ckpt).")] = None,
    max_disp: Annotated[int, typer.Option("--max-disp", help="Disparity search range in px.")] = 192,
    lr_check: Annotated[bool, typer.Option("--lr-check", help="Full left-right consistency check (SGBM).")] = False,
    gt: Annotated[str, typer.Option("--gt", help="occ (disp_occ_0, default, the KITTI ranking) or noc.")] = "occ",
    fill: Annotated[str, typer.Option("--fill", help="background (devkit interpolation of holes) or none.")] = "background",
    max_gt_disp: Annotated[float | None, typer.Option("--max-gt-disp", help="Ignore gt >= this (GwcNet/MSNet use 192).")] = None,
    limit: Annotated[int | None, typer.Option("--limit", help="Only the first N pairs.")] = None,
    save_disp: Annotated[bool, typer.Option("--save-disp", help="Write predictions as disp_0/<key>.png (devkit format).")] = False,
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("eval_stereo"),
    device: Device = "cpu",
    quiet: Quiet = False,
):
    """Stereo metrics (EPE, D1 all/bg/fg, Thres1-3) of a matcher on a stereo dataset."""
    from dsdtool.data.base import DatasetRef
    from dsdtool.stereo.evaluate import EvalStereoConfig
    from dsdtool.stereo.evaluate import eval_stereo as run

    if root is None:
        raise DsdError_("--root: missing; pass the dataset folder (e.g. the unpacked data_scene_flow with training/)")
    cfg = EvalStereoConfig(data=DatasetRef(dataset, root, split), out=out, matcher=matcher, preset=preset,
                           weights=weights, max_disp=max_disp, lr_check=lr_check, gt=gt, fill=fill,
                           max_gt_disp=max_gt_disp, limit=limit, save_disp=save_disp, device=device,
                           quiet=_quiet(quiet))
    df = run(cfg)
    agg = df[df["row"] != "image"].set_index("key")
    for key in ("per_image_mean", "pooled"):
        r = agg.loc[key]
        typer.echo(f"{key:>15}: EPE {r['EPE']:.3f} px  D1 {100 * r['D1']:.2f}%  D1-bg {100 * r['D1_bg']:.2f}%  "
                   f"D1-fg {100 * r['D1_fg']:.2f}%  >1px {100 * r['Thres1']:.2f}%  >2px {100 * r['Thres2']:.2f}%  "
                   f">3px {100 * r['Thres3']:.2f}%  density {100 * r['density']:.1f}%  {r['runtime_s']:.3f} s/pair")
    typer.echo(f"{int((df['row'] == 'image').sum())} pairs; per-image rows and aggregates in {out / 'stereo_metrics.csv'}")


# --- stereo, uav ---------------------------------------------------------------------------


@app.command("stereo")
@handled
def stereo(
    left: Annotated[Path | None, typer.Option("--left", help="Left rectified image.")] = None,
    right: Annotated[Path | None, typer.Option("--right", help="Right rectified image.")] = None,
    calib: Annotated[Path | None, typer.Option("--calib", help="Calibration file of the pair.")] = None,
    calib_format: Annotated[str, typer.Option("--calib-format", help="kitti (raw calib_cam_to_cam), kitti2015 or cityscapes (camera JSON).")] = "kitti",
    cameras: Annotated[str, typer.Option("--cameras", help="KITTI raw pair: color (P_rect_02/03) or gray (00/01).")] = "color",
    fx: Annotated[float | None, typer.Option("--fx", help="Focal length in px (instead of --calib).")] = None,
    fy: Annotated[float | None, typer.Option("--fy", help="Vertical focal length in px (default --fx).")] = None,
    cx: Annotated[float | None, typer.Option("--cx", help="Principal point x in px.")] = None,
    cy: Annotated[float | None, typer.Option("--cy", help="Principal point y in px.")] = None,
    baseline: Annotated[float | None, typer.Option("--baseline", help="Stereo baseline in metres.")] = None,
    dataset: Annotated[str | None, typer.Option("--dataset", help="Take the pair from a dataset (e.g. kitti2015).")] = None,
    root: Annotated[Path | None, typer.Option("--root", help="Dataset root (with --dataset).")] = None,
    split: Annotated[str | None, typer.Option("--split", help="Dataset split (with --dataset).")] = None,
    index: Annotated[int, typer.Option("--index", help="Sample index (with --dataset).")] = 0,
    matcher: Annotated[str, typer.Option("--matcher", help="sgbm (default) or msnet2d.")] = "sgbm",
    preset: Annotated[str, typer.Option("--preset", help="SGBM preset: kitti, kitti_quality, fast, opencv.")] = "kitti",
    weights: Annotated[Path | None, typer.Option("--weights", help="MSNet2D checkpoint (.ckpt).")] = None,
    max_disp: Annotated[int, typer.Option("--max-disp", help="Disparity search range in px.")] = 192,
    lr_check: Annotated[bool, typer.Option("--lr-check", help="Full left-right consistency check (SGBM).")] = False,
    fill: Annotated[str, typer.Option("--fill", help="Hole filling: none or background (KITTI devkit style).")] = "none",
    max_depth: Annotated[float, typer.Option("--max-depth", help="Drop points farther than this many metres (0 = keep all).")] = 80.0,
    convention: Annotated[str, typer.Option("--convention", help="Cloud axes: opencv (y down, z forward) or opengl (y up, z back).")] = "opencv",
    ascii_ply: Annotated[bool, typer.Option("--ascii", help="Write ASCII PLY instead of binary.")] = False,
    voxel_size: Annotated[float, typer.Option("--voxel-size", help="Voxel edge in metres (0 = no voxel grid).")] = 0.05,
    voxel_format: Annotated[str, typer.Option("--voxel-format", help="centers (plain PLY), open3d (read_voxel_grid) or both.")] = "centers",
    density: Annotated[bool, typer.Option("--density/--no-density", help="Point-cloud density statistics.")] = True,
    density_radius: Annotated[float | None, typer.Option("--density-radius", help="Density sphere radius in m (default: CloudCompare's).")] = None,
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("stereo_out"),
    device: Device = "cpu",
    quiet: Quiet = False,
):
    """Disparity, depth, PLY point cloud, voxel grid and density from a rectified pair."""
    from dsdtool.data.base import DatasetRef
    from dsdtool.stereo.pipeline import StereoConfig, run_stereo

    cfg = StereoConfig(out=out, left=left, right=right, calib=calib, calib_format=calib_format, cameras=cameras,
                       fx=fx, fy=fy, cx=cx, cy=cy, baseline_m=baseline,
                       data=None if dataset is None else DatasetRef.parse(dataset, root, split),
                       index=index, matcher=matcher, preset=preset, weights=weights, max_disp=max_disp,
                       lr_check=lr_check, fill=fill, max_depth_m=max_depth if max_depth > 0 else None,
                       convention=convention, ply_ascii=ascii_ply, voxel_size_m=voxel_size,
                       voxel_format=voxel_format, density=density, density_radius_m=density_radius,
                       device=device, quiet=_quiet(quiet))
    res = run_stereo(cfg)
    s, t = res.summary, res.timing_s
    typer.echo(f"disparity: {100 * s['valid_disparity_fraction']:.1f}% valid, {t['disparity']:.3f} s ({s['matcher']['matcher']})")
    typer.echo(f"cloud: {s['points']} points -> {res.files['cloud_ply']}")
    if "voxels" in s:
        typer.echo(f"voxels: {s['voxels']['count']} of {s['voxels']['voxel_size_m']} m")
    if "density" in s:
        d = s["density"]
        typer.echo(f"density (R = {d['radius_m']:.4g} m): neighbours {d['neighbors']['gaussian_mean']:.4g} "
                   f"+- {d['neighbors']['gaussian_std']:.4g}, surface {d['surface_density']['gaussian_mean']:.4g}/m2, "
                   f"volume {d['volume_density']['gaussian_mean']:.4g}/m3")
    if "metrics_vs_ground_truth" in s:
        m = s["metrics_vs_ground_truth"]
        typer.echo(f"vs ground truth: EPE {m['EPE']:.3f} px, D1 {100 * m['D1']:.2f}%, density {100 * m['density']:.1f}%")
    typer.echo(f"total {t['total']:.3f} s; outputs in {out}")


@uav_app.command("scale")
@handled
def uav_scale(
    dataset: Annotated[str, typer.Option("--dataset", help="Dataset format: midair or kitti.")],
    root: Annotated[Path, typer.Option("--root", help="Dataset root folder.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder (frames.csv, config.json).")] = Path("uav_out"),
    split: Annotated[str | None, typer.Option("--split", help="Split name or split file (default: every frame).")] = None,
    option: Annotated[list[str] | None, typer.Option("--option", "-o", help="Loader option KEY=VALUE (repeatable), e.g. -o gt=stereo_disparity.")] = None,
    depth: Annotated[str, typer.Option("--depth", help="Relative depth: oracle (ground truth / --oracle-scale) or mde.")] = "oracle",
    mde: Annotated[Path | None, typer.Option("--mde", help="Depth network (Monodepth2 folder or dsdtool checkpoint) for --depth mde.")] = None,
    oracle_scale: Annotated[float, typer.Option("--oracle-scale", help="The unknown constant of --depth oracle.")] = 10.0,
    disp_mode: Annotated[str, typer.Option("--disp-mode", help="Network output to relative depth: monodepth2 (disp_to_depth) or inverse (1/disp).")] = "monodepth2",
    position: Annotated[str, typer.Option("--position", help="Position source: gt or gps.")] = "gt",
    attitude: Annotated[str, typer.Option("--attitude", help="Attitude source: gt or imu.")] = "gt",
    no_attitude: Annotated[bool, typer.Option("--no-attitude", help="Ablation: assume no rotation between frames (baseline length only).")] = False,
    matcher: Annotated[str, typer.Option("--matcher", help="Features: sift or orb (faster).")] = "sift",
    n_features: Annotated[int, typer.Option("--n-features", help="Keypoints per image.")] = 1000,
    ratio: Annotated[float, typer.Option("--ratio", help="Lowe ratio-test threshold.")] = 0.8,
    ransac: Annotated[str, typer.Option("--ransac", help="Outlier rejection: essential, fundamental or none.")] = "essential",
    ransac_px: Annotated[float, typer.Option("--ransac-px", help="RANSAC inlier threshold in pixels.")] = 1.0,
    interval: Annotated[int, typer.Option("--interval", help="Frame gap k: frame i against frame i-k.")] = 1,
    estimator: Annotated[str, typer.Option("--estimator", help="Relative displacement: projected, vector or norm.")] = "projected",
    weighting: Annotated[str, typer.Option("--weighting", help="Match weights: inverse_depth or none.")] = "inverse_depth",
    outlier_k: Annotated[float, typer.Option("--outlier-k", help="Drop matches beyond k robust sigmas.")] = 3.0,
    min_matches: Annotated[int, typer.Option("--min-matches", help="Fewer matches: status too_few_matches.")] = 15,
    min_baseline_m: Annotated[float, typer.Option("--min-baseline-m", help="Smaller displacement: status zero_baseline.")] = 0.05,
    smooth: Annotated[str, typer.Option("--smooth", help="Causal smoothing of the scale: none, median or ema.")] = "none",
    smooth_window: Annotated[int, typer.Option("--smooth-window", help="Frames of the running median.")] = 5,
    smooth_alpha: Annotated[float, typer.Option("--smooth-alpha", help="EMA weight of the newest scale.")] = 0.3,
    width: Annotated[int | None, typer.Option("--width", help="Working width in px (default: image size).")] = None,
    height: Annotated[int | None, typer.Option("--height", help="Working height in px.")] = None,
    limit: Annotated[int | None, typer.Option("--limit", help="Only the first N frames.")] = None,
    threads: Annotated[int | None, typer.Option("--threads", help="OpenCV threads.")] = None,
    device: Device = "cpu",
    seed: Seed = 0,
    quiet: Quiet = False,
):
    """Per-frame scale recovery from navigation data and matched features."""
    from dsdtool.data.base import DatasetRef
    from dsdtool.uav.config import UAVScaleConfig
    from dsdtool.uav.run import run_scale

    cfg = UAVScaleConfig(
        data=DatasetRef.parse(dataset, root, split, option or []), out=out, depth=depth, mde=mde, oracle_scale=oracle_scale,
        disp_mode=disp_mode, position=position, attitude=attitude, use_attitude=not no_attitude,
        matcher=matcher, n_features=n_features, ratio=ratio, ransac=ransac, ransac_px=ransac_px,
        interval=interval, estimator=estimator, weighting=weighting, outlier_k=outlier_k,
        min_matches=min_matches, min_baseline_m=min_baseline_m, smooth=smooth,
        smooth_window=smooth_window, smooth_alpha=smooth_alpha, width=width, height=height,
        limit=limit, threads=threads, device=device, seed=seed, quiet=_quiet(quiet),
    )
    table = run_scale(cfg)
    counts = table["status"].value_counts()
    ok = table[table["status"] == "ok"]
    typer.echo(f"{len(table)} frames: " + ", ".join(f"{s} {n}" for s, n in counts.items()))
    if len(ok):
        typer.echo(f"scale median {ok['scale'].median():.4g} (per-match spread median {ok['spread'].median():.3f}); "
                   f"ms/frame: depth {table['t_depth_ms'].mean():.1f}, detect {table['t_detect_ms'].mean():.1f}, "
                   f"match {ok['t_match_ms'].mean():.1f}, scale {ok['t_scale_ms'].mean():.2f}")
    typer.echo(f"wrote {out / 'frames.csv'}")


@uav_app.command("eval")
@handled
def uav_eval(
    scales: Annotated[list[Path], typer.Option("--scales", help="`uav scale` output folder or its frames.csv; repeat to combine runs.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder (metrics, frame_metrics, status, timing CSVs).")] = Path("uav_eval"),
    root: Annotated[Path | None, typer.Option("--root", help="Dataset root, if it moved since the run.")] = None,
    modes: Annotated[str | None, typer.Option("--modes", help="Comma list of raw, smooth, sequence, gt_median (default: all that apply).")] = None,
    min_depth: Annotated[float, typer.Option("--min-depth", help="Ground-truth lower bound in metres.")] = 1e-3,
    max_depth: Annotated[float | None, typer.Option("--max-depth", help="Ground-truth cap in metres (default: midair 500, kitti 80).")] = None,
    crop: Annotated[str, typer.Option("--crop", help="auto (garg for kitti), none, garg or eigen.")] = "auto",
    device: Device = "cpu",
    quiet: Quiet = False,
):
    """Absolute-depth metrics and per-stage timing of the scale recovery."""
    from dsdtool.metrics import DEPTH_KEYS
    from dsdtool.uav.config import UAVEvalConfig
    from dsdtool.uav.evaluate import run_eval

    mode_list = tuple(m.strip() for m in modes.split(",") if m.strip()) if modes else ()
    cfg = UAVEvalConfig(scales=tuple(scales), out=out, root=root, modes=mode_list, min_depth=min_depth,
                        max_depth=max_depth, crop=None if crop == "none" else crop, device=device,
                        quiet=_quiet(quiet))
    tables = run_eval(cfg)
    m = tables["metrics"]
    shown = m[m["sequence"] == "all"][["run", "mode", "n_frames", "n_evaluated", *DEPTH_KEYS, "scale_err_median"]].copy()
    for k in ("a1", "a2", "a3"):
        shown[k] = 100 * shown[k]
    typer.echo(shown.to_string(index=False, float_format=lambda v: f"{v:.4f}"))
    t = tables["timing"]
    typer.echo(t.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    typer.echo(f"(a1-a3 in %; skipped frames by status in {out / 'status.csv'}; wrote {out})")


# --- report, demo --------------------------------------------------------------------------


def _report_items(values) -> list[str]:
    """Items of a repeatable option that also takes comma-separated lists."""
    return [x.strip() for item in values or () for x in item.split(",") if x.strip()]


def _report_variants(values) -> tuple[tuple[str, str], ...]:
    from dsdtool.errors import ConfigError

    out = []
    for item in _report_items(values):
        det, sep, var = item.partition("=")
        if not sep or not det.strip() or not var.strip():
            raise ConfigError(f"--variant: expected DETECTOR=VARIANT (e.g. ssd=pooled), got {item!r}")
        out.append((det.strip(), var.strip()))
    return tuple(out)


ReportID = Annotated[str | None, typer.Option("--id", help="ID split as DATASET:SPLIT.")]
ReportOOD = Annotated[list[str] | None, typer.Option("--ood", help="OOD split(s) as DATASET:SPLIT; repeat or comma-separate.")]
ReportLayer = Annotated[int, typer.Option("--layer", help="I2I layer i of the per-method table (X_i).")]
ReportAggregate = Annotated[str, typer.Option("--aggregate", help="I2I aggregate: variants X{i}-AGG (mean, median, p95).")]
ReportConvention = Annotated[str, typer.Option("--convention", help="dsdtool (default), pytorch-ood or openood.")]
ReportVariant = Annotated[list[str] | None, typer.Option("--variant", help="DETECTOR=VARIANT shown in the per-method table; repeatable.")]


@report_app.command("tables")
@handled
def report_tables(
    scores: Annotated[Path | None, typer.Option("--scores", help="A scores.csv file.")] = None,
    runs: Annotated[list[str] | None, typer.Option("--runs", help="Scores files of runs with different seeds (mean ± std); repeat or comma-separate.")] = None,
    id_: ReportID = None,
    ood: ReportOOD = None,
    out: Annotated[Path, typer.Option("--out", help="Tables folder.")] = Path("tables"),
    layer: ReportLayer = 3,
    aggregate: ReportAggregate = "mean",
    convention: ReportConvention = "dsdtool",
    variant: ReportVariant = None,
    bootstrap: Annotated[int, typer.Option("--bootstrap", help="Bootstrap resamples for percentile CIs (0 = none).")] = 0,
    ci: Annotated[float, typer.Option("--ci", help="Coverage of the bootstrap interval.")] = 0.95,
    seed: Seed = 0,
    depth: Annotated[list[str] | None, typer.Option("--depth", help="Depth-metric CSV(s) (eval depth); repeat or comma-separate.")] = None,
    stereo: Annotated[list[str] | None, typer.Option("--stereo", help="Stereo-metric CSV(s) (eval stereo).")] = None,
    scale: Annotated[list[str] | None, typer.Option("--scale", help="Scale-recovery metric CSV(s) (uav eval).")] = None,
    quiet: Quiet = False,
):
    """Per-layer (Table S1) and per-method (Table S2) tables, plus depth, stereo and scale."""
    from dsdtool.configio import parse_split_ref
    from dsdtool.report.tables import ReportTablesConfig, write_tables

    cfg = ReportTablesConfig(
        out=out, scores=scores, runs=tuple(Path(p) for p in _report_items(runs)),
        id_ref=parse_split_ref(id_, "--id") if id_ else None,
        ood_refs=tuple(parse_split_ref(r, "--ood") for r in _report_items(ood)),
        layer=layer, aggregate=aggregate, convention=convention, variants=_report_variants(variant),
        bootstrap=bootstrap, ci=ci, seed=seed,
        depth=tuple(Path(p) for p in _report_items(depth)),
        stereo=tuple(Path(p) for p in _report_items(stereo)),
        scale=tuple(Path(p) for p in _report_items(scale)),
    )
    written = write_tables(cfg, quiet=_quiet(quiet))
    typer.echo(written["tables.md"].read_text())
    typer.echo(f"wrote {len(written)} files to {out} (CSV values in %, see docs/report.md)")


@report_app.command("plots")
@handled
def report_plots(
    scores: Annotated[Path, typer.Option("--scores", help="A scores.csv file.")],
    id_: ReportID = None,
    ood: ReportOOD = None,
    out: Annotated[Path, typer.Option("--out", help="Plots folder.")] = Path("plots"),
    layer: ReportLayer = 3,
    aggregate: ReportAggregate = "mean",
    convention: ReportConvention = "dsdtool",
    variant: ReportVariant = None,
    examples: Annotated[Path | None, typer.Option("--examples", help="Maps folder written by `dsdtool score --maps`.")] = None,
    n_examples: Annotated[int, typer.Option("--n-examples", help="Samples per split in the example strip.")] = 4,
    dpi: Annotated[int, typer.Option("--dpi", help="PNG resolution.")] = 110,
    quiet: Quiet = False,
):
    """ROC curves, score histograms, severity curves and example-map strips."""
    from dsdtool.configio import parse_split_ref
    from dsdtool.report.plots import ReportPlotsConfig, write_plots

    cfg = ReportPlotsConfig(
        out=out, scores=scores, id_ref=parse_split_ref(id_, "--id") if id_ else None,
        ood_refs=tuple(parse_split_ref(r, "--ood") for r in _report_items(ood)),
        layer=layer, aggregate=aggregate, convention=convention, variants=_report_variants(variant),
        examples=examples, n_examples=n_examples, dpi=dpi,
    )
    written = write_plots(cfg, quiet=_quiet(quiet))
    n_png = sum(p.suffix == ".png" for p in written)
    typer.echo(f"wrote {n_png} figures ({len(written)} files) to {out}")


@app.command("demo")
@handled
def demo(
    out: Annotated[Path, typer.Option("--out", help="Output folder (everything lands here).")] = Path("demo_out"),
    world: Annotated[str, typer.Option("--world", help="driving (KITTI-format data) or drone (Mid-Air format).")] = "driving",
    size: Annotated[str, typer.Option("--size", help="small (CPU, <= 10 min), paper (640x192, seed epochs, GPU) or tiny.")] = "small",
    detectors: Annotated[str, typer.Option("--detectors", help="Comma list of detectors: the seed's set by default; imgdec, post, drop, log may be added (minutes each on a CPU).")] = "i2i,vae,lr,ssd,ts",
    layer: Annotated[int, typer.Option("--layer", help="I2I layer shown in the per-method table.")] = 3,
    device: Device = "cpu",
    seed: Seed = 0,
    workers: Annotated[int, typer.Option("--workers", help="Processes for rendering the synthetic data.")] = 2,
    quiet: Quiet = False,
):
    """The whole DSD evaluation on the built-in synthetic data, one command (resumes on rerun)."""
    from dsdtool.demo import DemoConfig, run_demo

    cfg = DemoConfig(out=out, world=world, size=size, detectors=tuple(d.strip() for d in detectors.split(",") if d.strip()),
                     table_layer=layer, device=device, seed=seed, workers=workers)
    summary = run_demo(cfg, quiet=_quiet(quiet))
    md = summary["tables"]
    for name in sorted(md):
        if name.endswith(".md") and name != "tables.md" and ("layers" in name or "methods" in name):
            typer.echo(Path(md[name]).read_text())
    typer.echo(f"stage seconds: {summary['stage_seconds']}")
    if summary["stage_seconds"] != summary["stage_seconds_when_run"]:
        typer.echo(f"stage seconds when they ran (reused stages took no time now): {summary['stage_seconds_when_run']}")
    typer.echo(f"all outputs under {summary['out']} (tables/, plots/, scores.csv, models/, config.json)")


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
