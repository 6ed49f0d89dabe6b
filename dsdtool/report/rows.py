"""Which rows a report table has: the split names, the per-layer rows (X0..X4 of i2i) and the
per-method rows (Table S2: one per detector, its variant chosen as docs/report.md says).

Shared by the OOD tables (:mod:`dsdtool.report.tables`), the risk table
(:mod:`dsdtool.report.risk`) and the OpenOOD layout (:mod:`dsdtool.report.openood`).
"""

from __future__ import annotations

import re
from collections import defaultdict
from dataclasses import dataclass
from typing import TYPE_CHECKING

from dsdtool.core.errors import ScoresError
from dsdtool.report.columns import LAYERS, METHOD_ORDER
from dsdtool.scoring.scores_file import select

if TYPE_CHECKING:
    import pandas as pd

# --- names -------------------------------------------------------------------------------------

I2I = "i2i"
# The variant a per-method row shows when a detector writes several (override with --variant).
DEFAULT_VARIANTS = {"ssd": "contrastive"}  # SSD's own method; "pooled" is an ablation


def i2i_variant(layer: int, aggregate: str) -> str:
    """The I2I variant name of layer ``layer`` aggregated by ``aggregate`` (e.g. X3-mean)."""
    return f"X{layer}-{aggregate}"


def ref_text(ref: tuple[str, str]) -> str:
    """``DATASET:SPLIT`` of a split reference."""
    return f"{ref[0]}:{ref[1]}"


def slug(text: str) -> str:
    """A file-name-safe form of ``text`` (``:`` and other odd characters become ``-``)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-") or "x"


def pair_name(id_ref: tuple[str, str], ood_ref: tuple[str, str]) -> str:
    """The file-name stem of an (ID, OOD) pair, e.g. ``kitti-test__ddad-val``."""
    return f"{slug(ref_text(id_ref))}__{slug(ref_text(ood_ref))}"


# --- which rows ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RowSpec:
    """One table row: its label and the (detector, variant) whose scores it evaluates."""

    label: str
    detector: str
    variant: str


def pair_counts(df: pd.DataFrame, id_ref, ood_ref, source) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """ID rows, OOD rows and {(detector, variant): (n_id, n_ood)} over both splits."""
    id_rows = select(df, *id_ref, path=source)
    ood_rows = select(df, *ood_ref, path=source)
    n_id = id_rows.groupby(["detector", "variant"]).size()
    n_ood = ood_rows.groupby(["detector", "variant"]).size()
    keys = sorted(set(n_id.index) | set(n_ood.index))
    counts = {k: (int(n_id.get(k, 0)), int(n_ood.get(k, 0))) for k in keys}
    return id_rows, ood_rows, counts


def check_both_classes(rows: list[RowSpec], counts: dict, id_ref, ood_ref, source) -> None:
    for r in rows:
        n_id, n_ood = counts.get((r.detector, r.variant), (0, 0))
        if n_id == 0 or n_ood == 0:
            have, miss = (ood_ref, id_ref) if n_id == 0 else (id_ref, ood_ref)
            raise ScoresError(
                f"{source or 'scores'}: detector {r.detector}/{r.variant} has {max(n_id, n_ood)} scores "
                f"on {ref_text(have)} but none on {ref_text(miss)}, so it has only one class of samples; "
                f"score {ref_text(miss)} with that detector too, or drop its rows"
            )


def layer_rows(counts: dict, aggregate: str, *, pair: str = "", source=None) -> list[RowSpec]:
    """Rows X0..X4 of the per-layer table (the I2I variants present); [] when no i2i scores."""
    have = sorted(v for d, v in counts if d == I2I)
    if not have:
        return []
    rows = [RowSpec(f"X{i}", I2I, i2i_variant(i, aggregate)) for i in range(len(LAYERS))
            if i2i_variant(i, aggregate) in have]
    if not rows:
        raise ScoresError(
            f"{source or 'scores'}: detector i2i has no variant X0-{aggregate}..X4-{aggregate} on {pair}; "
            f"it has {', '.join(have)}; pick --aggregate from those suffixes"
        )
    return rows


def method_rows(counts: dict, layer: int, aggregate: str, variants: dict[str, str] | None = None,
                *, pair: str = "", source=None) -> list[RowSpec]:
    """Rows of the per-method table, one per detector (or per variant where no default applies).

    The variant of a detector: ``variants[detector]`` if given; for ``i2i`` X{layer}-{aggregate};
    the only variant where there is one; its DEFAULT_VARIANTS entry; else X{layer}-{aggregate}
    or ``aggregate`` if present;
    else every variant gets its own row, labelled ``detector (variant)``.
    """
    variants = dict(variants or {})
    by_det: dict[str, list[str]] = defaultdict(list)
    for det, var in counts:
        by_det[det].append(var)
    for det in variants:
        if det not in by_det:
            raise ScoresError(
                f"--variant {det}={variants[det]}: detector {det!r} has no scores on {pair}; "
                f"the detectors there are {', '.join(sorted(by_det))}"
            )
    order = [d for d in METHOD_ORDER if d in by_det] + sorted(d for d in by_det if d not in METHOD_ORDER)
    rows: list[RowSpec] = []
    for det in order:
        have = sorted(by_det[det])
        want = i2i_variant(layer, aggregate)
        if det in variants or det == I2I:
            choice = variants.get(det, want)
            if choice not in have:
                fix = "pick one with --variant" if det in variants else "pick --layer/--aggregate or --variant i2i=..."
                raise ScoresError(
                    f"{source or 'scores'}: detector {det} has no variant {choice!r} on {pair}; "
                    f"it has {', '.join(have)}; {fix}"
                )
            rows.append(RowSpec(det, det, choice))
        elif len(have) == 1:
            rows.append(RowSpec(det, det, have[0]))
        elif DEFAULT_VARIANTS.get(det) in have:
            rows.append(RowSpec(det, det, DEFAULT_VARIANTS[det]))
        elif want in have or aggregate in have:
            rows.append(RowSpec(det, det, want if want in have else aggregate))
        else:
            rows.extend(RowSpec(f"{det} ({v})", det, v) for v in have)
    return rows
