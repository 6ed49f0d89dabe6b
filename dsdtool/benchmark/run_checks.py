"""Is another run inside the run interval? The seed-to-seed and machine-to-machine checks.

A run is one ``dsdtool demo`` seed folder (``seed<S>``: its scores, tables and config.json).
:func:`interval_check` holds each seed out and asks whether its Table S2 AUROCs fall inside the
run interval of the others (``report tables --runs``); :func:`machine_check` asks the same of a
seed run on another machine or arithmetic. Runs on worlds of their own graded each shift family
anew: :func:`pooled_splits` pairs them family by family (docs/reproduction.md).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd

from dsdtool.core.config import parse_split_ref
from dsdtool.core.errors import DsdError
from dsdtool.core.provenance import ARITHMETIC_ENV_VARS
from dsdtool.report.columns import METHOD_ORDER
from dsdtool.report.tables import pair_name

# The paper's Table S2 methods: [29] Poggi et al. (self-teaching) = ts, [35] likelihood regret =
# lr, [32] SSD = ssd, [33] Self-Oracle VAE = vae, Ours = i2i at X3.
METHOD_LABEL = {"ts": "ts ([29])", "lr": "lr ([35])", "ssd": "ssd ([32])", "vae": "vae ([33])", "i2i": "i2i X3 (Ours)"}
# Variants shown on a line of their own below the paper's rows, not as the paper's score of that
# method: detector -> (variant, label). The paper's row is the detector's other variant.
BESIDE_PAPER = {"lr": ("nll", "lr (nll, no regret)"), "ts": ("sigma-rel", "ts (sigma-rel, scale-free)")}



def folder_label(path) -> str:
    """How a generated page names a run folder: relative to the working directory when it lies
    below it, else by its name (never one machine's absolute path)."""
    path = Path(path)
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return path.name

def measured_table(tables: Path, kind: str, id_ref: str, ood_ref: str) -> pd.DataFrame:
    name = f"ood_{kind}__{pair_name(tuple(id_ref.split(':')), tuple(ood_ref.split(':')))}.csv"
    path = tables / name
    if not path.is_file():
        raise DsdError(f"{path}: missing; run `report tables --runs ...` first (the reproduction does)")
    return pd.read_csv(path)


def _seed_table(run: Path, kind: str, id_ref: str, ood_ref: str) -> pd.DataFrame | None:
    path = run / "tables" / f"ood_{kind}__{pair_name(tuple(id_ref.split(':')), tuple(ood_ref.split(':')))}.csv"
    return pd.read_csv(path) if path.is_file() else None


def _method_row(table: pd.DataFrame, det: str):
    sel = table[(table["detector"] == det) & (table["variant"] != BESIDE_PAPER.get(det, ("",))[0])]
    return sel.iloc[0] if len(sel) else None


def run_tables(out: Path, runs: list[Path], id_ref: str, ood_refs: list[str], quiet: bool = True,
                names: Names | None = None) -> None:
    """``report tables --runs`` over ``runs`` into ``out`` (mean ± std and the run interval).

    ``names``: each run's split of every OOD split (:func:`pooled_splits`), for runs on worlds
    that graded a family differently; the files are named by ``ood_refs``.
    """
    from dsdtool.report.tables import ReportTablesConfig, write_tables

    run_ood = tuple(tuple(parse_split_ref(names[r.name][o], "--run-ood") for o in ood_refs) for r in runs) if names else ()
    if all(refs == run_ood[0] for refs in run_ood):
        run_ood = ()  # one world, or worlds that agree: the plain --runs tables
    write_tables(ReportTablesConfig(
        out=out, runs=tuple(r / "scores.csv" for r in runs), id_ref=parse_split_ref(id_ref, "--id"),
        ood_refs=tuple(parse_split_ref(o, "--ood") for o in ood_refs), run_ood=run_ood, layer=3), quiet=quiet)


# run name -> {OOD split of the first run -> that run's split of the same family, at its world's grade}
Names = dict[str, dict[str, str]]


def pooled_splits(runs: list[Path]) -> tuple[str, list[str], Names, list[str]]:
    """The ID split, the OOD splits the runs pool, each run's name for them, and the families left out.

    Runs on one world share their split names. Runs on worlds of their own (``--own-worlds``)
    each calibrated their grades (``test_fog_s0.32`` in one, ``test_fog_s0.26`` in another): a
    family is pooled at the Table S2 grade of each world (each run's summary.json lists them),
    named by the first run's split. A family that some world's calibration did not pick (the
    corrupt families are the two nearest their targets there) is left out, and named.
    """
    summaries = [json.loads((r / "summary.json").read_text()) for r in runs]
    ids = {s["id"] for s in summaries}
    if len(ids) > 1:
        raise DsdError(f"{runs[0] / 'summary.json'}: ID split {summaries[0]['id']} where another run has "
                       f"{sorted(ids - {summaries[0]['id']})[0]}; pool runs of one benchmark")
    by_family = [{family(o): o for o in s["ood"]} for s in summaries]
    common = [f for f in by_family[0] if all(f in b for b in by_family)]
    ood_refs = [by_family[0][f] for f in common]
    names = {r.name: {by_family[0][f]: b[f] for f in common} for r, b in zip(runs, by_family, strict=True)}
    left_out = sorted({f.split(":")[1] for b in by_family for f in b} - {f.split(":")[1] for f in common})
    return summaries[0]["id"], ood_refs, names, left_out


def _label(ood: str, names: Names) -> str:
    """An OOD split's row label: its split, or its family at each run's grade (in run order) where they differ."""
    splits = [n[ood].split(":")[1] for n in names.values()] if names else [ood.split(":")[1]]
    if len(set(splits)) == 1:
        return splits[0]
    fam = family(splits[0])
    return f"{fam} at " + " / ".join(x[len(fam):].lstrip("_") for x in splits)


def interval_check(out: Path, runs: list[Path], id_ref: str, ood_refs: list[str],
                   names: Names | None = None) -> tuple[str, dict]:
    """Does another seed's Table S2 AUROC fall inside the run interval of the other seeds?

    Per (OOD split, method) and per seed S: the run interval of every seed but S (the prediction
    interval for another run, ``report tables --runs``) and S's own AUROC. Held out, because the
    interval is a claim about a run it was not computed from. Also counted: every seed inside
    the interval of all seeds, and inside every other seed's own image-bootstrap interval (what
    one run's table claims). ``names``: each run's split of each OOD split (runs on worlds of
    their own, :func:`pooled_splits`). Returns the Markdown table and the counts.
    """
    names = names or {r.name: {o: o for o in ood_refs} for r in runs}
    held = {}
    for run in runs:
        others = [r for r in runs if r != run]
        folder = out / "tables_heldout" / f"without_{run.name}"
        if len(others) >= 2:
            run_tables(folder, others, id_ref, ood_refs, names=names)
            held[run.name] = lambda ood, folder=folder: measured_table(folder, "methods", id_ref, ood)
        elif others:  # two seeds: the other one's own bootstrap interval
            held[run.name] = lambda ood, other=others[0]: _seed_table(other, "methods", id_ref, names[other.name][ood])
    lines = ["| OOD | method | AUROC per seed | run interval, all seeds | each seed held out: interval of the others | held-out seeds inside |",
             "| --- | --- | --- | --- | --- | :---: |"]
    counts = {"cells": 0, "heldout_checks": 0, "heldout_inside": 0, "cells_all_seeds_inside_all_seeds_interval": 0,
              "cells_all_seeds_inside_every_single_run_interval": 0}
    widths: dict[str, list[float]] = {"all_seeds": [], "heldout": [], "single_run": []}
    for ood in ood_refs:
        pooled = measured_table(out / "tables", "methods", id_ref, ood)
        tables = [_seed_table(r, "methods", id_ref, names[r.name][ood]) for r in runs]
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
            lines.append(f"| {_label(ood, names)} | {METHOD_LABEL.get(det, det)} | {', '.join(f'{v:.1f}' for v in vals)} | "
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


def family(ood_ref: str) -> str:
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
    by_family = {family(r): r for r in refs}
    ours = {family(o) for o in ood_refs}
    return ({o: by_family[family(o)] for o in ood_refs if family(o) in by_family},
            [r for r in refs if family(r) not in ours])


def compare_pairs(runs: list[Path], other: Path) -> list[tuple[Path, Path]]:
    """(seed run here, the same seed's run under ``other``) for each seed ``other`` has finished;
    raises DsdError when it has none, or one of another size (checked before any table is made)."""
    pairs = [(r, other / r.name) for r in runs if (other / r.name / "tables").is_dir()]
    if not pairs:
        raise DsdError(f"{other}: no finished seed run of {', '.join(r.name for r in runs)} with tables; run "
                       f"`python -m dsdtool.benchmark.reproduction --out {other} --seeds ... --run-only` on the other machine first")
    for here, there in pairs:
        sizes = [_run_config(r).get("size") for r in (here, there)]
        if sizes[0] != sizes[1]:
            raise DsdError(f"{there / 'config.json'}: size {sizes[1]!r}, but {here} ran size {sizes[0]!r}; "
                           f"compare runs of one size (rerun it there with --size {sizes[0]})")
    return pairs


def machine_check(out: Path, runs: list[Path], other: Path, id_ref: str, ood_refs: list[str],
                  names: Names | None = None) -> tuple[str, dict]:
    """Does a seed run on another machine (or arithmetic) land inside this run's intervals?

    For each seed run under ``other`` (``seed<S>``, same size) that this run also has: per OOD
    split and method, the Table S2 AUROC here and there, and whether the other machine's value
    lies inside the run interval of all seeds here and inside this seed's own image-bootstrap
    interval. Run on this run's world (``--world-dir``), the other run differs in its detectors'
    arithmetic only; run on a world of its own, in the whole pipeline's, its grades calibrated
    anew (each family is compared at the same grade; the row names both splits when they differ).
    The text says which. ``names``: each run's split of each OOD split (:func:`pooled_splits`).
    """
    names = names or {r.name: {o: o for o in ood_refs} for r in runs}
    pairs = compare_pairs(runs, other)
    here0 = [names[pairs[0][0].name][o] for o in ood_refs]  # the first pair's splits here
    grades0, only_there = _grades_there(pairs[0][1], here0)
    grades = {o: grades0[h] for o, h in zip(ood_refs, here0, strict=True) if h in grades0}
    lines = ["| OOD | method | " + " | ".join(f"{r.name} here, there (difference)" for r, _ in pairs)
             + " | run interval, all seeds | there inside it | there inside the seed's own interval |",
             "| --- | --- |" + " ---: |" * len(pairs) + " --- | :---: | :---: |"]
    counts = {"cells": 0, "inside_run_interval": 0, "inside_single_run_interval": 0}
    diffs: list[float] = []
    for ood in (o for o in ood_refs if o in grades):
        pooled = measured_table(out / "tables", "methods", id_ref, ood)
        here = [_seed_table(r, "methods", id_ref, names[r.name][ood]) for r, _ in pairs]
        there = [_seed_table(o, "methods", id_ref, grades[ood]) for _, o in pairs]
        if any(t is None for t in here + there) or "AUROC_lo" not in pooled:
            continue
        mine = names[pairs[0][0].name][ood]
        label = mine.split(":")[1] + ("" if grades[ood] == mine else f" (there {grades[ood].split(':')[1]})")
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
    counts["regraded"] = sorted(g.split(":")[1] for o, g in grades.items() if g != names[pairs[0][0].name][o])
    counts["only_here"] = [names[pairs[0][0].name][o].split(":")[1] for o in ood_refs if o not in grades]
    counts["only_there"] = [o.split(":")[1] for o in only_there]
    return _machine_head(pairs, other, id_ref, counts) + "\n\n" + "\n".join(lines), counts


def _machine_head(pairs: list[tuple[Path, Path]], other: Path, id_ref: str, counts: dict) -> str:
    """The comparison's first paragraph: both machines, what the runs shared, which splits pair, the MDE's depth."""
    id_split = id_ref.split(":")[1]
    depth = "; ".join(f"{r.name} {_fmt(_abs_rel(r, id_split))} here, {_fmt(_abs_rel(o, id_split))} there" for r, o in pairs)
    worlds = [world_of(r) for r in pairs[0]]
    if worlds[0] is not None and worlds[0] == worlds[1]:
        shared = (f"There the detectors ran on this run's world and MDE (`{folder_label(worlds[0])}`): the differences are those of "
                  "the detectors' training and scoring alone.")
    else:
        regraded, here_only, there_only = (", ".join(f"`{s}`" for s in counts[k]) for k in ("regraded", "only_here", "only_there"))
        shared = ("There the world, the MDE and the detectors were all made anew: the differences are the whole "
                  "pipeline's" + (f", and its calibration chose other grades ({regraded}; each family is compared "
                                  "at the same grade)." if regraded else "."))
        if here_only or there_only:
            shared += (f" Its calibration picked other families: {there_only or 'none'} there, compared with "
                       f"nothing, where this run has {here_only or 'none'}.")
    return (f"Here: {_arithmetic(pairs[0][0])}. There (`{folder_label(other)}`): {_arithmetic(pairs[0][1])}. {shared} "
            f"The MDE's Abs Rel on `{id_split}`: {depth}.")


def world_of(run: Path) -> str | None:
    """The world folder a run's config names (resolved), or None (the world is in the run)."""
    wd = _run_config(run).get("world_dir")
    return str(Path(wd).resolve()) if wd else None


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"
