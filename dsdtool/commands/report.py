"""`dsdtool report tables | plots`: tables and figures from scores and metric files."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dsdtool.commands.common import (
    SEED_HELP,
    Quiet,
    build,
    choice,
    opt,
    option,
    paths_or_none,
    quiet,
    split_items,
)
from dsdtool.core.config import parse_split_ref, parse_split_refs
from dsdtool.metrics.ood import CONVENTIONS
from dsdtool.report.openood import GROUPS_HELP, parse_groups
from dsdtool.report.plots import ReportPlotsConfig, write_plots
from dsdtool.report.tables import ReportTablesConfig, parse_variants, write_tables

app = typer.Typer(help="Tables and plots from scores and metrics.", no_args_is_help=True)

Convention = choice("Convention", CONVENTIONS)
ID_HELP = "ID split as DATASET:SPLIT."
OOD_HELP = "OOD split(s) as DATASET:SPLIT; repeat or comma-separate."
LAYER_HELP = "I2I layer i of the per-method table (X_i)."
AGGREGATE_HELP = "I2I aggregate: variants X{i}-AGG (mean, median, p95)."
CONVENTION_HELP = "Metric definitions (docs/metrics.md)."
VARIANT_HELP = "DETECTOR=VARIANT shown in the per-method table; repeatable."


def _refs(ood: list[str] | None):
    return None if ood is None else parse_split_refs(ood, "--ood")


def _run_refs(run_ood: list[str] | None):
    """One tuple of split references per --run-ood (each a comma list: one run's splits)."""
    return None if run_ood is None else tuple(parse_split_refs([r], "--run-ood") for r in run_ood)


def _variants(variant: list[str] | None):
    return None if variant is None else parse_variants(split_items(variant))


@app.command("tables")
def tables(
    scores: Annotated[Path | None, opt(ReportTablesConfig, "scores", "--scores", help="A scores.csv file.")] = None,
    runs: Annotated[list[str] | None, opt(ReportTablesConfig, "runs", "--runs", help="Scores files of runs with different seeds: mean ± std, and the run interval (where another run is expected to print); repeat or comma-separate.")] = None,
    id_: Annotated[str | None, opt(ReportTablesConfig, "id_ref", "--id", help=ID_HELP)] = None,
    ood: Annotated[list[str] | None, opt(ReportTablesConfig, "ood_refs", "--ood", help=OOD_HELP)] = None,
    run_ood: Annotated[list[str] | None, opt(ReportTablesConfig, "run_ood", "--run-ood", help="With --runs on worlds of their own: one run's OOD splits as a comma list in --ood's order (each family at the grade that run's calibration chose); once per --runs file, in its order. Rows pool family by family and name every run's split.")] = None,
    out: Annotated[Path | None, opt(ReportTablesConfig, "out", "--out", help="Tables folder.")] = None,
    layer: Annotated[int | None, opt(ReportTablesConfig, "layer", "--layer", help=LAYER_HELP)] = None,
    aggregate: Annotated[str | None, opt(ReportTablesConfig, "aggregate", "--aggregate", help=AGGREGATE_HELP)] = None,
    convention: Annotated[Convention | None, opt(ReportTablesConfig, "convention", "--convention", help=CONVENTION_HELP)] = None,
    variant: Annotated[list[str] | None, opt(ReportTablesConfig, "variants", "--variant", help=VARIANT_HELP)] = None,
    bootstrap: Annotated[int | None, opt(ReportTablesConfig, "bootstrap", "--bootstrap", help="Bootstrap resamples for percentile CIs, per run with --runs (0 = none).")] = None,
    ci: Annotated[float | None, opt(ReportTablesConfig, "ci", "--ci", help="Coverage of the bootstrap interval.")] = None,
    seed: Annotated[int | None, opt(ReportTablesConfig, "seed", "--seed", help=SEED_HELP)] = None,
    depth: Annotated[list[str] | None, opt(ReportTablesConfig, "depth", "--depth", help="Depth-metric CSV(s) (eval depth); repeat or comma-separate.")] = None,
    stereo: Annotated[list[str] | None, opt(ReportTablesConfig, "stereo", "--stereo", help="Stereo-metric CSV(s) (eval stereo).")] = None,
    scale: Annotated[list[str] | None, opt(ReportTablesConfig, "scale", "--scale", help="Scale-recovery metric CSV(s) (uav eval).")] = None,
    uncertainty: Annotated[list[str] | None, opt(ReportTablesConfig, "uncertainty", "--uncertainty", help="Pixel-level CSV(s) (eval uncertainty): AUSE / AURG per detector map and split.")] = None,
    risk: Annotated[bool | None, opt(ReportTablesConfig, "risk", "--risk", help="Risk tables risk__<ID>__<OOD>.csv: AURC, AUGRC and Spearman of each detector's score against the per-image Abs Rel of the --depth CSVs, ID and OOD images pooled.")] = None,
    groups: Annotated[list[str] | None, opt(ReportTablesConfig, "groups", "--groups", help=f"OpenOOD groups of the --ood splits, {GROUPS_HELP} (every --ood split in one group): openood.csv, each split then the group mean.")] = None,
    leaderboard: Annotated[Path | None, opt(ReportTablesConfig, "leaderboard", "--leaderboard", help="Write FILE.csv: one line per (network, detector) in OpenOOD's result-CSV shape (needs --groups).")] = None,
    quiet_: Quiet = False,
):
    """Per-layer (Table S1) and per-method (Table S2) tables, plus depth, stereo, scale and pixel level;
    with --risk the risk-coverage tables, with --groups the OpenOOD layout (and --leaderboard)."""
    cfg = build(ReportTablesConfig, out=out, scores=scores, runs=paths_or_none(runs), id_ref=parse_split_ref(id_, "--id"),
                ood_refs=_refs(ood), run_ood=_run_refs(run_ood), layer=layer, aggregate=aggregate, convention=convention,
                variants=_variants(variant), bootstrap=bootstrap, ci=ci, seed=seed, depth=paths_or_none(depth),
                stereo=paths_or_none(stereo), scale=paths_or_none(scale), uncertainty=paths_or_none(uncertainty),
                risk=risk, groups=None if groups is None else parse_groups(groups), leaderboard=leaderboard)
    written = write_tables(cfg, quiet=quiet(quiet_))
    typer.echo(written["tables.md"].read_text())
    typer.echo(f"wrote {len(written)} files to {cfg.out} (CSV values in %, see docs/report.md)")


@app.command("plots")
def plots(
    scores: Annotated[Path, option("--scores", help="A scores.csv file.")],
    id_: Annotated[str | None, opt(ReportPlotsConfig, "id_ref", "--id", help=ID_HELP)] = None,
    ood: Annotated[list[str] | None, opt(ReportPlotsConfig, "ood_refs", "--ood", help=OOD_HELP)] = None,
    out: Annotated[Path | None, opt(ReportPlotsConfig, "out", "--out", help="Plots folder.")] = None,
    layer: Annotated[int | None, opt(ReportPlotsConfig, "layer", "--layer", help=LAYER_HELP)] = None,
    aggregate: Annotated[str | None, opt(ReportPlotsConfig, "aggregate", "--aggregate", help=AGGREGATE_HELP)] = None,
    convention: Annotated[Convention | None, opt(ReportPlotsConfig, "convention", "--convention", help=CONVENTION_HELP)] = None,
    variant: Annotated[list[str] | None, opt(ReportPlotsConfig, "variants", "--variant", help=VARIANT_HELP)] = None,
    examples: Annotated[Path | None, opt(ReportPlotsConfig, "examples", "--examples", help="Maps folder written by `dsdtool score --maps`.")] = None,
    n_examples: Annotated[int | None, opt(ReportPlotsConfig, "n_examples", "--n-examples", help="Samples per split in the example strip.")] = None,
    dpi: Annotated[int | None, opt(ReportPlotsConfig, "dpi", "--dpi", help="PNG resolution.")] = None,
    uncertainty: Annotated[list[str] | None, opt(ReportPlotsConfig, "uncertainty", "--uncertainty", help="Pixel-level CSV(s) (eval uncertainty): sparsification curves per detector map.")] = None,
    bootstrap: Annotated[int | None, opt(ReportPlotsConfig, "bootstrap", "--bootstrap", help="Bootstrap resamples of the severity plots' interval bands (0 = none).")] = None,
    ci: Annotated[float | None, opt(ReportPlotsConfig, "ci", "--ci", help="Coverage of the interval bands.")] = None,
    seed: Annotated[int | None, opt(ReportPlotsConfig, "seed", "--seed", help=SEED_HELP)] = None,
    quiet_: Quiet = False,
):
    """ROC curves, score histograms, severity curves, example-map strips and sparsification curves."""
    cfg = build(ReportPlotsConfig, out=out, scores=scores, id_ref=parse_split_ref(id_, "--id"), ood_refs=_refs(ood),
                layer=layer, aggregate=aggregate, convention=convention, variants=_variants(variant),
                examples=examples, n_examples=n_examples, dpi=dpi, uncertainty=paths_or_none(uncertainty),
                bootstrap=bootstrap, ci=ci, seed=seed)
    written = write_plots(cfg, quiet=quiet(quiet_))
    n_png = sum(p.suffix == ".png" for p in written)
    typer.echo(f"wrote {n_png} figures ({len(written)} files) to {cfg.out}")
