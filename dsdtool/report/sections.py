"""The risk table and the OpenOOD layout as sections of ``report tables`` (``--risk``, ``--groups``,
``--leaderboard``): computed per run from the scores files, folded over runs.

:func:`field_sections` returns the sections :func:`dsdtool.report.tables.write_tables` writes
beside Tables S1 / S2 (already in their published units) and the leaderboard's text.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from dsdtool.core.errors import ScoresError
from dsdtool.metrics.ood import ood_metrics
from dsdtool.report.openood import (
    group_rows,
    groups_runs_table,
    leaderboard_text,
    openood_markdown,
    resolve_groups,
    to_csv_frame,
)
from dsdtool.report.risk import (
    per_image_abs_rel,
    risk_markdown,
    risk_runs_table,
    risk_table,
    with_unit,
)
from dsdtool.report.rows import method_rows, pair_counts, pair_name, ref_text
from dsdtool.scoring.scores_file import read_scores

if TYPE_CHECKING:
    import pandas as pd

Section = tuple[str, str, "pd.DataFrame", str]  # (file stem, Markdown, CSV frame, kind)


def _labels(cfg) -> tuple[list, list, list[str]]:
    """(scores files, each run's OOD splits, each OOD split's row label naming every run's split)."""
    sources = [cfg.scores] if cfg.scores is not None else list(cfg.runs)
    run_ood = list(cfg.run_ood) or [cfg.ood_refs] * len(sources)
    labels = [" / ".join(dict.fromkeys(ref_text(refs[j]) for refs in run_ood)) for j in range(len(cfg.ood_refs))]
    return sources, run_ood, labels


def id_abs_rel(depth, id_ref) -> float | None:
    """The mean per-image Abs Rel of the ID split in ``depth`` (None when no depth CSV holds it)."""
    if depth is None:
        return None
    sel = depth[(depth["dataset"] == id_ref[0]) & (depth["split"] == id_ref[1])]
    return float(sel["abs_rel"].mean()) if len(sel) else None


def _split_metrics(df, cfg, ood_refs, source) -> tuple[list, list[dict]]:
    """The per-method row specs (of the first split) and, per OOD split, {(detector, variant): ood_metrics}."""
    specs, per_split = None, []
    variants = dict(cfg.variants)
    for ref in ood_refs:
        id_rows, ood_rows, counts = pair_counts(df, cfg.id_ref, ref, source)
        rows = method_rows(counts, cfg.layer, cfg.aggregate, variants,
                           pair=f"{ref_text(cfg.id_ref)} vs {ref_text(ref)}", source=source)
        specs = rows if specs is None else specs
        got = {}
        by_id = {k: g["score"] for k, g in id_rows.groupby(["detector", "variant"])}
        by_ood = {k: g["score"] for k, g in ood_rows.groupby(["detector", "variant"])}
        for r in specs:
            a, b = by_id.get((r.detector, r.variant), ()), by_ood.get((r.detector, r.variant), ())
            if len(a) == 0 or len(b) == 0:
                raise ScoresError(f"{source or 'scores'}: detector {r.detector}/{r.variant} has no scores on "
                                  f"{ref_text(cfg.id_ref if len(a) == 0 else ref)}; --groups needs every detector on every split")
            got[(r.detector, r.variant)] = ood_metrics(np.asarray(a, float), np.asarray(b, float), convention=cfg.convention)
        per_split.append(got)
    return specs, per_split


def field_sections(cfg) -> tuple[list[Section], str | None]:
    """The ``--risk`` and ``--groups`` sections of ``cfg`` (a ReportTablesConfig), and the leaderboard text."""
    sources, run_ood, labels = _labels(cfg)
    depth = per_image_abs_rel(cfg.depth) if cfg.depth else None
    groups = resolve_groups(cfg.groups, cfg.ood_refs) if cfg.groups else {}
    id_absrel = id_abs_rel(depth, cfg.id_ref)
    risk_runs, group_runs = [], []
    for src, refs in zip(sources, run_ood, strict=True):
        df = read_scores(src)
        if cfg.risk:
            risk_runs.append([risk_table(df, cfg.id_ref, ref, depth, layer=cfg.layer, aggregate=cfg.aggregate,
                                         variants=dict(cfg.variants), source=src).assign(ood=labels[j])
                              for j, ref in enumerate(refs)])
        if groups:
            specs, per_split = _split_metrics(df, cfg, refs, src)
            group_runs.append(group_rows(specs, per_split, labels, groups, id_absrel))
    sections: list[Section] = []
    id_text = ref_text(cfg.id_ref)
    for j, ood_ref in enumerate(cfg.ood_refs):
        if not risk_runs:
            break
        tables = [run[j] for run in risk_runs]
        t = tables[0] if len(tables) == 1 else risk_runs_table(tables, sources)
        md = risk_markdown(t, title=f"Risk-coverage against depth error (Abs Rel): ID {id_text} · OOD {labels[j]}")
        sections.append((f"risk__{pair_name(cfg.id_ref, ood_ref)}", md, with_unit(t), "final"))
    board = None
    if group_runs:
        t = group_runs[0] if len(group_runs) == 1 else groups_runs_table(group_runs)
        sections.append(("openood", openood_markdown(t, id_text=id_text, convention=cfg.convention),
                         to_csv_frame(t, cfg.convention), "final"))
        if cfg.leaderboard is not None:
            board = leaderboard_text(t, sources, id_text=id_text, convention=cfg.convention, groups=groups,
                                     ood_texts=labels)
    return sections, board


__all__ = ["field_sections", "id_abs_rel"]
