"""The dsdtool command line (Typer). Commands parse options, build a config, call ONE library
function. A DsdError becomes one line on stderr and exit code 2; any other error exits 1 with
a one-line message (the traceback only under ``--debug``). No logic lives here.
"""

from __future__ import annotations

import functools
import logging
import sys
import traceback
from pathlib import Path
from typing import Annotated

import typer

from dsdtool import __version__
from dsdtool.errors import DsdError, NotAvailableError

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


def not_available(command: str, doc: str = "docs/roadmap.md"):
    raise NotAvailableError(f"`dsdtool {command}` is not available yet: see {doc}")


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
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("synth_data"),
    seed: Seed = 0,
    quiet: Quiet = False,
):
    """Write the built-in synthetic datasets (driving, drone; clear and shifted) in real formats."""
    not_available("datasets synth")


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
    from dsdtool.config import DatasetsInspectConfig
    from dsdtool.data.base import coerce_options, parse_option_pairs
    from dsdtool.data.inspect import inspect_dataset
    from dsdtool.errors import DatasetError

    raw = parse_option_pairs(option or [])
    if gt is not None:
        raw["gt"] = gt
    cfg = DatasetsInspectConfig(name=name, root=root, split=split, options=coerce_options(name, raw), samples=samples)
    rep = inspect_dataset(cfg.name, cfg.root, cfg.split, samples=cfg.samples, quiet=_quiet(quiet), **cfg.options)
    for line in rep.lines():
        typer.echo(line)
    if not rep.ok:
        first = rep.problems[0] if rep.problems else "no samples"
        raise DatasetError(f"{root}: {len(rep.problems)} sample(s) could not be read; first: {first}")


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
    height: Annotated[int, typer.Option("--height", help="Input height (multiple of 32).")] = 192,
    width: Annotated[int, typer.Option("--width", help="Input width (multiple of 32).")] = 640,
    num_layers: Annotated[int, typer.Option("--num-layers", help="ResNet depth: 18, 34 or 50.")] = 18,
    max_samples: Annotated[int | None, typer.Option("--max-samples", help="Train on a random subset of this size.")] = None,
    augment: Annotated[bool, typer.Option("--augment/--no-augment", help="Flip + colour jitter (Monodepth2's).")] = True,
    out: Annotated[Path, typer.Option("--out", help="Checkpoint folder.")] = Path("mde"),
    device: Device = "cpu",
    seed: Seed = 0,
    batch_size: BatchSize = 12,
    workers: Workers = 0,
    quiet: Quiet = False,
):
    """Train the Monodepth2-architecture depth network (ResNet-18 encoder)."""
    from dsdtool.config import TrainMDEConfig
    from dsdtool.models.train_mde import train_mde as run

    cfg = TrainMDEConfig(dataset=dataset, root=root, out=out, split=split, val_split=val_split,
                         supervision=supervision, depth_loss=depth_loss, epochs=epochs, lr=lr,
                         schedule=schedule, height=height, width=width, batch_size=batch_size,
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
    out: Annotated[Path, typer.Option("--out", help="Cache folder (writes OUT/DATASET/SPLIT.h5).")] = Path("cache"),
    device: Device = "cpu",
    batch_size: BatchSize = 8,
    workers: Workers = 0,
    quiet: Quiet = False,
):
    """Run the depth network over a split and cache X0..X4 and the disparity to HDF5."""
    from dsdtool.config import ExtractConfig, parse_extract_layers, parse_shard
    from dsdtool.extract import extract as run

    cfg = ExtractConfig(dataset=dataset, root=root, mde=mde, out=out, split=split,
                        layers=parse_extract_layers(layers), dtype=dtype, batch_size=batch_size,
                        workers=workers, device=device, shard=parse_shard(shard), merge=merge,
                        overwrite=overwrite)
    typer.echo(str(run(cfg, quiet=_quiet(quiet))))


# --- detectors -----------------------------------------------------------------------------


@app.command("train-i2i")
@handled
def train_i2i(
    out: Annotated[Path, typer.Option("--out", help="Model folder.")] = Path("i2i"),
    device: Device = "cpu",
    seed: Seed = 0,
    batch_size: BatchSize = 8,
    quiet: Quiet = False,
):
    """Fit one pix2pix image-to-image translator per chosen layer from a cache."""
    not_available("train-i2i")


@baselines_app.command("fit")
@handled
def baselines_fit(
    name: Annotated[str, typer.Argument(help="vae, lr, ssd or ts.")],
    out: Annotated[Path, typer.Option("--out", help="Model folder.")] = Path("baseline"),
    device: Device = "cpu",
    seed: Seed = 0,
    quiet: Quiet = False,
):
    """Fit a baseline detector on an ID training cache."""
    not_available("baselines fit")


@baselines_app.command("score")
@handled
def baselines_score(
    name: Annotated[str, typer.Argument(help="vae, lr, ssd or ts.")],
    out: Annotated[Path, typer.Option("--out", help="scores.csv to append to.")] = Path("scores.csv"),
    device: Device = "cpu",
    quiet: Quiet = False,
):
    """Score a cache with a fitted baseline detector (appends to scores.csv)."""
    not_available("baselines score")


@app.command("score")
@handled
def score(
    out: Annotated[Path, typer.Option("--out", help="scores.csv to append to.")] = Path("scores.csv"),
    device: Device = "cpu",
    quiet: Quiet = False,
):
    """Per-image OOD scores (and optional uncertainty maps) for a cache."""
    not_available("score")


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
    from dsdtool.config import EvalOODConfig, parse_split_ref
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
    out: Annotated[Path | None, typer.Option("--out", help="CSV file (or folder) for per-image rows + the mean row.")] = None,
):
    """Depth metrics of a cached prediction against the cached ground truth."""
    from dsdtool.config import DEPTH_SCALINGS, EvalDepthConfig
    from dsdtool.evaluate import eval_depth as run

    factor = 1.0
    if scaling not in DEPTH_SCALINGS:
        try:
            factor = float(scaling)
        except ValueError:
            raise DsdError_(f"--scaling: expected median, none, stereo or a positive number, got {scaling!r}") from None
        scaling = "factor"
    cfg = EvalDepthConfig(cache=cache, out=out, scaling=scaling, factor=factor, crop=crop,
                          min_depth=min_depth, max_depth=max_depth, gt=gt, gt_root=gt_root)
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
    from dsdtool.config import EvalStereoConfig
    from dsdtool.stereo.evaluate import eval_stereo as run

    if root is None:
        raise DsdError_("--root: missing; pass the dataset folder (e.g. the unpacked data_scene_flow with training/)")
    cfg = EvalStereoConfig(dataset=dataset, root=root, out=out, split=split, matcher=matcher, preset=preset,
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
    from dsdtool.config import StereoConfig
    from dsdtool.stereo.pipeline import run_stereo

    cfg = StereoConfig(out=out, left=left, right=right, calib=calib, calib_format=calib_format, cameras=cameras,
                       fx=fx, fy=fy, cx=cx, cy=cy, baseline_m=baseline, dataset=dataset, root=root, split=split,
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
    from dsdtool.config import UAVScaleConfig
    from dsdtool.data.base import coerce_options, parse_option_pairs
    from dsdtool.uav.run import run_scale

    options = coerce_options(dataset, parse_option_pairs(option or [])) if option else {}
    cfg = UAVScaleConfig(
        dataset=dataset, root=root, out=out, split=split, dataset_options=tuple(options.items()), depth=depth, mde=mde, oracle_scale=oracle_scale,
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
    from dsdtool.config import UAVEvalConfig
    from dsdtool.metrics import DEPTH_KEYS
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
    from dsdtool.config import ReportTablesConfig, parse_split_ref
    from dsdtool.report.tables import write_tables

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
    from dsdtool.config import ReportPlotsConfig, parse_split_ref
    from dsdtool.report.plots import write_plots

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
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("demo_out"),
    device: Device = "cpu",
    seed: Seed = 0,
    quiet: Quiet = False,
):
    """The whole DSD evaluation on the built-in synthetic data, one command."""
    not_available("demo")


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
