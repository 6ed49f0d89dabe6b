"""Markdown of the report tables: best / second-best marks, the pipe grid, cell formats.

Best **bold**, second best <ins>underlined</ins> (ties share a mark). :func:`ood_markdown`
shows an OOD table in %, :func:`metric_markdown` a metric-CSV table; both are what
``report tables`` writes beside each CSV and into ``tables.md``.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from dsdtool.report.columns import (
    LOWER_IS_BETTER,
    OOD_COLUMNS,
    ci_columns,
    metric_format,
    percent,
    std_column,
)

# Best / second best are marked within the groups of these columns (those present).
MARK_GROUP_COLUMNS = ("dataset", "split", "sequence", "stage")
DECIMALS = {"fraction": 2, "error": 4, "time_ms": 1, "time_s": 4}



def best_marks(values: np.ndarray, lower_better: bool) -> list[str | None]:
    """'best' / 'second' per value (ties share a mark); best needs 2 rows, second needs 3."""
    ok = np.isfinite(values)
    out: list[str | None] = [None] * len(values)
    if ok.sum() < 2:
        return out
    distinct = np.unique(values[ok])
    if not lower_better:
        distinct = distinct[::-1]
    for i, v in enumerate(values):
        if ok[i] and v == distinct[0]:
            out[i] = "best"
        elif ok[i] and ok.sum() >= 3 and len(distinct) > 1 and v == distinct[1]:
            out[i] = "second"
    return out


def wrap_mark(text: str, mark: str | None) -> str:
    """``text`` in bold for "best", underlined for "second", else as is."""
    if mark == "best":
        return f"**{text}**"
    if mark == "second":
        return f"<ins>{text}</ins>"
    return text


def _md_escape(text: str) -> str:
    return str(text).replace("|", "\\|")


def markdown_grid(headers: list[str], rows: list[list[str]], align: list[str]) -> str:
    """A pipe table; ``align`` holds 'l' or 'r' per column."""
    rule = ["---:" if a == "r" else "---" for a in align]
    lines = ["| " + " | ".join(map(_md_escape, headers)) + " |", "| " + " | ".join(rule) + " |"]
    lines += ["| " + " | ".join(map(_md_escape, r)) + " |" for r in rows]
    return "\n".join(lines)


def _pct(v: float) -> float:
    return round(percent(v), 2)


def ood_markdown(table: pd.DataFrame, *, title: str, label_header: str, show_variant: bool,
                 criteria: dict | None = None) -> str:
    """Markdown of one pair's OOD table: %, 2 decimals, best **bold**, second <ins>underlined</ins>.

    ``criteria`` (:func:`dsdtool.report.criteria.criteria_of`): rows whose model missed its
    training criterion get ``†`` and a line under the table.
    """
    from dsdtool.report.criteria import UNMET_MARK, unmet_notes, unmet_rows

    unmet = unmet_rows(table, criteria or {})
    arrows = {c: ("↓" if c in LOWER_IS_BETTER else "↑") for c in OOD_COLUMNS}
    headers = [label_header] + (["variant"] if show_variant else []) + [c + arrows[c] for c in OOD_COLUMNS]
    shown = {c: np.array([_pct(v) for v in table[c]]) for c in OOD_COLUMNS}
    marks = {c: best_marks(shown[c], c in LOWER_IS_BETTER) for c in OOD_COLUMNS}
    boot = ci_columns("FPR")[0] in table.columns
    runs = std_column("FPR") in table.columns
    body = []
    for i, r in enumerate(table.itertuples(index=False)):
        cells = [r.row + (f" {UNMET_MARK}" if i in unmet else "")] + ([r.variant] if show_variant else [])
        for c in OOD_COLUMNS:
            text = wrap_mark(f"{shown[c][i]:.2f}", marks[c][i])
            if runs:
                text += f" ± {percent(table[std_column(c)].iloc[i]):.2f}"
            if boot:
                lo, hi = table[ci_columns(c)[0]].iloc[i], table[ci_columns(c)[1]].iloc[i]
                text += f" [{percent(lo):.2f}, {percent(hi):.2f}]"
            cells.append(text)
        body.append(cells)
    grid = markdown_grid(headers, body, ["l"] * (len(headers) - len(OOD_COLUMNS)) + ["r"] * len(OOD_COLUMNS))
    n_id = sorted(set(table["n_id"]))
    n_ood = sorted(set(table["n_ood"]))
    notes = [f"Values in %. FPR = FPR at 95 % TPR, DTERR = detection error (convention "
             f"{table['convention'].iloc[0]}). Best **bold**, second best <ins>underlined</ins> "
             "(↓ lower is better, ↑ higher)."]
    notes.append(f"n_id = {', '.join(map(str, n_id))}; n_ood = {', '.join(map(str, n_ood))}.")
    if runs:
        notes.append(f"Mean ± sample std over {int(table['n_runs'].iloc[0])} runs.")
    if boot and runs:
        notes.append(f"[lo, hi]: {100 * table['ci'].iloc[0]:.0f} % run interval, where another run is "
                     "expected to print: mean ± t * sqrt((1 + 1/n) std² + v), Student's t on the runs' "
                     "spread, v the runs' mean bootstrap variance of their test images "
                     f"({int(table['n_boot'].iloc[0])} resamples each; docs/report.md).")
    elif boot:
        notes.append(f"[lo, hi]: {100 * table['ci'].iloc[0]:.0f} % percentile bootstrap interval, "
                     f"{int(table['n_boot'].iloc[0])} resamples of ID and OOD scores apart.")
    inverted = inverted_note(table, boot, show_variant)
    if inverted:
        notes.append(inverted)
    tail = "".join(f"\n{line}\n" for line in unmet_notes(table, unmet))
    return f"### {title}\n\n{grid}\n\n" + " ".join(notes) + "\n" + tail


def inverted_note(table: pd.DataFrame, boot: bool, show_variant: bool) -> str | None:
    """The line naming rows whose AUROC is below 50 beyond its interval (the score is lower on the
    OOD images than on the ID ones: inverted, not a tie), or below 50 where no interval was
    computed; None when there are none."""
    # AUROC = P(s_ood > s_id) in every convention (docs/metrics.md): below 0.5 is inverted in all
    below = (table[ci_columns("AUROC")[1]] if boot else table["AUROC"]).to_numpy(dtype=float) < 0.5
    if not below.any():
        return None
    names = [r.row + (f" ({r.variant})" if show_variant and r.variant not in r.row else "")
             for r, b in zip(table.itertuples(index=False), below, strict=True) if b]
    where = "with its whole interval below 50" if boot else "below 50 (no interval computed)"
    return (f"AUROC {where}: {', '.join(names)}. Such a score is lower on the OOD images than on the "
            "ID ones: the detector finds the shifted images more typical than the clear ones, an "
            "inverted score rather than chance (for a score in the prediction's units, which falls "
            "when the shift shrinks the predicted depth or disparity as a whole, see "
            "docs/detectors.md, \"The unit trap\").")


def fmt_plain(v) -> str:
    """A non-metric cell: integers as integers, other numbers with 4 significant digits."""
    if v is None:
        return "–"
    if isinstance(v, float | np.floating):
        if not math.isfinite(v):
            return "–"
        return str(int(v)) if float(v).is_integer() and abs(v) < 1e15 else f"{v:.4g}"
    return str(v)


def metric_markdown(table: pd.DataFrame, kind: str, *, title: str) -> str:
    """Markdown of a metric-CSV table: fractions in %, errors with 3 decimals, best marked."""
    fmt = {c: metric_format(c, kind) for c in table.columns}
    known = [c for c in table.columns if fmt[c] is not None]
    groups = [c for c in MARK_GROUP_COLUMNS if c in table.columns]
    marks: dict[str, list[str | None]] = {c: [None] * len(table) for c in known}
    shown: dict[str, np.ndarray] = {}
    decimals = DECIMALS
    for c in known:
        vals = table[c].to_numpy(dtype=float)
        shown[c] = np.round(percent(vals) if fmt[c][0] == "fraction" else vals, decimals[fmt[c][0]])
    # Missing group cells (a column only some files have) form their own group.
    keys = pd.Series(["|".join("" if pd.isna(v) else str(v) for v in row)
                      for row in table[groups].itertuples(index=False, name=None)] if groups else [""] * len(table))
    for g in keys.unique():
        idx = np.flatnonzero((keys == g).to_numpy())
        for c in known:
            for i, m in zip(idx, best_marks(shown[c][idx], fmt[c][1]), strict=True):
                marks[c][i] = m
    headers, align = [], []
    for c in table.columns:
        if c in known:
            k, lower = fmt[c]
            headers.append(f"{c}{' %' if k == 'fraction' else ''}{'↓' if lower else '↑'}")
            align.append("r")
        else:
            headers.append(str(c))
            align.append("r" if pd.api.types.is_numeric_dtype(table[c]) else "l")
    body = []
    for i in range(len(table)):
        cells = []
        for c in table.columns:
            v = table[c].iloc[i]
            if c in known:
                s = shown[c][i]
                text = f"{s:.{decimals[fmt[c][0]]}f}" if np.isfinite(s) else "–"
                cells.append(wrap_mark(text, marks[c][i]))
            elif str(c).endswith("sha256") and isinstance(v, str) and len(v) > 12:
                cells.append(v[:12] + "…")  # a checksum: its head identifies it, the CSV keeps it whole
            else:
                cells.append(fmt_plain(v))
        body.append(cells)
    note = "Fractions (a1..a3, D1, ThresK, density) in %; errors as computed (rmse in m, EPE in px); "
    note += "*_ms in ms, *_s in s. "
    note += "Best **bold**, second best <ins>underlined</ins>"
    note += f" within each {'/'.join(groups)}." if groups else "."
    return f"### {title}\n\n{markdown_grid(headers, body, align)}\n\n{note}\n"


__all__ = ["DECIMALS", "MARK_GROUP_COLUMNS", "best_marks", "fmt_plain", "markdown_grid", "metric_markdown",
           "ood_markdown", "wrap_mark"]
