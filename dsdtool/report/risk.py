"""The risk table (``report tables --risk``): does each detector's score flag the images whose depth is wrong?

Per OOD split, one row per detector (the rows and variants of the per-method table, Table S2):
over the ID split's and that split's images pooled, the image-level risk-coverage of the score
with each image's Abs Rel as the residual (AURC, AUGRC; :mod:`dsdtool.metrics.risk`) and the
Spearman correlation of score and Abs Rel. The per-image Abs Rel comes from the ``--depth`` CSVs
(``dsdtool eval depth --out``: one row per image, then a ``mean`` row), joined to the scores by
(dataset, split, key). With ``--runs``: mean ± sample std over the runs. docs/report.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dsdtool.core.errors import ScoresError
from dsdtool.metrics.risk import risk_metrics
from dsdtool.report.markdown import best_marks, markdown_grid, wrap_mark
from dsdtool.report.rows import check_both_classes, method_rows, pair_counts, ref_text

if TYPE_CHECKING:
    import pandas as pd

RISK_COLUMNS = ("AURC", "AUGRC", "spearman_abs_rel")
RISK_LOWER_BETTER = frozenset({"AURC", "AUGRC"})
RISK_UNIT = "abs_rel (AURC, AUGRC, abs_rel_mean); correlation in [-1, 1] (spearman_abs_rel)"
DEPTH_FIX = "write it with `dsdtool eval depth --cache CACHE --out FILE.csv` (one row per image) and pass it with --depth"


def per_image_abs_rel(paths) -> pd.DataFrame:
    """(dataset, split, key, abs_rel, file) of every per-image row of the ``eval depth`` CSVs ``paths``.

    Raises ScoresError naming the file: not found, not such a CSV, no per-image row, or one
    image listed twice with different values (depth files of two worlds or two networks).
    """
    import pandas as pd

    frames = []
    for p in map(Path, paths):
        if not p.is_file():
            raise ScoresError(f"{p}: depth CSV not found; {DEPTH_FIX}")
        try:
            df = pd.read_csv(p, dtype={"dataset": str, "split": str, "key": str}, keep_default_na=False)
        except (ValueError, UnicodeDecodeError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
            raise ScoresError(f"{p}: not a readable depth CSV ({' '.join(str(exc).split())}); {DEPTH_FIX}") from None
        missing = [c for c in ("dataset", "split", "key", "abs_rel") if c not in df.columns]
        if missing:
            raise ScoresError(f"{p}: no column {', '.join(missing)}; --risk reads the per-image rows of `eval depth` "
                              f"(dataset, split, key, abs_rel); {DEPTH_FIX}")
        rows = df[df["key"] != "mean"]
        if rows.empty:
            raise ScoresError(f"{p}: holds no per-image row (only the mean); {DEPTH_FIX}")
        vals = pd.to_numeric(rows["abs_rel"], errors="coerce")
        if vals.isna().any():
            raise ScoresError(f"{p}: column abs_rel holds {rows['abs_rel'][vals.isna()].iloc[0]!r}, expected a number")
        frames.append(pd.DataFrame({"dataset": rows["dataset"], "split": rows["split"], "key": rows["key"],
                                    "abs_rel": vals.astype(float), "file": str(p)}))
    out = pd.concat(frames, ignore_index=True).drop_duplicates(["dataset", "split", "key", "abs_rel"])
    dup = out.duplicated(["dataset", "split", "key"], keep=False)
    if dup.any():
        a, b = out[dup].iloc[0], out[dup].iloc[1]
        raise ScoresError(f"{b['file']}: image {a['dataset']}:{a['split']} {a['key']!r} has another abs_rel in "
                          f"{a['file']}; give the depth CSVs of the network and world that made the scores only")
    return out


def _lookup(depth: pd.DataFrame, ref) -> dict[str, float]:
    """{key: abs_rel} of one split's images in ``depth``."""
    sub = depth[(depth["dataset"] == ref[0]) & (depth["split"] == ref[1])]
    return dict(zip(sub["key"], sub["abs_rel"], strict=True))


def _residuals(keys, lookup: dict[str, float], depth: pd.DataFrame, ref, source) -> np.ndarray:
    """The Abs Rel of each image ``keys`` of one split (in that order); ScoresError for images without one."""
    vals = np.array([lookup.get(k, np.nan) for k in keys], dtype=float)
    if np.isnan(vals).any():
        key = np.asarray(keys)[np.isnan(vals)][0]
        files = sorted(set(depth["file"]))
        have = f"the depth CSVs given ({', '.join(files)}) have {len(lookup)} images of it" if lookup else \
            f"no depth CSV given holds {ref[0]}:{ref[1]} ({', '.join(files)})"
        raise ScoresError(f"{source or 'scores'}: {int(np.isnan(vals).sum())} image(s) of {ref[0]}:{ref[1]} have no "
                          f"per-image Abs Rel (first {key!r}); {have}; {DEPTH_FIX}")
    return vals


def risk_table(df: pd.DataFrame, id_ref, ood_ref, depth: pd.DataFrame, *, layer: int = 3, aggregate: str = "mean",
               variants: dict[str, str] | None = None, source=None) -> pd.DataFrame:
    """One (ID, OOD) pair's risk table: the per-method rows, AURC / AUGRC / spearman_abs_rel (fractions).

    ``depth``: :func:`per_image_abs_rel`. Columns: id, ood, row, detector, variant, n_id, n_ood,
    AURC, AUGRC, spearman_abs_rel, abs_rel_mean (the pooled images' mean Abs Rel: the AURC of a
    constant score).
    """
    import pandas as pd

    id_rows, ood_rows, counts = pair_counts(df, id_ref, ood_ref, source)
    pair = f"{ref_text(id_ref)} vs {ref_text(ood_ref)}"
    rows = method_rows(counts, layer, aggregate, variants, pair=pair, source=source)
    check_both_classes(rows, counts, id_ref, ood_ref, source)
    out = []
    by_id, by_ood = dict(tuple(id_rows.groupby(["detector", "variant"]))), dict(tuple(ood_rows.groupby(["detector", "variant"])))
    look_id, look_ood = _lookup(depth, id_ref), _lookup(depth, ood_ref)
    for r in rows:
        a, b = by_id[(r.detector, r.variant)], by_ood[(r.detector, r.variant)]
        resid = np.concatenate([_residuals(a["key"].to_numpy(), look_id, depth, id_ref, source),
                                _residuals(b["key"].to_numpy(), look_ood, depth, ood_ref, source)])
        m = risk_metrics(np.concatenate([a["score"].to_numpy(float), b["score"].to_numpy(float)]), resid)
        out.append({"id": ref_text(id_ref), "ood": ref_text(ood_ref), "row": r.label, "detector": r.detector,
                    "variant": r.variant, "n_id": len(a), "n_ood": len(b), "AURC": m["AURC"], "AUGRC": m["AUGRC"],
                    "spearman_abs_rel": m["spearman"], "abs_rel_mean": float(resid.mean())})
    return pd.DataFrame(out)


def risk_runs_table(tables: list[pd.DataFrame], sources: list) -> pd.DataFrame:
    """Mean and sample std (ddof = 1) over runs of the same risk table (``*_std`` columns, ``n_runs``)."""
    import pandas as pd

    key = ["id", "ood", "row", "detector", "variant"]
    ref = set(map(tuple, tables[0][key].to_numpy()))
    for t, src in zip(tables[1:], sources[1:], strict=True):
        got = set(map(tuple, t[key].to_numpy()))
        if got != ref:
            diff = sorted(ref ^ got)[0]
            raise ScoresError(f"{src if diff in ref else sources[0]}: run lacks risk-table row {diff[2]} for "
                              f"{diff[0]} vs {diff[1]} that another run has; every run must score the same detectors")
    cols = [*RISK_COLUMNS, "abs_rel_mean"]
    g = pd.concat(tables, ignore_index=True).groupby(key, sort=False)[cols]
    mean, std = g.mean(), g.std(ddof=1)
    out = tables[0][key + ["n_id", "n_ood"]].copy()
    idx = pd.MultiIndex.from_frame(out[key])
    for c in cols:
        out[c] = mean.loc[idx, c].to_numpy()
    for c in RISK_COLUMNS:
        out[f"{c}_std"] = std.loc[idx, c].to_numpy()
    out["n_runs"] = len(tables)
    return out.reset_index(drop=True)


def with_unit(table: pd.DataFrame) -> pd.DataFrame:
    """The CSV form: the table with its ``unit`` column (values stay in Abs Rel units, not %)."""
    return table.assign(unit=RISK_UNIT)


def risk_markdown(table: pd.DataFrame, *, title: str) -> str:
    """Markdown of one risk table: 4 decimals, best **bold**, second <ins>underlined</ins>."""
    runs = "AURC_std" in table.columns
    headers = ["method", "variant"] + [c + ("↓" if c in RISK_LOWER_BETTER else "↑") for c in RISK_COLUMNS]
    shown = {c: np.round(table[c].to_numpy(dtype=float), 4) for c in RISK_COLUMNS}
    marks = {c: best_marks(shown[c], c in RISK_LOWER_BETTER) for c in RISK_COLUMNS}
    body = []
    for i, r in enumerate(table.itertuples(index=False)):
        cells = [r.row, r.variant]
        for c in RISK_COLUMNS:
            v = shown[c][i]
            text = wrap_mark(f"{v:.4f}", marks[c][i]) if np.isfinite(v) else "–"
            if runs and np.isfinite(v):
                text += f" ± {table[f'{c}_std'].iloc[i]:.4f}"
            cells.append(text)
        body.append(cells)
    grid = markdown_grid(headers, body, ["l", "l"] + ["r"] * len(RISK_COLUMNS))
    mean = float(table["abs_rel_mean"].iloc[0])
    note = (f"Image level, ID and OOD images pooled (n_id = {int(table['n_id'].iloc[0])}, n_ood = "
            f"{int(table['n_ood'].iloc[0])}): residual = each image's Abs Rel, the score rejects its highest "
            f"first. AURC / AUGRC in Abs Rel units (a constant score: AURC = the mean Abs Rel {mean:.4f}, AUGRC "
            "half of it); spearman_abs_rel > 0 when higher scores go with worse depth (docs/metrics.md).")
    if runs:
        note += f" Mean ± sample std over {int(table['n_runs'].iloc[0])} runs."
    return f"### {title}\n\n{grid}\n\n{note}\n"
