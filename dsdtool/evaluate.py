"""Evaluation commands: OOD metrics from a scores file (``eval ood``)."""

from __future__ import annotations

import logging

import pandas as pd

from dsdtool.config import EvalOODConfig, write_config
from dsdtool.errors import ScoresError
from dsdtool.metrics.ood import OOD_KEYS, ood_metrics
from dsdtool.scores import read_scores, select

log = logging.getLogger(__name__)

OOD_TABLE_COLUMNS = ("id", "ood", "detector", "variant", "n_id", "n_ood", *OOD_KEYS, "convention")


def ood_table(df: pd.DataFrame, id_ref, ood_refs, *, convention: str = "dsdtool",
              detector: str | None = None, source=None) -> pd.DataFrame:
    """OOD metrics (fractions) per (ID, OOD pair, detector, variant) from scores rows."""
    id_rows = select(df, *id_ref, path=source)
    if detector is not None:
        id_rows = id_rows[id_rows["detector"] == detector]
        if id_rows.empty:
            raise ScoresError(f"{source or 'scores'}: no rows of detector {detector!r} for {id_ref[0]}:{id_ref[1]}")
    out = []
    for ood_ref in ood_refs:
        ood_rows = select(df, *ood_ref, path=source)
        for (det, var), id_g in id_rows.groupby(["detector", "variant"], sort=True):
            ood_g = ood_rows[(ood_rows["detector"] == det) & (ood_rows["variant"] == var)]
            if ood_g.empty:
                log.warning("no %s/%s scores for %s:%s; skipped", det, var, *ood_ref)
                continue
            m = ood_metrics(id_g["score"].to_numpy(), ood_g["score"].to_numpy(), convention=convention)
            out.append({
                "id": f"{id_ref[0]}:{id_ref[1]}", "ood": f"{ood_ref[0]}:{ood_ref[1]}",
                "detector": det, "variant": var, "n_id": len(id_g), "n_ood": len(ood_g),
                **m, "convention": convention,
            })
    if not out:
        raise ScoresError(f"{source or 'scores'}: no (detector, variant) has scores on both the ID and OOD splits")
    return pd.DataFrame(out, columns=list(OOD_TABLE_COLUMNS))


def eval_ood(cfg: EvalOODConfig) -> pd.DataFrame:
    """Run ``eval ood``: read the scores, compute the table, write it to ``cfg.out`` if set."""
    df = read_scores(cfg.scores)
    table = ood_table(df, cfg.id_ref, cfg.ood_refs, convention=cfg.convention,
                      detector=cfg.detector, source=cfg.scores)
    if cfg.out is not None:
        out = cfg.out
        if out.suffix.lower() != ".csv":
            out.mkdir(parents=True, exist_ok=True)
            write_config(cfg, out)
            out = out / "ood_metrics.csv"
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(".csv.tmp")
        table.to_csv(tmp, index=False, float_format="%.6f")
        tmp.replace(out)
    return table
