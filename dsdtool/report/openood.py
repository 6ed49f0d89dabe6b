"""The OOD field's layout (``report tables --groups``, ``--leaderboard``): OpenOOD's rows and result CSV.

``--groups near=A,B,far=C,covariate=D`` sorts the ``--ood`` splits into OpenOOD's groups; the
table ``openood.csv`` has, per detector (the per-method rows of Table S2), each split of each
group and then the group's mean, with OpenOOD's columns FPR@95, AUROC, AUPR_IN, AUPR_OUT (in %,
in the chosen ``--convention``) and the MDE's ID Abs Rel where OpenOOD has the classifier's
accuracy. With ``--runs``: mean and sample std over runs (each run's group mean first).
``--leaderboard FILE.csv`` writes one line per (network, detector) in the shape of OpenOOD's
result CSVs. docs/report.md ("The OOD field's layout") gives the reasoning of the groups.
"""

from __future__ import annotations

import functools
import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dsdtool.core.errors import ConfigError
from dsdtool.report.markdown import markdown_grid
from dsdtool.report.rows import ref_text

if TYPE_CHECKING:
    import pandas as pd

log = logging.getLogger(__name__)

GROUP_NAMES = ("near", "far", "covariate")  # the table's and the leaderboard's order
# OpenOOD's column -> the ``ood_metrics`` key it is (fractions there)
OPENOOD_COLUMNS = {"FPR@95": "FPR95", "AUROC": "AUROC", "AUPR_IN": "AUIN", "AUPR_OUT": "AUOUT"}
LOWER_BETTER = frozenset({"FPR@95"})
LEADERBOARD_COLUMNS = ("Backbone", "Detector", "Near_AUROC", "Far_AUROC", "Covariate_AUROC", "ID_AbsRel",
                       "Latency_ms", "Seeds")
GROUPS_HELP = "near=SPLIT,...,far=SPLIT,...,covariate=SPLIT,..."

Groups = tuple[tuple[str, tuple[str, ...]], ...]


def parse_groups(items) -> Groups:
    """``--groups`` text -> ((group, (split, ...)), ...), in the order given.

    Items are comma lists (the option may repeat): ``GROUP=SPLIT`` starts a group, a bare
    ``SPLIT`` adds to the group before it: ``near=a,b,far=c`` is near {a, b}, far {c}. Splits
    are ``DATASET:SPLIT`` or a split name; they are matched to ``--ood`` by :func:`resolve_groups`.
    """
    groups: list[tuple[str, list[str]]] = []
    for item in items or ():
        for tok in (t.strip() for t in str(item).split(",")):
            if not tok:
                continue
            name, sep, member = tok.partition("=")
            if not sep:
                if not groups:
                    raise ConfigError(f"--groups: {tok!r} comes before any group; start with GROUP=SPLIT ({GROUPS_HELP})")
                groups[-1][1].append(tok)
                continue
            name, member = name.strip().lower(), member.strip()
            if name not in GROUP_NAMES:
                raise ConfigError(f"--groups: unknown group {name!r} in {tok!r}; the groups are {', '.join(GROUP_NAMES)}")
            if any(g == name for g, _ in groups):
                raise ConfigError(f"--groups: group {name} is named twice; list all its splits after one {name}=")
            groups.append((name, [member] if member else []))
    for name, members in groups:
        if not members:
            raise ConfigError(f"--groups: group {name} has no split; write {name}=DATASET:SPLIT[,DATASET:SPLIT...]")
    return tuple((name, tuple(members)) for name, members in groups)


def resolve_groups(groups: Groups, ood_refs) -> dict[str, tuple[int, ...]]:
    """{group: indices into ``ood_refs``} in GROUP_NAMES order; ConfigError for a split that is
    unknown, ambiguous, listed twice, or an ``--ood`` split in no group."""
    names = [ref_text(r) for r in ood_refs]
    have = ", ".join(names) or "none"
    seen: dict[int, str] = {}
    out: dict[str, list[int]] = {}
    for group, members in groups:
        for m in members:
            hits = [i for i, (r, txt) in enumerate(zip(ood_refs, names, strict=True)) if m in (txt, r[1])]
            if not hits:
                raise ConfigError(f"--groups {group}={m}: not one of the --ood splits ({have}); name each --ood split once")
            if len(hits) > 1:
                raise ConfigError(f"--groups {group}={m}: matches {', '.join(names[i] for i in hits)}; write DATASET:SPLIT")
            if hits[0] in seen:
                raise ConfigError(f"--groups: {names[hits[0]]} is in {seen[hits[0]]} and in {group}; put each split in one group")
            seen[hits[0]] = group
            out.setdefault(group, []).append(hits[0])
    left = [names[i] for i in range(len(names)) if i not in seen]
    if left:
        raise ConfigError(f"--groups: --ood split(s) {', '.join(left)} are in no group; add each to near, far or covariate")
    return {g: tuple(out[g]) for g in GROUP_NAMES if g in out}


# --- the table -------------------------------------------------------------------------------


def group_rows(specs, per_split: list[dict], labels: list[str], groups: dict[str, tuple[int, ...]],
               id_abs_rel: float | None) -> pd.DataFrame:
    """One run's OpenOOD rows: per row spec (:class:`dsdtool.report.rows.RowSpec`), each group's
    splits then ``<group> mean``. ``per_split[j]``: {(detector, variant): ood_metrics dict} of
    --ood split j. Columns: method, detector, variant, group, dataset, OPENOOD_COLUMNS
    (fractions), ID_AbsRel."""
    import pandas as pd

    out = []
    for spec in specs:
        base = {"method": spec.label, "detector": spec.detector, "variant": spec.variant}
        for group, idx in groups.items():
            vals = []
            for j in idx:
                m = per_split[j][(spec.detector, spec.variant)]
                vals.append({c: float(m[k]) for c, k in OPENOOD_COLUMNS.items()})
                out.append({**base, "group": group, "dataset": labels[j], **vals[-1]})
            out.append({**base, "group": group, "dataset": f"{group} mean",
                        **{c: float(np.mean([v[c] for v in vals])) for c in OPENOOD_COLUMNS}})
    table = pd.DataFrame(out)
    table["ID_AbsRel"] = np.nan if id_abs_rel is None else float(id_abs_rel)
    return table


def groups_runs_table(tables: list[pd.DataFrame]) -> pd.DataFrame:
    """Mean over runs of :func:`group_rows` (each run's group mean first) and ``*_std`` (ddof = 1), ``n_runs``."""
    import pandas as pd

    key = ["method", "detector", "variant", "group", "dataset"]
    g = pd.concat(tables, ignore_index=True).groupby(key, sort=False)
    cols = list(OPENOOD_COLUMNS)
    out = g[cols + ["ID_AbsRel"]].mean().reset_index()
    std = g[cols].std(ddof=1).reset_index(drop=True)
    for c in cols:
        out[f"{c}_std"] = std[c].to_numpy()
    out["n_runs"] = len(tables)
    return out


def to_csv_frame(table: pd.DataFrame, convention: str) -> pd.DataFrame:
    """The CSV form: OpenOOD's columns (and their ``_std``) in %, ID_AbsRel as a fraction, the convention and unit."""
    out = table.copy()
    for c in OPENOOD_COLUMNS:
        for col in (c, f"{c}_std"):
            if col in out.columns:
                out[col] = 100.0 * out[col]
    out["convention"] = convention
    out["unit"] = "percent (FPR@95, AUROC, AUPR_IN, AUPR_OUT); fraction (ID_AbsRel)"
    return out


def _cell(row, col: str, runs: bool) -> str:
    v = float(row[col])
    if not np.isfinite(v):
        return "–"
    text = f"{100 * v:.2f}"
    return f"{text} ± {100 * float(row[f'{col}_std']):.2f}" if runs else text


def openood_markdown(table: pd.DataFrame, *, id_text: str, convention: str) -> str:
    """One grid per detector: the rows of each group then its mean (bold), OpenOOD's columns in %."""
    runs = "n_runs" in table.columns
    parts = []
    for (method, variant), sub in table.groupby(["method", "variant"], sort=False):
        headers = ["dataset", *[c + ("↓" if c in LOWER_BETTER else "↑") for c in OPENOOD_COLUMNS], "ID Abs Rel↓"]
        body = []
        for _, r in sub.iterrows():
            mean = str(r["dataset"]).endswith(" mean")
            cells = [_cell(r, c, runs) for c in OPENOOD_COLUMNS]
            absrel = "–" if not np.isfinite(r["ID_AbsRel"]) else f"{r['ID_AbsRel']:.4f}"
            row = [str(r["dataset"]), *cells, absrel]
            body.append([f"**{x}**" for x in row] if mean else row)
        parts.append(f"**{method}** ({variant})\n\n" + markdown_grid(headers, body, ["l"] + ["r"] * (len(headers) - 1)))
    note = (f"ID {id_text}. Values in % (convention {convention}: docs/metrics.md); each group's splits, then their "
            "mean (bold), as OpenOOD prints near / far OOD. ID Abs Rel (the MDE's mean per-image Abs Rel on the ID "
            "split, a fraction) stands where OpenOOD has the classifier's accuracy"
            + ("; – where no --depth CSV holds the ID split" if table["ID_AbsRel"].isna().any() else "") + ".")
    if runs:
        note += f" Mean ± sample std over {int(table['n_runs'].iloc[0])} runs (of each run's group mean)."
    return f"### OOD field layout (OpenOOD groups): ID {id_text}\n\n" + "\n\n".join(parts) + f"\n\n{note}\n"


# --- the leaderboard -------------------------------------------------------------------------


def _records(scores_files) -> list[dict]:
    """The ``dsdtool score`` records (runs logs) of ``scores_files``, each with its ``scores`` file."""
    from dsdtool.scoring.scores_file import runs_log_path

    out = []
    for src in scores_files:
        path = runs_log_path(src)
        if not path.is_file():
            continue
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if isinstance(rec, dict) and rec.get("detector"):
                out.append({**rec, "scores": str(src)})
    return out


@functools.lru_cache(maxsize=256)
def network_name(cache: str, scores: str) -> str:
    """The depth network that made a cache: ``family-architecture`` from its attributes ('' if unreadable)."""
    from dsdtool.cache.reader import FeatureCache

    for path in (Path(cache), Path(scores).parent / cache):
        if path.is_file():
            try:
                with FeatureCache.open(path) as c:
                    attrs = dict(c.attrs)
            except Exception as exc:  # noqa: BLE001 - a cache moved or rewritten: the cell stays empty
                log.info("%s: not readable for the leaderboard's Backbone (%s)", path, exc)
                return ""
            desc = json.loads(attrs.get("mde_describe") or "{}")
            family = str(desc.get("family") or attrs.get("mde_family") or "monodepth2")
            arch = desc.get("model_type") or (f"resnet{desc['num_layers']}" if desc.get("num_layers") else "")
            return f"{family}-{arch}" if arch else family
    return ""


def _row_facts(records: list[dict], detector: str, variant: str) -> tuple[str, float | None, str]:
    """(backbone, median scoring ms per image, seeds) of one detector row from the score records."""
    mine = [r for r in records if r.get("detector") == detector and variant in (r.get("variants") or ())]
    ms = [1000.0 * float(r["seconds_per_image"]) for r in mine if r.get("seconds_per_image") is not None]
    first: dict[str, str] = {}  # one cache per scores file: its splits share the network
    for r in mine:
        if r.get("cache"):
            first.setdefault(r["scores"], str(r["cache"]))
    nets = sorted({network_name(c, s) for s, c in first.items()} - {""})
    seeds: dict[str, str] = {}
    for r in mine:
        seed = (r.get("config") or {}).get("seed")
        seeds.setdefault(r["scores"], "?" if seed is None else str(seed))
    return "+".join(nets), (float(np.median(ms)) if ms else None), ";".join(seeds.values())


def leaderboard_text(table: pd.DataFrame, scores_files, *, id_text: str, convention: str,
                     groups: dict[str, tuple[int, ...]], ood_texts: list[str]) -> str:
    """The leaderboard CSV: a ``#`` header line with the convention, then LEADERBOARD_COLUMNS."""
    import pandas as pd

    records = _records(scores_files)
    runs = "n_runs" in table.columns
    n_runs = int(table["n_runs"].iloc[0]) if runs else 1
    lines = []
    for (method, detector, variant), sub in table.groupby(["method", "detector", "variant"], sort=False):
        backbone, ms, seeds = _row_facts(records, detector, variant)
        rec = {"Backbone": backbone, "Detector": method if variant in method else f"{method} ({variant})"}
        for g in GROUP_NAMES:
            mean = sub[sub["dataset"] == f"{g} mean"]
            rec[f"{g.capitalize()}_AUROC"] = "" if mean.empty else _cell(mean.iloc[0], "AUROC", runs)
        absrel = float(sub["ID_AbsRel"].iloc[0])
        rec["ID_AbsRel"] = "" if not np.isfinite(absrel) else f"{absrel:.4f}"
        rec["Latency_ms"] = "" if ms is None else f"{ms:.3f}"
        rec["Seeds"] = seeds or str(n_runs)
        lines.append(rec)
    spec = "; ".join(f"{g}: {', '.join(ood_texts[i] for i in idx)}" for g, idx in groups.items())
    head = (f"# dsdtool leaderboard. ID {id_text}; groups {spec}. AUROC in % with OOD the positive class "
            "(score higher = more OOD; P(s_ood > s_id) + 1/2 P(tie), the same in every convention; the tables' "
            f"FPR/AUPR use convention {convention}, ID positive for FPR95/AUIN as docs/metrics.md says); "
            + (f"mean ± sample std over {n_runs} runs; " if runs else "one run; ")
            + "ID_AbsRel = the MDE's mean per-image Abs Rel on the ID split (fraction); Latency_ms = median "
            "scoring time per image on cached features (the detector alone, batched, as `dsdtool score` timed "
            "it; empty without a runs log); Seeds = each run's detector seed.")
    return head + "\n" + pd.DataFrame(lines, columns=list(LEADERBOARD_COLUMNS)).to_csv(index=False)
