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
):
    """Check a dataset root + split: counts, resolution, ground truth present, what is missing."""
    not_available("datasets inspect")


# --- depth network and cache ---------------------------------------------------------------


@app.command("train-mde")
@handled
def train_mde(
    out: Annotated[Path, typer.Option("--out", help="Checkpoint folder.")] = Path("mde"),
    device: Device = "cpu",
    seed: Seed = 0,
    batch_size: BatchSize = 8,
    quiet: Quiet = False,
):
    """Train the Monodepth2-architecture depth network (ResNet-18 encoder)."""
    not_available("train-mde")


@app.command("extract")
@handled
def extract(
    out: Annotated[Path, typer.Option("--out", help="Cache folder.")] = Path("cache"),
    device: Device = "cpu",
    batch_size: BatchSize = 8,
    workers: Workers = 0,
    quiet: Quiet = False,
):
    """Run the depth network over a split and cache X0..X4 and the disparity to HDF5."""
    not_available("extract")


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
    out: Annotated[Path | None, typer.Option("--out", help="CSV file for the metrics.")] = None,
):
    """Depth metrics of a cached prediction against the cached ground truth."""
    not_available("eval depth")


@eval_app.command("stereo")
@handled
def eval_stereo(
    out: Annotated[Path | None, typer.Option("--out", help="Output folder.")] = None,
    quiet: Quiet = False,
):
    """Stereo metrics (EPE, D1 all/bg/fg, Thres1-3) of a matcher on a stereo dataset."""
    not_available("eval stereo")


# --- stereo, uav ---------------------------------------------------------------------------


@app.command("stereo")
@handled
def stereo(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("stereo_out"),
    device: Device = "cpu",
    quiet: Quiet = False,
):
    """Disparity, depth, PLY point cloud, voxel grid and density from a rectified pair."""
    not_available("stereo")


@uav_app.command("scale")
@handled
def uav_scale(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("uav_out"),
    quiet: Quiet = False,
):
    """Per-frame scale recovery from navigation data and matched features."""
    not_available("uav scale")


@uav_app.command("eval")
@handled
def uav_eval(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("uav_out"),
    quiet: Quiet = False,
):
    """Absolute-depth metrics and per-stage timing of the scale recovery."""
    not_available("uav eval")


# --- report, demo --------------------------------------------------------------------------


@report_app.command("tables")
@handled
def report_tables(
    out: Annotated[Path, typer.Option("--out", help="Tables folder.")] = Path("tables"),
):
    """Per-layer (Table S1) and per-method (Table S2) tables, plus depth, stereo and scale."""
    not_available("report tables")


@report_app.command("plots")
@handled
def report_plots(
    out: Annotated[Path, typer.Option("--out", help="Plots folder.")] = Path("plots"),
):
    """ROC curves, score histograms, severity curves and example-map strips."""
    not_available("report plots")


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
