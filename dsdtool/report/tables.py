"""Report tables: per-layer (Table S1) and per-method (Table S2) OOD tables, metric-CSV tables.

The column names and their order are :mod:`dsdtool.report.columns`, their Markdown
:mod:`dsdtool.report.markdown`. The table functions return fractions (as the metrics API
does); the files written by :func:`write_tables` hold percentages for the OOD and fraction
columns, as the paper prints them (docs/report.md).

Rows of the per-layer table are the I2I variants ``X{i}-{aggregate}`` (i = 0..4) of detector
``i2i``; rows of the per-method table are ``ts, lr, ssd, vae, i2i`` (the Table S2 order), then
any other detector found in the scores, alphabetically.
"""

from __future__ import annotations

import dataclasses
import logging
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dsdtool.core.config import write_config
from dsdtool.core.errors import ConfigError, ScoresError
from dsdtool.core.outputs import atomic_write_text
from dsdtool.core.progress import track
from dsdtool.evaluation.ood import ood_table
from dsdtool.report.bootstrap import bootstrap_ood_metrics
from dsdtool.report.columns import (
    KIND_METRICS,
    METRIC_KEY,
    OOD_COLUMNS,
    ci_columns,
    metric_format,
    to_percent,
)
from dsdtool.report.markdown import metric_markdown, ood_markdown
from dsdtool.report.rows import (  # noqa: F401 - the row rules; their names stay importable from here
    DEFAULT_VARIANTS,
    I2I,
    RowSpec,
    check_both_classes,
    i2i_variant,
    layer_rows,
    method_rows,
    pair_counts,
    pair_name,
    ref_text,
    slug,
)
from dsdtool.report.runs import runs_table
from dsdtool.report.staging import StagedFolder
from dsdtool.scoring.scores_file import read_scores

if TYPE_CHECKING:
    import pandas as pd


def check_report_common(cfg, command: str) -> None:
    """Option checks shared by the report configs (ConfigError naming the option)."""
    from dsdtool.metrics.ood import CONVENTIONS

    if not 0 <= cfg.layer <= 4:
        raise ConfigError(f"--layer: expected 0..4 (the I2I input X0..X4), got {cfg.layer}")
    if not cfg.aggregate or "-" in cfg.aggregate:
        raise ConfigError(f"--aggregate: expected a name such as mean (the variant suffix of X3-mean), got {cfg.aggregate!r}")
    if cfg.convention not in CONVENTIONS:
        raise ConfigError(f"--convention: {cfg.convention!r} is not one of {', '.join(CONVENTIONS)}")
    seen = set()
    for det, var in cfg.variants:
        if not det or not var or det in seen:
            raise ConfigError(f"--variant: expected DETECTOR=VARIANT once per detector (e.g. ssd=X4), got {det}={var}")
        seen.add(det)
    if (cfg.scores is not None or getattr(cfg, "runs", ())) and (cfg.id_ref is None or not cfg.ood_refs):
        raise ConfigError(f"`dsdtool {command}`: --id DATASET:SPLIT and at least one --ood DATASET:SPLIT are needed with scores")


def parse_variants(items) -> tuple[tuple[str, str], ...]:
    """``DETECTOR=VARIANT`` items (e.g. ``ssd=pooled``) -> ((detector, variant), ...)."""
    out = []
    for item in items or ():
        det, sep, var = item.partition("=")
        if not sep or not det.strip() or not var.strip():
            raise ConfigError(f"--variant: expected DETECTOR=VARIANT (e.g. ssd=pooled), got {item!r}")
        out.append((det.strip(), var.strip()))
    return tuple(out)
def check_field_options(cfg) -> None:
    """--risk / --groups / --leaderboard: what each needs (ConfigError naming the option and the fix)."""
    if (cfg.risk or cfg.groups) and cfg.scores is None and not cfg.runs:
        raise ConfigError("--risk / --groups: tables of detector scores; give --scores (or --runs) too")
    if cfg.risk and not cfg.depth:
        raise ConfigError("--risk: needs each image's Abs Rel; give --depth with the `dsdtool eval depth --out` CSV "
                          "(one row per image) of the ID split and of every --ood split")
    if cfg.leaderboard is not None and not cfg.groups:
        raise ConfigError("--leaderboard: its Near/Far/Covariate columns need --groups near=...,far=...,covariate=...")
    if cfg.leaderboard is not None and Path(cfg.leaderboard).suffix != ".csv":
        raise ConfigError(f"--leaderboard {cfg.leaderboard}: expected a FILE.csv path")
    if cfg.groups:
        from dsdtool.report.openood import resolve_groups

        resolve_groups(cfg.groups, cfg.ood_refs)


# Bootstrap resamples of the interval every OOD table cell carries by default (seeded by --seed):
# its cost per scores file is in docs/report.md. 0 turns intervals off.
DEFAULT_BOOTSTRAP = 1000


@dataclass(frozen=True)
class ReportTablesConfig:
    """`dsdtool report tables`: per-layer / per-method OOD tables and metric-CSV tables."""

    out: Path = Path("tables")
    scores: Path | None = None
    runs: tuple[Path, ...] = ()
    id_ref: tuple[str, str] | None = None
    ood_refs: tuple[tuple[str, str], ...] = ()
    # With runs on worlds of their own: each run's OOD splits, in ood_refs' order (a shift family
    # at the grade its world's calibration chose); () = ood_refs in every run.
    run_ood: tuple[tuple[tuple[str, str], ...], ...] = ()
    layer: int = 3
    aggregate: str = "mean"
    convention: str = "dsdtool"
    variants: tuple[tuple[str, str], ...] = ()
    bootstrap: int | None = None  # None: DEFAULT_BOOTSTRAP (per run with --runs)
    ci: float = 0.95
    seed: int = 0
    depth: tuple[Path, ...] = ()
    stereo: tuple[Path, ...] = ()
    scale: tuple[Path, ...] = ()
    uncertainty: tuple[Path, ...] = ()  # `eval uncertainty` CSVs: the pixel-level table
    risk: bool = False  # risk__*.csv: AURC, AUGRC, Spearman of each score against the per-image Abs Rel (--depth)
    groups: tuple[tuple[str, tuple[str, ...]], ...] = ()  # OpenOOD groups of the --ood splits: openood.csv
    leaderboard: Path | None = None  # one line per (network, detector), OpenOOD's result-CSV shape (needs groups)

    def __post_init__(self):
        check_report_common(self, "report tables")
        if self.bootstrap is None:  # resolved here, so config.json records what was used
            object.__setattr__(self, "bootstrap", DEFAULT_BOOTSTRAP)
        if self.scores is not None and self.runs:
            raise ConfigError("--scores and --runs: give one scores file, or several with --runs, not both")
        if len(self.runs) == 1:
            raise ConfigError("--runs: mean ± std needs at least two scores files; use --scores for one")
        if len(set(self.runs)) != len(self.runs):
            raise ConfigError("--runs: the same file is listed twice; each run must be its own scores file")
        if self.run_ood and len(self.run_ood) != len(self.runs):
            raise ConfigError(f"--run-ood: given {len(self.run_ood)} times for {len(self.runs)} --runs files; "
                              "give each run's OOD splits once, in the order of --runs")
        for refs in self.run_ood:
            if len(refs) != len(self.ood_refs):
                raise ConfigError(f"--run-ood {','.join(map(ref_text, refs))}: {len(refs)} splits where --ood has "
                                  f"{len(self.ood_refs)}; name each run's split of every --ood family, in --ood's order")
        if self.bootstrap < 0:
            raise ConfigError(f"--bootstrap: expected a number of resamples >= 0, got {self.bootstrap}")
        if not 0.0 < self.ci < 1.0:
            raise ConfigError(f"--ci: expected a coverage in (0, 1) such as 0.95, got {self.ci}")
        check_field_options(self)
        if self.scores is None and not self.runs and not (self.depth or self.stereo or self.scale or self.uncertainty):
            raise ConfigError("`dsdtool report tables`: nothing to tabulate; give --scores (or --runs) and/or "
                              "--depth, --stereo, --scale, --uncertainty CSVs")



log = logging.getLogger(__name__)



# --- OOD tables ------------------------------------------------------------------------------


def _cell_seed(seed: int, id_ref, ood_ref, spec: RowSpec) -> int:
    # Seeded per cell by name, so adding a detector never changes another cell's interval.
    tag = zlib.crc32(f"{ref_text(id_ref)}|{ref_text(ood_ref)}|{spec.detector}|{spec.variant}".encode())
    return int(np.random.SeedSequence([int(seed), tag]).generate_state(1)[0])


def _ood_rows_table(id_ref, ood_ref, rows: list[RowSpec], id_rows, ood_rows, counts, *,
                    convention: str, bootstrap: int, ci: float, seed: int, source,
                    replicates: dict | None = None) -> pd.DataFrame:
    """The table of ``rows`` for one pair: ROW_COLUMNS, OOD_COLUMNS (fractions), spreads.

    ``replicates``, when given, receives each row's (n_boot, 5) bootstrap metrics by (detector, variant),
    for the run interval of several runs (:func:`runs_table`).
    """
    import pandas as pd

    check_both_classes(rows, counts, id_ref, ood_ref, source)
    wanted = pd.MultiIndex.from_tuples([(r.detector, r.variant) for r in rows])
    sub = pd.concat([id_rows, ood_rows], ignore_index=True)
    sub = sub[pd.MultiIndex.from_frame(sub[["detector", "variant"]]).isin(wanted)]
    point = ood_table(sub, id_ref, [ood_ref], convention=convention, source=source)
    point = point.set_index(["detector", "variant"])
    out = []
    for r in rows:
        p = point.loc[(r.detector, r.variant)]
        rec = {"id": ref_text(id_ref), "ood": ref_text(ood_ref), "row": r.label,
               "detector": r.detector, "variant": r.variant,
               "n_id": int(p["n_id"]), "n_ood": int(p["n_ood"])}
        rec.update({c: float(p[METRIC_KEY[c]]) for c in OOD_COLUMNS})
        if bootstrap:
            sel_id = id_rows[(id_rows["detector"] == r.detector) & (id_rows["variant"] == r.variant)]
            sel_ood = ood_rows[(ood_rows["detector"] == r.detector) & (ood_rows["variant"] == r.variant)]
            boot = bootstrap_ood_metrics(sel_id["score"].to_numpy(), sel_ood["score"].to_numpy(),
                                         n_boot=bootstrap, seed=_cell_seed(seed, id_ref, ood_ref, r),
                                         convention=convention)
            if replicates is not None:
                replicates[(r.detector, r.variant)] = boot
            lo, hi = np.percentile(boot, [50 * (1 - ci), 50 * (1 + ci)], axis=0)
            for j, c in enumerate(OOD_COLUMNS):
                rec[ci_columns(c)[0]], rec[ci_columns(c)[1]] = float(lo[j]), float(hi[j])
        out.append(rec)
    table = pd.DataFrame(out)
    if bootstrap:
        table["n_boot"] = int(bootstrap)
        table["ci"] = float(ci)
    table["convention"] = convention
    return table


def layer_table(df: pd.DataFrame, id_ref, ood_ref, *, aggregate: str = "mean",
                convention: str = "dsdtool", bootstrap: int = 0, ci: float = 0.95, seed: int = 0,
                source=None, replicates: dict | None = None) -> pd.DataFrame | None:
    """Table S1 for one (ID, OOD) pair: rows X0..X4 of detector i2i; None if no i2i scores.

    Args:
        df: scores rows (``read_scores``); id_ref / ood_ref: (dataset, split).
        bootstrap: resamples for percentile intervals (0 = none), at coverage ``ci``.
        replicates: if given, filled with each row's bootstrap metrics (see ``_ood_rows_table``).

    Returns:
        ROW_COLUMNS + OOD_COLUMNS as fractions (+ ``*_lo``/``*_hi``, ``n_boot``, ``ci``), convention.
    """
    id_rows, ood_rows, counts = pair_counts(df, id_ref, ood_ref, source)
    pair = f"{ref_text(id_ref)} vs {ref_text(ood_ref)}"
    rows = layer_rows(counts, aggregate, pair=pair, source=source)
    if not rows:
        return None
    return _ood_rows_table(id_ref, ood_ref, rows, id_rows, ood_rows, counts, convention=convention,
                           bootstrap=bootstrap, ci=ci, seed=seed, source=source, replicates=replicates)


def method_table(df: pd.DataFrame, id_ref, ood_ref, *, layer: int = 3, aggregate: str = "mean",
                 variants: dict[str, str] | None = None, convention: str = "dsdtool",
                 bootstrap: int = 0, ci: float = 0.95, seed: int = 0, source=None,
                 replicates: dict | None = None) -> pd.DataFrame:
    """Table S2 for one (ID, OOD) pair: ts, lr, ssd, vae, i2i at ``layer``, then other detectors.

    Returns the same columns as :func:`layer_table` (fractions).
    """
    id_rows, ood_rows, counts = pair_counts(df, id_ref, ood_ref, source)
    pair = f"{ref_text(id_ref)} vs {ref_text(ood_ref)}"
    rows = method_rows(counts, layer, aggregate, variants, pair=pair, source=source)
    return _ood_rows_table(id_ref, ood_ref, rows, id_rows, ood_rows, counts, convention=convention,
                           bootstrap=bootstrap, ci=ci, seed=seed, source=source, replicates=replicates)


# --- metric CSV tables (depth, stereo, scale) --------------------------------------------------

KIND_SOURCES = {
    "depth": "`dsdtool eval depth --out` (depth_metrics.csv)",
    "stereo": "`dsdtool eval stereo --out` (stereo_metrics.csv)",
    "scale": "`dsdtool uav eval --out` (metrics.csv, timing.csv)",
}


def summary_rows(df: pd.DataFrame) -> pd.DataFrame:
    """The summary rows of a metrics CSV that also lists every image.

    stereo_metrics.csv: rows whose ``row`` is not ``image`` (per_image_mean, pooled);
    depth_metrics.csv: the rows whose ``key`` is ``mean``. Other files are kept whole.
    """
    if "row" in df.columns:
        per_image = df["row"].astype(str) == "image"
        if per_image.any() and not per_image.all():
            return df[~per_image].reset_index(drop=True)
    if "key" in df.columns:
        mean = df["key"].astype(str) == "mean"
        if mean.any() and not mean.all():
            return df[mean].reset_index(drop=True)
    return df


def _read_metric_csv(path: Path, kind: str) -> pd.DataFrame:
    import pandas as pd

    path = Path(path)
    expected = ", ".join(KIND_METRICS[kind])
    if not path.is_file():
        raise ScoresError(f"{path}: {kind} metrics CSV not found; write it with {KIND_SOURCES[kind]}")
    try:
        df = pd.read_csv(path)
    except (pd.errors.ParserError, UnicodeDecodeError, pd.errors.EmptyDataError) as exc:
        raise ScoresError(f"{path}: not a readable CSV ({exc}); expected a header row with {expected}") from None
    if df.empty:
        raise ScoresError(f"{path}: has a header but no rows; expected one row per evaluated setting")
    if any(str(c).startswith("Unnamed:") for c in df.columns):
        raise ScoresError(f"{path}: a header cell is empty; every column needs a name (metrics {expected})")
    if df.columns.duplicated().any():
        raise ScoresError(f"{path}: column names repeat ({', '.join(map(str, df.columns))}); each must be unique")
    metrics = [c for c in df.columns if metric_format(c, kind) is not None]
    if not metrics:
        raise ScoresError(
            f"{path}: no {kind} metric column; found {', '.join(map(str, df.columns))}, expected at "
            f"least one of {expected} or a timing column such as mean_ms (as {KIND_SOURCES[kind]} writes; see docs/report.md)"
        )
    for c in metrics:
        vals = pd.to_numeric(df[c], errors="coerce")
        bad = vals.isna() & df[c].notna()
        if bad.any():
            row = int(np.flatnonzero(bad.to_numpy())[0])
            raise ScoresError(
                f"{path}: line {row + 2}: column {c} holds {df[c].iloc[row]!r}, expected a number "
                "(an empty cell is allowed for a missing value)"
            )
        df[c] = vals.astype(float)
    out = summary_rows(df)
    if len(out) > 200:
        log.warning("%s: %d rows in the %s table; a per-image or per-frame file? the summary CSV reads better",
                    path, len(out), kind)
    return out


def metric_csv_table(paths, kind: str) -> pd.DataFrame:
    """The rows of one or more metric CSVs of ``kind`` (depth, stereo, scale), values as in the files.

    With several files a leading ``source`` column (the file name) tells their rows apart.
    Fractions stay fractions here; :func:`write_tables` shows them as %.
    """
    import pandas as pd

    if kind not in KIND_METRICS:
        raise ValueError(f"unknown metric table kind {kind!r}; one of {', '.join(KIND_METRICS)}")
    paths = [Path(p) for p in paths]
    frames = [_read_metric_csv(p, kind) for p in paths]
    if len(frames) == 1:
        return frames[0]
    names = [p.name for p in paths]
    if len(set(names)) < len(names):
        names = [str(p) for p in paths]
    for f, n in zip(frames, names, strict=True):
        f.insert(0, "source", n)
    return pd.concat(frames, ignore_index=True, sort=False)


def metric_tables(paths, kind: str) -> list[tuple[str, pd.DataFrame]]:
    """[(file stem, table)]: files with the same columns share one table, other shapes get their own.

    One shape gives the stem ``kind`` (e.g. ``depth``); several give ``kind__<first file stem>``
    (e.g. ``scale__metrics`` and ``scale__timing`` from uav eval's metrics.csv and timing.csv).
    """
    paths = [Path(p) for p in paths]
    shapes: dict[tuple, list[Path]] = {}
    for p in paths:
        shapes.setdefault(tuple(_read_metric_csv(p, kind).columns), []).append(p)
    if len(shapes) == 1:
        return [(kind, metric_csv_table(paths, kind))]
    out, stems = [], set()
    for group in shapes.values():
        stem = f"{kind}__{slug(group[0].stem)}"
        while stem in stems:
            stem += "_"
        stems.add(stem)
        out.append((stem, metric_csv_table(group, kind)))
    return out


# --- the command ------------------------------------------------------------------------------


def _ood_tables(cfg: ReportTablesConfig, quiet: bool) -> list[tuple[str, pd.DataFrame | None, pd.DataFrame]]:
    """[(pair name, layer table or None, method table)] per OOD split, fractions."""
    sources = [cfg.scores] if cfg.scores is not None else list(cfg.runs)
    run_ood = cfg.run_ood or (cfg.ood_refs,) * len(sources)
    # a family at each world's grade: its rows say every run's split (test_fog_s0.32 / test_fog_s0.26)
    labels = [" / ".join(dict.fromkeys(ref_text(refs[j]) for refs in run_ood)) for j in range(len(cfg.ood_refs))]
    variants = dict(cfg.variants)
    per_run, reps = [], []
    for src, ood_refs in zip(sources, run_ood, strict=True):
        df = read_scores(src)
        pairs, run_reps = [], []
        for ood_ref in track(ood_refs, description=f"tables {Path(src).name}", quiet=quiet):
            kw = dict(convention=cfg.convention, bootstrap=cfg.bootstrap, ci=cfg.ci, seed=cfg.seed, source=src)
            lrep, mrep = {}, {}
            lt = layer_table(df, cfg.id_ref, ood_ref, aggregate=cfg.aggregate, replicates=lrep, **kw)
            mt = method_table(df, cfg.id_ref, ood_ref, layer=cfg.layer, aggregate=cfg.aggregate,
                              variants=variants, replicates=mrep, **kw)
            j = len(pairs)
            if cfg.run_ood:
                lt, mt = (None if lt is None else lt.assign(ood=labels[j])), mt.assign(ood=labels[j])
            pairs.append((pair_name(cfg.id_ref, cfg.ood_refs[j]), lt, mt))
            run_reps.append((lrep, mrep))
        per_run.append(pairs)
        reps.append(run_reps)
    if len(per_run) == 1:
        return per_run[0]
    out = []
    for j, (name, lt, _) in enumerate(per_run[0]):
        lts = [run[j][1] for run in per_run]
        if any((t is None) != (lt is None) for t in lts):
            bad = sources[[t is None for t in lts].index(lt is not None)]
            raise ScoresError(f"{bad}: i2i scores are missing in this run but present in another; "
                              "every run must score the same detectors")
        lrep = [r[j][0] for r in reps] if cfg.bootstrap else None
        mrep = [r[j][1] for r in reps] if cfg.bootstrap else None
        out.append((name, None if lt is None else runs_table(lts, sources, lrep, cfg.ci),
                    runs_table([run[j][2] for run in per_run], sources, mrep, cfg.ci)))
    return out


def write_tables(cfg: ReportTablesConfig, *, quiet: bool = False) -> dict[str, Path]:
    """Run ``report tables``: compute every table, then write CSV + Markdown into ``cfg.out``.

    Everything is computed before anything is written, and files are staged beside ``cfg.out``
    and moved in one by one, so a bad input leaves ``cfg.out`` untouched.

    Returns:
        {file name: path} of the written files (config.json included).
    """
    sections: list[tuple[str, str, pd.DataFrame, str]] = []  # (file stem, md, csv frame, kind)
    if cfg.scores is not None or cfg.runs:
        if len({pair_name(cfg.id_ref, o) for o in cfg.ood_refs}) < len(cfg.ood_refs):
            raise ScoresError("--ood: the same OOD split is listed twice; list each once")
        if cfg.bootstrap:
            # Check every input with the fast point estimates first, so a bad input fails with
            # its one-line error before a progress bar has started; only resampling shows a bar.
            _ood_tables(dataclasses.replace(cfg, bootstrap=0), True)
        from dsdtool.report.criteria import criteria_of, with_criterion_column

        crits = criteria_of([cfg.scores] if cfg.scores is not None else cfg.runs)
        for name, lt, mt in _ood_tables(cfg, quiet or not cfg.bootstrap):
            id_txt, ood_txt = mt["id"].iloc[0], mt["ood"].iloc[0]
            if lt is not None:
                md = ood_markdown(lt, label_header="layer", show_variant=False, criteria=crits,
                                  title=f"Per layer (i2i, {cfg.aggregate}): ID {id_txt} · OOD {ood_txt}")
                sections.append((f"ood_layers__{name}", md, with_criterion_column(lt, crits), "ood"))
            else:
                log.info("no i2i scores for %s vs %s: per-layer table skipped", id_txt, ood_txt)
            md = ood_markdown(mt, label_header="method", show_variant=True, criteria=crits,
                              title=f"Per method (i2i at X{cfg.layer}): ID {id_txt} · OOD {ood_txt}")
            sections.append((f"ood_methods__{name}", md, with_criterion_column(mt, crits), "ood"))
    for kind, paths in (("depth", cfg.depth), ("stereo", cfg.stereo), ("scale", cfg.scale)):
        for stem, t in metric_tables(paths, kind) if paths else ():
            title = f"{kind.capitalize()} metrics" + (f" ({stem.split('__', 1)[1]})" if "__" in stem else "")
            sections.append((stem, metric_markdown(t, kind, title=title), t, kind))
    board = None
    if cfg.risk or cfg.groups:
        from dsdtool.report.sections import field_sections

        extra, board = field_sections(cfg)
        sections += extra
    if cfg.uncertainty:
        from dsdtool.report.pixel import pixel_markdown, read_uncertainty

        pixel = read_uncertainty(cfg.uncertainty)
        sections.append(("pixel_level", pixel_markdown(pixel), pixel, "pixel"))

    with StagedFolder(cfg.out) as staged:
        for stem, md, frame, kind in sections:
            (frame if kind == "final" else to_percent(frame, kind)).to_csv(staged.path(f"{stem}.csv"), index=False, float_format="%.6g" if kind == "pixel" else "%.4f")
            staged.path(f"{stem}.md").write_text(md)
        doc = "# dsdtool report tables\n\n" + "\n".join(md for _, md, _, _ in sections)
        staged.path("tables.md").write_text(doc)
        write_config(cfg, staged.tmp)
        staged.path("config.json")
        written = staged.commit()
    if board is not None:  # a file of its own, anywhere: written once every table is in place
        atomic_write_text(Path(cfg.leaderboard), board)
        written[Path(cfg.leaderboard).name] = Path(cfg.leaderboard)
    return written
