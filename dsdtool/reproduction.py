"""The reproduction report: seed 000's Tables S1/S2 beside the demo's, over several seeds.

``python -m dsdtool.reproduction --out repro --seeds 0,1,2`` (``make reproduction``)
runs ``dsdtool demo`` once per seed (each run resumes), computes the per-layer and per-method
tables as mean ± sample std over the runs (``report tables --runs``), and rewrites the block
between the GENERATED markers of ``docs/reproduction.md``; the prose outside the markers (the
reading of the numbers) is kept. ``--compare OTHER`` adds the machine-to-machine check: the same
seeds run elsewhere (``--run-only`` on another machine, or here under ``--arithmetic avx``) set
against this run's intervals. Nothing here is typed in by hand except the published tables,
transcribed from ``seeds/000`` (its text extraction loses the Cityscapes X4 row of Table S1,
marked "n/a").
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from dsdtool.errors import DsdError
from dsdtool.provenance import ARITHMETIC_ENV_VARS, ARITHMETICS
from dsdtool.report.columns import LOWER_IS_BETTER, METHOD_ORDER, OOD_COLUMNS
from dsdtool.report.markdown import best_marks, markdown_grid, wrap_mark
from dsdtool.report.tables import pair_name

log = logging.getLogger(__name__)

BEGIN = "<!-- BEGIN GENERATED: python -m dsdtool.reproduction -->"
END = "<!-- END GENERATED -->"
METRICS = OOD_COLUMNS

# Seed 000 (KITTI RAW as D_in), values in %: FPR, DTERR, AUROC, AUIN, AUOUT.
PUBLISHED_S1 = {
    "DDAD": {
        "X0": (84.07, 28.34, 78.03, 80.48, 71.77),
        "X1": (95.27, 27.76, 75.73, 80.19, 65.93),
        "X2": (52.8, 17.93, 88.63, 90.19, 83.72),
        "X3": (36.01, 13.34, 93.90, 94.65, 92.13),
        "X4": (74.32, 19.94, 85.8, 88.27, 79.86),
    },
    "Cityscapes": {
        "X0": (57.82, 23.46, 84.94, 85.82, 84.24),
        "X1": (63.56, 22.09, 85.57, 87.66, 83.38),
        "X2": (46.48, 16.21, 90.56, 91.5, 88.55),
        "X3": (46.34, 18.29, 89.84, 90.21, 88.77),
        "X4": None,  # not legible in the seed's text
    },
}
# Table S2: [29] Poggi et al. (self-teaching) = ts, [35] likelihood regret = lr, [32] SSD = ssd,
# [33] Self-Oracle VAE = vae, Ours = i2i at X3.
PUBLISHED_S2 = {
    "DDAD": {
        "ts": (82.93, 34.86, 69.62, 68.43, 68.24),
        "lr": (63.6, 21.9, 84.37, 84.95, 81.24),
        "ssd": (77.63, 29.41, 76.87, 75.47, 73.12),
        "vae": (61.49, 19.8, 87.76, 88.90, 84.42),
        "i2i": (36.01, 13.34, 93.90, 94.65, 92.13),
    },
    "Cityscapes": {
        "ts": (83.64, 34.65, 69.75, 69.57, 67.42),
        "lr": (98.00, 43.00, 51.40, 48.90, 51.16),
        "ssd": (97.41, 45.62, 53.13, 52.29, 51.30),
        "vae": (73.88, 26.97, 78.61, 75.00, 76.77),
        "i2i": (46.34, 18.29, 89.84, 90.21, 88.77),
    },
}
METHOD_LABEL = {"ts": "ts ([29])", "lr": "lr ([35])", "ssd": "ssd ([32])", "vae": "vae ([33])", "i2i": "i2i X3 (Ours)"}


def run_seeds(out: Path, seeds: list[int], size: str, world: str = "driving", quiet: bool = True,
              world_dir: Path | None = None, detectors: tuple[str, ...] | None = None) -> list[Path]:
    """One demo per seed under ``out/seed<S>`` (each resumes); returns the run folders.

    bench: one world and MDE (world seed 0) shared by the seeds, which vary the detectors only,
    in ``world_dir`` (default ``out/world``). ``detectors``: a subset of the demo's (None: all);
    each detector's fit and scores depend on its own seed only, not on which others ran.
    """
    from dsdtool.demo import DemoConfig, run_demo

    runs = []
    opts = {"world_dir": world_dir or out / "world", "world_seed": 0} if size == "bench" else {}
    if detectors:
        opts["detectors"] = tuple(detectors)
    for s in seeds:
        run = out / f"seed{s}"
        log.info("reproduction: demo seed %d -> %s", s, run)
        run_demo(DemoConfig(out=run, size=size, world=world, seed=s, **opts), quiet=quiet)
        runs.append(run)
    return runs


def _grid(labels: list[str], cells: list[list[float | None]], stds: list[list[float]] | None = None,
          bounds: list[list[tuple[float, float]]] | None = None) -> str:
    """Markdown table of METRICS columns with best/second marks per column (on the means).

    ``stds`` adds ``± std`` and ``bounds`` ``[lo, hi]`` (the run interval) to each cell.
    """
    vals = np.array([[np.nan if v is None else v for v in row] for row in cells], dtype=float)
    marks = [best_marks(vals[:, j], m in LOWER_IS_BETTER) for j, m in enumerate(METRICS)]
    rows = []
    for i, label in enumerate(labels):
        row = [label]
        for j in range(len(METRICS)):
            if cells[i][j] is None:
                row.append("n/a")
                continue
            text = f"{vals[i, j]:.2f}" if stds is None else f"{vals[i, j]:.1f} ± {stds[i][j]:.1f}"
            text = wrap_mark(text, marks[j][i])
            if bounds is not None:
                text += f" [{bounds[i][j][0]:.1f}, {bounds[i][j][1]:.1f}]"
            row.append(text)
        rows.append(row)
    header = ["", *(f"{m}{'↓' if m in LOWER_IS_BETTER else '↑'}" for m in METRICS)]
    return markdown_grid(header, rows, ["l"] + ["r"] * len(METRICS))


def published_tables() -> str:
    parts = []
    for title, table, rows in (("Table S1 (per layer, i2i)", PUBLISHED_S1, [f"X{i}" for i in range(5)]),
                               ("Table S2 (per method)", PUBLISHED_S2, list(METHOD_ORDER))):
        for ood, values in table.items():
            labels = rows if table is PUBLISHED_S1 else [METHOD_LABEL[r] for r in rows]
            cells = [list(values[r]) if values[r] is not None else [None] * 5 for r in rows]
            parts.append(f"**{title}, seed 000: D_in KITTI RAW, D_out {ood}**\n\n"
                         + _grid(labels, cells))
    return "\n\n".join(parts)


def _measured(tables: Path, kind: str, id_ref: str, ood_ref: str) -> pd.DataFrame:
    name = f"ood_{kind}__{pair_name(tuple(id_ref.split(':')), tuple(ood_ref.split(':')))}.csv"
    path = tables / name
    if not path.is_file():
        raise DsdError(f"{path}: missing; run `report tables --runs ...` first (the reproduction does)")
    return pd.read_csv(path)


def _bounds(rows) -> list[list[tuple[float, float]]] | None:
    """Each row's (lo, hi) per metric, or None when the tables carry no interval."""
    rows = [r for _, r in rows]
    if not rows or f"{METRICS[0]}_lo" not in rows[0]:
        return None
    return [[(float(r[f"{m}_lo"]), float(r[f"{m}_hi"])) for m in METRICS] for r in rows]


def measured_tables(tables: Path, id_ref: str, ood_refs: list[str]) -> tuple[str, dict]:
    """Markdown of the measured mean ± std tables and the facts the reading refers to."""
    parts, facts = [], {}
    for ood in ood_refs:
        lt = _measured(tables, "layers", id_ref, ood)
        mt = _measured(tables, "methods", id_ref, ood)
        n_runs = int(mt["n_runs"].iloc[0]) if "n_runs" in mt else 1
        stds = [[float(r.get(f"{m}_std", 0.0)) for m in METRICS] for _, r in lt.iterrows()]
        parts.append(f"**Per layer (i2i, mean aggregate): ID {id_ref}, OOD {ood}** — mean ± std [95 % run interval] "
                     f"over {n_runs} seeds, n_id = {int(lt['n_id'].iloc[0])}, n_ood = {int(lt['n_ood'].iloc[0])} per seed\n\n"
                     + _grid(list(lt["row"]), [[float(r[m]) for m in METRICS] for _, r in lt.iterrows()], stds,
                             _bounds(lt.iterrows())))
        rows = []
        for det in METHOD_ORDER:
            sel = mt[(mt["detector"] == det) & ~mt["variant"].isin(["nll"])] if det == "lr" else mt[mt["detector"] == det]
            if len(sel):
                rows.append((det, sel.iloc[0]))
        others = mt[~mt["detector"].isin(METHOD_ORDER)]
        rows += [(f"{r['detector']} ({r['variant']})", r) for _, r in others.iterrows()]
        nll = mt[(mt["detector"] == "lr") & (mt["variant"] == "nll")]
        if len(nll):
            rows.append(("lr (nll, no regret)", nll.iloc[0]))
        labels = [METHOD_LABEL.get(k, k) for k, _ in rows]
        parts.append(f"**Per method: ID {id_ref}, OOD {ood}** — mean ± std [95 % run interval] over {n_runs} seeds\n\n"
                     + _grid(labels, [[float(r[m]) for m in METRICS] for _, r in rows],
                             [[float(r.get(f"{m}_std", 0.0)) for m in METRICS] for _, r in rows],
                             _bounds(rows)))
        seed_rows = {k: r for k, r in rows if k in METHOD_ORDER}
        base = {k: r for k, r in seed_rows.items() if k != "i2i"}
        best_base = min(base, key=lambda k: base[k]["FPR"]) if base else None
        facts[ood] = {
            "best_layer_auroc": str(lt.loc[lt["AUROC"].idxmax(), "row"]),
            "best_layer_fpr": str(lt.loc[lt["FPR"].idxmin(), "row"]),
            "x3_auroc": float(lt.loc[lt["row"] == "X3", "AUROC"].iloc[0]) if (lt["row"] == "X3").any() else None,
            "i2i_auroc": float(seed_rows["i2i"]["AUROC"]) if "i2i" in seed_rows else None,
            "i2i_fpr": float(seed_rows["i2i"]["FPR"]) if "i2i" in seed_rows else None,
            "best_baseline_by_fpr": best_base,
            "best_baseline_fpr": float(base[best_base]["FPR"]) if best_base else None,
            "best_baseline_auroc": max((float(r["AUROC"]) for r in base.values()), default=None),
            "i2i_beats_all_baselines_auroc": bool("i2i" in seed_rows and all(
                float(seed_rows["i2i"]["AUROC"]) > float(r["AUROC"]) for r in base.values())),
        }
    return "\n\n".join(parts), facts


def _seed_table(run: Path, kind: str, id_ref: str, ood_ref: str) -> pd.DataFrame | None:
    path = run / "tables" / f"ood_{kind}__{pair_name(tuple(id_ref.split(':')), tuple(ood_ref.split(':')))}.csv"
    return pd.read_csv(path) if path.is_file() else None


def _method_row(table: pd.DataFrame, det: str):
    sel = table[(table["detector"] == det) & (table["variant"] != "nll")]
    return sel.iloc[0] if len(sel) else None


def _run_tables(out: Path, runs: list[Path], id_ref: str, ood_refs: list[str], quiet: bool = True) -> None:
    """``report tables --runs`` over ``runs`` into ``out`` (mean ± std and the run interval)."""
    from dsdtool.report.tables import ReportTablesConfig, write_tables

    ds = id_ref.split(":")[0]
    write_tables(ReportTablesConfig(
        out=out, runs=tuple(r / "scores.csv" for r in runs), id_ref=(ds, id_ref.split(":")[1]),
        ood_refs=tuple((ds, o.split(":")[1]) for o in ood_refs), layer=3), quiet=quiet)


def interval_check(out: Path, runs: list[Path], id_ref: str, ood_refs: list[str]) -> tuple[str, dict]:
    """Does another seed's Table S2 AUROC fall inside the run interval of the other seeds?

    Per (OOD split, method) and per seed S: the run interval of every seed but S (the prediction
    interval for another run, ``report tables --runs``) and S's own AUROC. Held out, because the
    interval is a claim about a run it was not computed from. Also counted: every seed inside
    the interval of all seeds, and inside every other seed's own image-bootstrap interval (what
    one run's table claims). Returns the Markdown table and the counts.
    """
    held = {}
    for run in runs:
        others = [r for r in runs if r != run]
        folder = out / "tables_heldout" / f"without_{run.name}"
        if len(others) >= 2:
            _run_tables(folder, others, id_ref, ood_refs)
            held[run.name] = lambda ood, folder=folder: _measured(folder, "methods", id_ref, ood)
        elif others:  # two seeds: the other one's own bootstrap interval
            held[run.name] = lambda ood, other=others[0]: _seed_table(other, "methods", id_ref, ood)
    lines = ["| OOD | method | AUROC per seed | run interval, all seeds | each seed held out: interval of the others | held-out seeds inside |",
             "| --- | --- | --- | --- | --- | :---: |"]
    counts = {"cells": 0, "heldout_checks": 0, "heldout_inside": 0, "cells_all_seeds_inside_all_seeds_interval": 0,
              "cells_all_seeds_inside_every_single_run_interval": 0}
    widths: dict[str, list[float]] = {"all_seeds": [], "heldout": [], "single_run": []}
    for ood in ood_refs:
        pooled = _measured(out / "tables", "methods", id_ref, ood)
        tables = [_seed_table(r, "methods", id_ref, ood) for r in runs]
        if any(t is None for t in tables) or "AUROC_lo" not in pooled:
            continue
        for det in METHOD_ORDER:
            rows = [_method_row(t, det) for t in tables]
            prow = _method_row(pooled, det)
            if any(r is None for r in rows) or prow is None:
                continue
            vals = [float(r["AUROC"]) for r in rows]
            counts["cells"] += 1
            counts["cells_all_seeds_inside_all_seeds_interval"] += all(prow["AUROC_lo"] <= v <= prow["AUROC_hi"] for v in vals)
            counts["cells_all_seeds_inside_every_single_run_interval"] += all(
                "AUROC_lo" in r and float(r["AUROC_lo"]) <= v <= float(r["AUROC_hi"]) for r in rows for v in vals)
            widths["all_seeds"].append(float(prow["AUROC_hi"] - prow["AUROC_lo"]))
            widths["single_run"] += [float(r["AUROC_hi"] - r["AUROC_lo"]) for r in rows if "AUROC_lo" in r]
            held_cells, inside = [], 0
            for run, v in zip(runs, vals, strict=True):
                if run.name not in held:
                    continue
                h = _method_row(held[run.name](ood), det)
                ok = bool(h["AUROC_lo"] <= v <= h["AUROC_hi"])
                inside += ok
                counts["heldout_checks"] += 1
                counts["heldout_inside"] += ok
                widths["heldout"].append(float(h["AUROC_hi"] - h["AUROC_lo"]))
                held_cells.append(f"{run.name}: {v:.1f} {'in' if ok else '**out**'} [{h['AUROC_lo']:.1f}, {h['AUROC_hi']:.1f}]")
            lines.append(f"| {ood.split(':')[1]} | {METHOD_LABEL.get(det, det)} | {', '.join(f'{v:.1f}' for v in vals)} | "
                         f"[{prow['AUROC_lo']:.1f}, {prow['AUROC_hi']:.1f}] | {'; '.join(held_cells)} | "
                         f"{inside}/{len(held_cells)} |")
    for name, w in widths.items():  # AUROC points, hi - lo
        counts[f"median_width_{name}"] = round(float(np.median(w)), 1) if w else None
    return "\n".join(lines), counts


def _abs_rel(run: Path, split: str) -> float | None:
    path = run / "tables" / "depth.csv"
    if not path.is_file():
        return None
    df = pd.read_csv(path)
    sel = df[df["split"] == split]
    return float(sel["abs_rel"].iloc[0]) if len(sel) else None


def _run_config(run: Path) -> dict:
    """A run's config.json ({} when it has none)."""
    path = run / "config.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def _arithmetic(run: Path) -> str:
    """The CPU, the kernels torch ran and the instruction-set caps of a run (its config.json)."""
    prov = _run_config(run).get("provenance", {})
    caps = {k: v for k, v in prov.get("env", {}).items() if k in ARITHMETIC_ENV_VARS}
    facts = [f"vector sets {', '.join(prov['cpu_simd'])}" if prov.get("cpu_simd") else None,
             f"torch kernels {prov['torch_cpu_capability']}" if prov.get("torch_cpu_capability") else None,
             f"{prov['torch_threads']} torch threads" if prov.get("torch_threads") else None]
    known = ", ".join(f for f in facts if f) or "instruction sets not recorded (an older run)"
    return (f"{prov.get('cpu', '?')}; {known}; instruction-set caps: "
            + (", ".join(f"`{k}={v}`" for k, v in caps.items()) if caps else "none"))


def _family(ood_ref: str) -> str:
    """An OOD split's shift family: its name without the calibrated grade (``test_fog_s0.32`` -> ``test_fog``)."""
    return re.sub(r"_s[0-9.eE+-]+$", "", ood_ref)


def _grades_there(there: Path, ood_refs: list[str]) -> tuple[dict[str, str], list[str]]:
    """Each OOD split here -> the split of the same shift family there, and the splits there of
    families this run does not have.

    A world of its own calibrates its own grades (fog 0.26 there where 0.32 here): the cell compared
    is the family at the same grade (the +50 % Abs Rel one of Table S2), whatever its value. Its
    calibration may also pick other ``datasets corrupt`` families; those are compared with nothing.
    A run without the list (an older one) is taken to have this run's splits.
    """
    summary = there / "summary.json"
    refs = json.loads(summary.read_text()).get("ood") if summary.is_file() else None
    if refs is None:
        return {o: o for o in ood_refs}, []
    by_family = {_family(r): r for r in refs}
    ours = {_family(o) for o in ood_refs}
    return ({o: by_family[_family(o)] for o in ood_refs if _family(o) in by_family},
            [r for r in refs if _family(r) not in ours])


def machine_check(out: Path, runs: list[Path], other: Path, id_ref: str, ood_refs: list[str]) -> tuple[str, dict]:
    """Does a seed run on another machine (or arithmetic) land inside this run's intervals?

    For each seed run under ``other`` (``seed<S>``, same size) that this run also has: per OOD
    split and method, the Table S2 AUROC here and there, and whether the other machine's value
    lies inside the run interval of all seeds here and inside this seed's own image-bootstrap
    interval. Run on this run's world (``--world-dir``), the other run differs in its detectors'
    arithmetic only; run on a world of its own, in the whole pipeline's, its grades calibrated
    anew (each family is compared at the same grade; the row names both splits when they differ).
    The text says which.
    """
    pairs = [(r, other / r.name) for r in runs if (other / r.name / "tables").is_dir()]
    if not pairs:
        raise DsdError(f"{other}: no finished seed run of {', '.join(r.name for r in runs)} with tables; run "
                       f"`python -m dsdtool.reproduction --out {other} --seeds ... --run-only` on the other machine first")
    for here, there in pairs:
        sizes = [_run_config(r).get("size") for r in (here, there)]
        if sizes[0] != sizes[1]:
            raise DsdError(f"{there / 'config.json'}: size {sizes[1]!r}, but {here} ran size {sizes[0]!r}; "
                           f"compare runs of one size (rerun it there with --size {sizes[0]})")
    grades, only_there = _grades_there(pairs[0][1], ood_refs)
    lines = ["| OOD | method | " + " | ".join(f"{r.name} here, there (difference)" for r, _ in pairs)
             + " | run interval, all seeds | there inside it | there inside the seed's own interval |",
             "| --- | --- |" + " ---: |" * len(pairs) + " --- | :---: | :---: |"]
    counts = {"cells": 0, "inside_run_interval": 0, "inside_single_run_interval": 0}
    diffs: list[float] = []
    for ood in (o for o in ood_refs if o in grades):
        pooled = _measured(out / "tables", "methods", id_ref, ood)
        here = [_seed_table(r, "methods", id_ref, ood) for r, _ in pairs]
        there = [_seed_table(o, "methods", id_ref, grades[ood]) for _, o in pairs]
        if any(t is None for t in here + there) or "AUROC_lo" not in pooled:
            continue
        label = ood.split(":")[1] + ("" if grades[ood] == ood else f" (there {grades[ood].split(':')[1]})")
        for det in METHOD_ORDER:
            rh, rt, prow = [_method_row(t, det) for t in here], [_method_row(t, det) for t in there], _method_row(pooled, det)
            if prow is None or any(r is None for r in rh + rt):
                continue
            cells, run_in, own_in = [], 0, 0
            for a, b in zip(rh, rt, strict=True):
                va, vb = float(a["AUROC"]), float(b["AUROC"])
                diffs.append(abs(vb - va))
                cells.append(f"{va:.1f}, {vb:.1f} ({vb - va:+.1f})")
                run_in += bool(prow["AUROC_lo"] <= vb <= prow["AUROC_hi"])
                own_in += bool("AUROC_lo" in a and float(a["AUROC_lo"]) <= vb <= float(a["AUROC_hi"]))
            counts["cells"] += len(pairs)
            counts["inside_run_interval"] += run_in
            counts["inside_single_run_interval"] += own_in
            lines.append(f"| {label} | {METHOD_LABEL.get(det, det)} | {' | '.join(cells)} | "
                         f"[{prow['AUROC_lo']:.1f}, {prow['AUROC_hi']:.1f}] | {run_in}/{len(pairs)} | {own_in}/{len(pairs)} |")
    counts["median_abs_difference"] = round(float(np.median(diffs)), 1) if diffs else None
    counts["max_abs_difference"] = round(float(np.max(diffs)), 1) if diffs else None
    counts["regraded"] = sorted(g.split(":")[1] for o, g in grades.items() if g != o)
    counts["only_here"] = [o.split(":")[1] for o in ood_refs if o not in grades]
    counts["only_there"] = [o.split(":")[1] for o in only_there]
    return _machine_head(pairs, other, id_ref, counts) + "\n\n" + "\n".join(lines), counts


def _machine_head(pairs: list[tuple[Path, Path]], other: Path, id_ref: str, counts: dict) -> str:
    """The comparison's first paragraph: both machines, what the runs shared, which splits pair, the MDE's depth."""
    id_split = id_ref.split(":")[1]
    depth = "; ".join(f"{r.name} {_fmt(_abs_rel(r, id_split))} here, {_fmt(_abs_rel(o, id_split))} there" for r, o in pairs)
    worlds = [_world_of(r) for r in pairs[0]]
    if worlds[0] is not None and worlds[0] == worlds[1]:
        shared = (f"There the detectors ran on this run's world and MDE (`{worlds[0]}`): the differences are those of "
                  "the detectors' training and scoring alone.")
    else:
        regraded, here_only, there_only = (", ".join(f"`{s}`" for s in counts[k]) for k in ("regraded", "only_here", "only_there"))
        shared = ("There the world, the MDE and the detectors were all made anew: the differences are the whole "
                  "pipeline's" + (f", and its calibration chose other grades ({regraded}; each family is compared "
                                  "at the same grade)." if regraded else "."))
        if here_only or there_only:
            shared += (f" Its calibration picked other families: {there_only or 'none'} there, compared with "
                       f"nothing, where this run has {here_only or 'none'}.")
    return (f"Here: {_arithmetic(pairs[0][0])}. There (`{other}`): {_arithmetic(pairs[0][1])}. {shared} "
            f"The MDE's Abs Rel on `{id_split}`: {depth}.")


def _world_of(run: Path) -> str | None:
    """The world folder a run's config names (resolved), or None (the world is in the run)."""
    wd = _run_config(run).get("world_dir")
    return str(Path(wd).resolve()) if wd else None


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def depth_table(runs: list[Path]) -> str:
    frames = []
    for run in runs:
        path = run / "tables" / "depth.csv"
        if path.is_file():
            frames.append(pd.read_csv(path))
    if not frames:
        return "(no depth tables)"
    df = pd.concat(frames)
    cols = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1"]
    g = df.groupby("split", sort=False)[cols]
    mean, std = g.mean(), g.std(ddof=1).fillna(0.0)
    lines = ["| split | abs_rel | sq_rel | rmse (m) | rmse_log | a1 (%) |", "| --- |" + " ---: |" * len(cols)]
    for split in mean.index:
        lines.append(f"| {split} | " + " | ".join(
            f"{mean.loc[split, c]:.3f} ± {std.loc[split, c]:.3f}" if c != "a1" else
            f"{mean.loc[split, c]:.1f} ± {std.loc[split, c]:.1f}" for c in cols) + " |")
    return "\n".join(lines)


def stage_table(runs: list[Path]) -> str:
    from dsdtool.stages import recorded_seconds

    rows: dict[str, list[float]] = {}
    for i, run in enumerate(runs):
        for stage, seconds in recorded_seconds(run).items():
            rows.setdefault(stage, [np.nan] * len(runs))[i] = seconds
    head = [s for s in ("data", "mde", "calibrate", "tests", "corrupt", "extract", "depth", "i2i") if s in rows]
    # the scoring stages (score_<detector>; older runs: one "score"), then the pixel level and the tables
    tail = sorted(s for s in rows if s == "score" or s.startswith("score_"))
    tail += [s for s in ("uncertainty", "report") if s in rows]
    order = head + sorted(s for s in rows if s not in head and s not in tail) + tail
    lines = ["| stage | " + " | ".join(r.name for r in runs) + " |", "| --- |" + " ---: |" * len(runs)]
    totals = np.zeros(len(runs))
    for stage in order:
        vals = rows[stage]
        totals += np.nan_to_num(vals)
        lines.append(f"| {stage} | " + " | ".join("–" if np.isnan(v) else f"{v:.0f}" for v in vals) + " |")
    lines.append("| **total** | " + " | ".join(f"**{t:.0f}** ({t / 60:.1f} min)" for t in totals) + " |")
    return "\n".join(lines)


def generate(out: Path, seeds: list[int], size: str, doc: Path, *, run: bool = True, quiet: bool = True,
             compare: tuple[Path, ...] = ()) -> dict:
    """Run (or reuse) the seeds, write the runs tables and the generated block of ``doc``.

    ``compare``: folders of the same seeds run on other machines or arithmetics
    (:func:`machine_check`); a section each is added after the seed-to-seed one, and
    ``facts["machines"]`` maps each folder's name to its counts.
    """
    runs = run_seeds(out, seeds, size, quiet=quiet) if run else [out / f"seed{s}" for s in seeds]
    unfinished = [r for r in runs if not (r / "summary.json").is_file()]
    if unfinished:
        raise DsdError(f"{unfinished[0]}: no finished demo run (no summary.json); run "
                       f"`python -m dsdtool.reproduction --out {out} --seeds {','.join(map(str, seeds))} --size {size}` "
                       "without --no-run (it resumes)")
    world = [out / "world"] if (out / "world" / "stages").is_dir() else []  # bench: the shared world
    summary = json.loads((runs[0] / "summary.json").read_text())
    id_ref, ood_refs = summary["id"], summary["ood"]
    _run_tables(out / "tables", runs, id_ref, ood_refs, quiet=quiet)
    measured, facts = measured_tables(out / "tables", id_ref, ood_refs)
    spread, facts["intervals"] = interval_check(out, runs, id_ref, ood_refs)
    machines = []
    for other in compare:
        text, facts.setdefault("machines", {})[other.name] = machine_check(out, runs, other, id_ref, ood_refs)
        machines += [f"### Machine-to-machine spread against the run intervals (Table S2 AUROC, the same seed in `{other.name}`)", text]
    cfg = json.loads((runs[0] / "config.json").read_text())
    seeds_txt = ",".join(str(s) for s in seeds)
    prov = cfg.get("provenance", {})
    refs = []
    for r in runs:
        ref = json.loads((r / "summary.json").read_text()).get("reference_images_per_s") if (r / "summary.json").is_file() else None
        refs.append(f"{r.name} {' / '.join(map(str, ref))}" if ref else f"{r.name} not recorded")
    machine = (f"Machine: {prov.get('cpu', '?')} CPU, device {prov.get('device', cfg.get('device', '?'))}, torch "
               f"{prov.get('torch', '?')}, dsdtool {prov.get('dsdtool_version', '?')} (commit "
               f"{str(prov.get('git_commit', '?'))[:7]} for {runs[0].name}); bare ResNet-18 at 320x96 before / after "
               f"each run's stages, images/s: {'; '.join(refs)}. Another machine rounds differently: compare "
               "its numbers with the run intervals, not digit by digit.")
    block = "\n\n".join([
        BEGIN,
        f"Generated from `{out}` by `python -m dsdtool.reproduction --out {out} --seeds {seeds_txt} "
        f"--size {size}{''.join(f' --compare {c}' for c in compare)}` (`make reproduction`); demo config of seed {seeds[0]}: detectors "
        f"{', '.join(cfg['detectors'])}, layers {', '.join(cfg['layers'])}.",
        machine,
        "### Published (seed 000)",
        published_tables(),
        f"### Measured on the synthetic driving benchmark (`dsdtool demo --size {size}`, seeds {seeds_txt})",
        measured,
        "### The demo MDE's depth per split (no scaling; mean ± std over seeds)",
        depth_table(runs),
        "### Seed-to-seed spread against the run intervals (Table S2 AUROC, each seed held out)",
        spread,
        *machines,
        "### Stage seconds per seed" + (" (the world's stages ran once, in `world`, for every seed)" if world else ""),
        stage_table(world + runs),
        "### Facts the reading refers to (computed from the tables above)",
        "```json\n" + json.dumps(facts, indent=1) + "\n```",
        END,
    ])
    text = doc.read_text() if doc.is_file() else f"# Reproduction report\n\n{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        raise DsdError(f"{doc}: no GENERATED markers; add the lines {BEGIN!r} and {END!r} where the tables go")
    head, rest = text.split(BEGIN, 1)
    tail = rest.split(END, 1)[1]
    tmp = doc.with_suffix(".md.tmp")
    tmp.write_text(head + block + tail)
    tmp.replace(doc)
    return facts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dsdtool.reproduction", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("repro_out"), help="folder of the per-seed demo runs")
    p.add_argument("--seeds", default="0,1,2", help="comma list of seeds")
    p.add_argument("--size", default="bench", help="demo size (bench: one world shared by the seeds; tiny, small, paper)")
    p.add_argument("--doc", type=Path, default=Path("docs/reproduction.md"), help="Markdown file to update")
    p.add_argument("--no-run", action="store_true", help="only rebuild the tables and the doc from finished runs")
    p.add_argument("--run-only", action="store_true",
                   help="only run the seeds' demos (a second machine's runs for --compare; one seed is enough)")
    p.add_argument("--compare", type=Path, action="append", default=[],
                   help="folder of the same seeds run on another machine or arithmetic (its --out): its Table S2 "
                        "AUROCs are set against this run's intervals in the doc (repeat it for several)")
    p.add_argument("--arithmetic", choices=sorted(ARITHMETICS), default="native",
                   help="run with another CPU's kernels: avx = the oneDNN, MKL, numpy and OpenBLAS kernels of a CPU "
                        "without AVX2 and FMA; avx-aten = those and ATen's default loops too, as on such a CPU (about "
                        "2x slower again). The command re-executes itself with the variables that cap them; each "
                        "config.json records them")
    p.add_argument("--detectors", default=None,
                   help="with --run-only: a comma list of the demo's detectors to run (default: all); e.g. the one "
                        "detector a second arithmetic is for")
    p.add_argument("--world-dir", type=Path, default=None,
                   help="with --run-only at the bench size: run the seeds on this finished world (another run's "
                        "OUT/world) instead of making one in OUT/world, so that only the detectors' arithmetic differs")
    a = p.parse_args(argv)
    caps = ARITHMETICS[a.arithmetic]
    if any(os.environ.get(k) != v for k, v in caps.items()):  # before torch and numpy load their kernels
        args = sys.argv[1:] if argv is None else list(argv)
        os.execvpe(sys.executable, [sys.executable, "-m", "dsdtool.reproduction", *args], {**os.environ, **caps})
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if caps:
        log.info("arithmetic %s: %s", a.arithmetic, " ".join(f"{k}={v}" for k, v in caps.items()))
    try:
        seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
        if a.world_dir is not None and not (a.world_dir / "stages").is_dir():
            raise DsdError(f"--world-dir {a.world_dir}: no world there (no stages/); give the --out/world of a bench run")
        if a.detectors and not a.run_only:
            raise DsdError("--detectors: only with --run-only (the report compares the demo's whole set)")
        if a.run_only:
            detectors = tuple(d.strip() for d in a.detectors.split(",") if d.strip()) if a.detectors else None
            runs = run_seeds(a.out, seeds, a.size, quiet=False, world_dir=a.world_dir, detectors=detectors)
            log.info("ran %s; from another machine, pass this --out to the first one's reproduction as `--compare %s`", ", ".join(map(str, runs)), a.out)
            return 0
        facts = generate(a.out, seeds, a.size, a.doc, run=not a.no_run, compare=tuple(a.compare))
    except (DsdError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    log.info("facts: %s", json.dumps(facts))
    log.info("updated %s", a.doc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
