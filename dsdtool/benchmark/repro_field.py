"""The reproduction page's risk-coverage and leaderboard blocks, from each seed's own tables.

Every seed's demo run writes ``tables/risk__<ID>__<OOD>.csv`` and ``tables/leaderboard.csv``
(its report stage, with that run's depth errors); these fold them over the seeds: mean ± sample
std per (method, split) and per detector. Runs on worlds of their own name each family at its
own grade (``names``, :func:`dsdtool.benchmark.run_checks.pooled_splits`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from dsdtool.core.config import parse_split_ref
from dsdtool.report.markdown import best_marks, markdown_grid, wrap_mark
from dsdtool.report.risk import RISK_COLUMNS, RISK_LOWER_BETTER
from dsdtool.report.rows import pair_name

CONSTANT_ROW = "constant score (reference)"
CONSTANT_SHARE = {"AURC": 1.0, "AUGRC": 0.5}  # a constant score's AURC / AUGRC as shares of the mean Abs Rel (docs/metrics.md)
MISSING = ("(not in these runs: their report stage predates the table; rerun the block's target, `make reproduction` "
           "or `make reproduction-vit`, which reruns only each seed's report stage)")


def _pm(values: list[float], digits: int) -> tuple[float, str]:
    v = np.asarray(values, dtype=float)
    mean = float(np.mean(v))
    text = f"{mean:.{digits}f}" + (f" ± {np.std(v, ddof=1):.{digits}f}" if len(v) > 1 else "")
    return mean, text


def _folded(runs: list[Path]) -> str:
    """How the cells were folded over the seeds, as the notes under the grids say it."""
    return f"Mean ± sample std over {len(runs)} seeds of each seed's" if len(runs) > 1 else "One seed's"


def risk_block(runs: list[Path], id_ref: str, ood_refs: list[str], names: dict | None = None) -> str:
    """One grid per risk metric: methods x OOD splits, mean ± std over the seeds' risk tables."""
    frames, constant = {}, {}
    for ood in ood_refs:
        per_run = []
        for r in runs:
            split = (names or {}).get(r.name, {}).get(ood, ood)
            path = r / "tables" / f"risk__{pair_name(parse_split_ref(id_ref, '--id'), parse_split_ref(split, '--ood'))}.csv"
            if not path.is_file():
                return MISSING
            per_run.append(pd.read_csv(path))
        frames[ood] = pd.concat(per_run, ignore_index=True)
        # a constant score's AURC per run (one tie group: the pooled images' mean Abs Rel), where every row pools the same images
        means = [f["abs_rel_mean"].unique() if "abs_rel_mean" in f else () for f in per_run]
        constant[ood] = [float(m[0]) for m in means] if all(len(m) == 1 for m in means) else []
    methods = list(dict.fromkeys(frames[ood_refs[0]]["row"]))
    parts = []
    for col in RISK_COLUMNS:
        cells, texts = np.full((len(methods), len(ood_refs)), np.nan), [["–"] * len(ood_refs) for _ in methods]
        for j, ood in enumerate(ood_refs):
            f = frames[ood]
            for i, m in enumerate(methods):
                vals = f.loc[f["row"] == m, col].dropna().tolist()
                if vals:
                    cells[i, j], texts[i][j] = _pm(vals, 3)
        for j in range(len(ood_refs)):
            for i, mark in enumerate(best_marks(np.round(cells[:, j], 3), col in RISK_LOWER_BETTER)):
                texts[i][j] = wrap_mark(texts[i][j], mark) if np.isfinite(cells[i, j]) else texts[i][j]
        head = [col + ("↓" if col in RISK_LOWER_BETTER else "↑"), *(o.split(":")[1] for o in ood_refs)]
        body = [[m, *t] for m, t in zip(methods, texts, strict=True)]
        if col in CONSTANT_SHARE:  # the reference row, unmarked: a score that ranks no image above another
            body.append([CONSTANT_ROW, *(_pm([CONSTANT_SHARE[col] * v for v in constant[o]], 3)[1] if constant[o] else "–"
                                         for o in ood_refs)])
        parts.append(markdown_grid(head, body, ["l"] + ["r"] * len(ood_refs)))
    return ("\n\n".join(parts) + f"\n\nImage level, ID ({id_ref}) and each OOD split's images pooled; residual = each "
            f"image's Abs Rel. {_folded(runs)} `tables/risk__*.csv`. AURC / AUGRC in Abs Rel units (lower: the score rejects "
            f"the images with bad depth first); *{CONSTANT_ROW}*: a constant score (one tie group), AURC = the pooled "
            "images' mean Abs Rel and AUGRC half of it: a detector below it rejects the images with bad depth first, "
            "one above it those with good depth; spearman_abs_rel > 0 when higher scores go with worse depth (docs/metrics.md).")


def leaderboard_block(runs: list[Path]) -> str:
    """The seeds' ``tables/leaderboard.csv`` folded: per detector, mean ± std of every AUROC and the ID Abs Rel."""
    paths = [r / "tables" / "leaderboard.csv" for r in runs]
    if not all(p.is_file() for p in paths):
        return MISSING
    df = pd.concat([pd.read_csv(p, comment="#") for p in paths], ignore_index=True)
    cols = ["Near_AUROC", "Far_AUROC", "Covariate_AUROC"]
    rows = []
    for det, sub in df.groupby("Detector", sort=False):
        row = [str(sub["Backbone"].iloc[0]), str(det)]
        for c in cols:
            vals = pd.to_numeric(sub[c], errors="coerce").dropna().tolist()
            row.append(_pm(vals, 1)[1] if vals else "–")
        row.append(_pm(sub["ID_AbsRel"].tolist(), 3)[1])
        lat = pd.to_numeric(sub["Latency_ms"], errors="coerce").dropna()
        row.append(f"{lat.median():.2f}" if len(lat) else "–")
        row.append(";".join(str(s) for s in sub["Seeds"]))
        rows.append(row)
    head = ["Backbone", "Detector", *cols, "ID_AbsRel", "Latency_ms (median)", "Seeds"]
    return (markdown_grid(head, rows, ["l", "l"] + ["r"] * (len(head) - 2))
            + f"\n\n{_folded(runs)} `tables/leaderboard.csv` (AUROC in %, OOD the "
            "positive class; groups of docs/demo.md: `domain` near, weather, light and corruptions covariate, no far "
            "split in the synthetic world). Latency_ms: the detector's scoring time per image on cached features.")
