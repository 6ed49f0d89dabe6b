"""`dsdtool baselines fit | score NAME`: aliases of `dsdtool fit NAME` and `dsdtool score NAME`
for the detectors other than the I2I (vae, lr, ssd, ts and the wider ones).

Each calls the command it aliases (:func:`~dsdtool.commands.fit.fit`,
:func:`~dsdtool.commands.score.score`) with its options as given and the baselines' flags only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dsdtool.commands import fit as fit_cmd
from dsdtool.commands import score as score_cmd
from dsdtool.commands.common import (
    Opt,
    Quiet,
    alias_args,
    baseline_names,
    opt,
    option,
    with_detector_flags,
)
from dsdtool.commands.fit import (
    FitAmp,
    FitCache,
    FitCudnn,
    FitDeterministic,
    FitDevice,
    FitRestart,
    FitSeed,
    FitTpr,
    FitValCache,
)
from dsdtool.commands.score import (
    ScoreAmp,
    ScoreBatch,
    ScoreCudnn,
    ScoreDevice,
    ScoreOut,
    ScoreSeed,
    ScoreTpr,
    ThresholdFrom,
    ThresholdSplit,
)
from dsdtool.detectors.fitting import BaselineFitConfig
from dsdtool.scoring.run import ScoreConfig

app = typer.Typer(help="Aliases of `dsdtool fit NAME` and `dsdtool score NAME` for the baseline detectors.",
                  no_args_is_help=True)


@app.command("fit")
@with_detector_flags(baseline_names, "fit", choose={"name": lambda: typer.Argument(metavar="NAME", help="The baseline to fit.")})
def baselines_fit(
    name: str,
    cache: FitCache,
    val_cache: FitValCache = None,
    tpr: FitTpr = None,
    opt_: Opt = None,
    device: FitDevice = None,
    seed: FitSeed = None,
    amp: FitAmp = None,
    cudnn_benchmark: FitCudnn = None,
    deterministic: FitDeterministic = None,
    out: Annotated[Path | None, opt(BaselineFitConfig, "out", "--out", help="Model folder.")] = None,
    restart: FitRestart = None,
    quiet_: Quiet = False,
    **flags,
):
    """Alias of `dsdtool fit NAME` for a baseline detector (its own flags: see each flag's detectors).

    Under torchrun the processes share the training (DDP; --batch-size is the global batch)
    and rank 0 writes --out.
    """
    fit_cmd.fit(**alias_args(locals()), _among=baseline_names())


@app.command("score")
@with_detector_flags(baseline_names, "score", choose={"name": lambda: typer.Argument(metavar="NAME", help="The baseline to score with.")})
def baselines_score(
    name: str,
    cache: Annotated[Path, option("--cache", help="Cache to score.")],
    model: Annotated[Path, option("--model", help="Folder of the fitted baseline.")],
    threshold_from: ThresholdFrom = None,
    threshold_split: ThresholdSplit = None,
    tpr: ScoreTpr = None,
    opt_: Opt = None,
    device: ScoreDevice = None,
    amp: ScoreAmp = None,
    cudnn_benchmark: ScoreCudnn = None,
    batch_size: ScoreBatch = None,
    seed: ScoreSeed = None,
    out: ScoreOut = None,
    maps: Annotated[Path | None, opt(ScoreConfig, "maps", "--maps", help="Folder for per-pixel maps (ts, imgdec, post, drop, log).")] = None,
    quiet_: Quiet = False,
    **flags,
):
    """Alias of `dsdtool score NAME` for a baseline detector (appends to scores.csv)."""
    score_cmd.score(**alias_args(locals()), _among=baseline_names())
