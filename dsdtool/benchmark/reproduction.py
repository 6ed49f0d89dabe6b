"""The reproduction report: the paper's Tables S1/S2 beside the demo's, over several seeds.

``python -m dsdtool.benchmark.reproduction --out repro --seeds 0,1,2`` (``make reproduction``)
runs ``dsdtool demo`` once per seed (each run resumes), computes the per-layer and per-method
tables as mean ± sample std over the runs (``report tables --runs``), and rewrites the block
between the GENERATED markers of ``docs/reproduction.md``; the prose outside the markers (the
reading of the numbers) is kept. ``--compare OTHER`` adds the machine-to-machine check: the same
seeds run elsewhere (``--run-only`` on another machine, or here under ``--arithmetic avx``) set
against this run's intervals. ``--own-worlds`` gives each seed a world of its own, so the
intervals cover the world and the MDE too (``make reproduction-worlds``; the checks are
:mod:`dsdtool.benchmark.run_checks`). Nothing here is typed in by hand except the published tables,
transcribed from the paper (its text extraction loses the Cityscapes X4 row of Table S1,
marked "n/a").
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from dsdtool.benchmark.measurements import write_section
from dsdtool.benchmark.repro_field import leaderboard_block, risk_block
from dsdtool.benchmark.run_checks import (
    BESIDE_PAPER,
    METHOD_LABEL,
    compare_pairs,
    family,
    folder_label,
    interval_check,
    machine_check,
    measured_table,
    pooled_splits,
    run_tables,
    world_of,
)
from dsdtool.core.errors import DsdError
from dsdtool.core.outputs import atomic_write_text
from dsdtool.core.provenance import ARITHMETICS
from dsdtool.report.columns import LOWER_IS_BETTER, METHOD_ORDER, OOD_COLUMNS
from dsdtool.report.criteria import UNMET_MARK
from dsdtool.report.markdown import best_marks, markdown_grid, wrap_mark

log = logging.getLogger(__name__)

BEGIN = "<!-- BEGIN GENERATED: python -m dsdtool.benchmark.reproduction -->"
END = "<!-- END GENERATED -->"
METRICS = OOD_COLUMNS

# The paper (KITTI RAW as D_in), values in %: FPR, DTERR, AUROC, AUIN, AUOUT.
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
        "X4": None,  # not legible in the paper's text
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


def run_seeds(out: Path, seeds: list[int], size: str, world: str = "driving", quiet: bool = True,
              world_dir: Path | None = None, detectors: tuple[str, ...] | None = None,
              own_worlds: bool = False, mde_arch: str = "resnet") -> list[Path]:
    """One demo per seed under ``out/seed<S>`` (each resumes); returns the run folders.

    bench: one world and MDE (world seed 0) shared by the seeds, which vary the detectors only,
    in ``world_dir`` (default ``out/world``); with ``own_worlds``, each seed makes its own world,
    MDE and calibration (world seed = the seed) in ``out/world<S>``, so the seeds vary all of it.
    ``detectors``: a subset of the demo's (None: all); each detector's fit and scores depend on
    its own seed only, not on which others ran. ``mde_arch``: the depth network
    (``train-mde --arch``).
    """
    from dsdtool.benchmark.demo import DemoConfig, run_demo

    if own_worlds and (size != "bench" or world_dir is not None):
        raise DsdError("--own-worlds: only at the bench size and without --world-dir (each seed makes its own world)")
    runs = []
    for s in seeds:
        opts: dict = {}
        if own_worlds:
            opts = {"world_dir": out / f"world{s}", "world_seed": s}
        elif size == "bench":
            opts = {"world_dir": world_dir or out / "world", "world_seed": 0}
        if detectors:
            opts["detectors"] = tuple(detectors)
        if mde_arch != "resnet":
            opts["mde_arch"] = mde_arch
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
            parts.append(f"**{title}, the paper: D_in KITTI RAW, D_out {ood}**\n\n"
                         + _grid(labels, cells))
    return "\n\n".join(parts)


def _bounds(rows) -> list[list[tuple[float, float]]] | None:
    """Each row's (lo, hi) per metric, or None when the tables carry no interval."""
    rows = [r for _, r in rows]
    if not rows or f"{METRICS[0]}_lo" not in rows[0]:
        return None
    return [[(float(r[f"{m}_lo"]), float(r[f"{m}_hi"])) for m in METRICS] for r in rows]


def _marked(label: str, row) -> str:
    """A row label with ``†`` where a seed's model missed its criterion (the table's ``criterion_met``)."""
    return f"{label} {UNMET_MARK}" if str(row.get("criterion_met", "")).strip().lower() == "false" else label


def measured_tables(tables: Path, id_ref: str, ood_refs: list[str], *, one_run: bool = False) -> tuple[str, dict]:
    """Markdown of the measured mean ± std tables and the facts the reading refers to.

    ``one_run``: ``tables`` are one run's own (report tables of one scores file): each cell is
    its value with its bootstrap 95 % interval over the test images, no std.
    """
    parts, facts = [], {}
    for ood in ood_refs:
        lt = measured_table(tables, "layers", id_ref, ood)
        mt = measured_table(tables, "methods", id_ref, ood)
        n_runs = int(mt["n_runs"].iloc[0]) if "n_runs" in mt else 1
        shown = str(mt["ood"].iloc[0]) if "ood" in mt else ood  # each world's grade of the family, when they differ
        stds = None if one_run else [[float(r.get(f"{m}_std", 0.0)) for m in METRICS] for _, r in lt.iterrows()]
        how = ("value [95 % bootstrap interval over the test images] of one seed" if one_run else
               f"mean ± std [95 % run interval] over {n_runs} seeds")
        parts.append(f"**Per layer (i2i, mean aggregate): ID {id_ref}, OOD {shown}** — {how}, "
                     f"n_id = {int(lt['n_id'].iloc[0])}, n_ood = {int(lt['n_ood'].iloc[0])} per seed\n\n"
                     + _grid([_marked(r["row"], r) for _, r in lt.iterrows()],
                             [[float(r[m]) for m in METRICS] for _, r in lt.iterrows()], stds, _bounds(lt.iterrows())))
        rows = []
        for det in METHOD_ORDER:
            sel = mt[(mt["detector"] == det) & (mt["variant"] != BESIDE_PAPER.get(det, ("",))[0])]
            if len(sel):
                rows.append((det, sel.iloc[0]))
        others = mt[~mt["detector"].isin(METHOD_ORDER)]
        rows += [(f"{r['detector']} ({r['variant']})", r) for _, r in others.iterrows()]
        for det, (variant, label) in BESIDE_PAPER.items():
            sel = mt[(mt["detector"] == det) & (mt["variant"] == variant)]
            if len(sel):
                rows.append((label, sel.iloc[0]))
        labels = [_marked(METHOD_LABEL.get(k, k), r) for k, r in rows]
        parts.append(f"**Per method: ID {id_ref}, OOD {shown}** — {how}\n\n"
                     + _grid(labels, [[float(r[m]) for m in METRICS] for _, r in rows],
                             None if one_run else [[float(r.get(f"{m}_std", 0.0)) for m in METRICS] for _, r in rows],
                             _bounds(rows))
                     + (f"\n\n{UNMET_MARK} the model of at least one seed missed its training criterion (that seed's "
                        "tables.md names the criterion and the measured value)" if any(UNMET_MARK in x for x in labels) else ""))
        paper_rows = {k: r for k, r in rows if k in METHOD_ORDER}
        base = {k: r for k, r in paper_rows.items() if k != "i2i"}
        best_base = min(base, key=lambda k: base[k]["FPR"]) if base else None
        facts[ood] = {
            "best_layer_auroc": str(lt.loc[lt["AUROC"].idxmax(), "row"]),
            "best_layer_fpr": str(lt.loc[lt["FPR"].idxmin(), "row"]),
            "x3_auroc": float(lt.loc[lt["row"] == "X3", "AUROC"].iloc[0]) if (lt["row"] == "X3").any() else None,
            "i2i_auroc": float(paper_rows["i2i"]["AUROC"]) if "i2i" in paper_rows else None,
            "i2i_fpr": float(paper_rows["i2i"]["FPR"]) if "i2i" in paper_rows else None,
            "best_baseline_by_fpr": best_base,
            "best_baseline_fpr": float(base[best_base]["FPR"]) if best_base else None,
            "best_baseline_auroc": max((float(r["AUROC"]) for r in base.values()), default=None),
            "i2i_beats_all_baselines_auroc": bool("i2i" in paper_rows and all(
                float(paper_rows["i2i"]["AUROC"]) > float(r["AUROC"]) for r in base.values())),
        }
    return "\n\n".join(parts), facts


def _worlds(out: Path, runs: list[Path]) -> tuple[list[Path], list[str], str]:
    """The world folders of the runs (one shared, one per seed, or none: in the runs), their
    labels in the stage table, and a sentence on what the seeds vary."""
    dirs = [world_of(r) for r in runs]
    if None not in dirs and len(set(dirs)) == len(runs) > 1:
        return ([Path(d) for d in dirs], [f"world of {r.name}" for r in runs],
                "Each seed made its own world, MDE and calibration (world seed = the seed): the seeds vary all of "
                "them, so the run intervals cover another world as well as other detector seeds.")
    if None not in dirs and len(set(dirs)) == 1 and (Path(dirs[0]) / "stages").is_dir():
        return ([Path(dirs[0])], ["world"], "One world and MDE (world seed 0) is shared by the seeds, which vary "
                "the detectors only: the run intervals cover other detector seeds, not another world.")
    legacy = out / "world"  # an older run's config without world_dir
    if (legacy / "stages").is_dir():
        return [legacy], ["world"], "One world and MDE is shared by the seeds, which vary the detectors only."
    return [], [], "Each seed's run holds its own world (the world seed is the seed)."


def depth_table(runs: list[Path]) -> str:
    """The MDE's depth metrics per split, mean ± std over the runs.

    Runs on worlds of their own graded each family anew: a row is then a family's k-th grade
    (the +25 / +50 / +100 % targets, in each world's order), and names each world's split.
    """
    frames = []
    for run in runs:
        path = run / "tables" / "depth.csv"
        if path.is_file():
            frames.append(pd.read_csv(path))
    if not frames:
        return "(no depth tables)"
    if any(list(f["split"]) != list(frames[0]["split"]) for f in frames):
        for f in frames:  # the k-th split of each family, in the world's order
            fam = f["split"].map(family)
            grade = fam.groupby(fam).cumcount() + 1
            f["split"] = [s if s == fm else f"{fm} grade {g}" for s, fm, g in zip(f["split"], fam, grade, strict=True)]
    df = pd.concat(frames)
    cols = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1"]
    g = df.groupby("split", sort=False)[cols]
    mean, std, n = g.mean(), g.std(ddof=1).fillna(0.0), g.size()
    lines = ["| split | abs_rel | sq_rel | rmse (m) | rmse_log | a1 (%) |", "| --- |" + " ---: |" * len(cols)]
    digits = {c: 1 if c == "a1" else 3 for c in cols}
    for split in mean.index:
        label = split if n[split] == len(frames) else f"{split} ({n[split]} of {len(frames)} worlds)"
        lines.append(f"| {label} | " + " | ".join(
            f"{mean.loc[split, c]:.{digits[c]}f}" + (f" ± {std.loc[split, c]:.{digits[c]}f}" if n[split] > 1 else "")
            for c in cols) + " |")
    return "\n".join(lines)


def stage_table(runs: list[Path], labels: list[str] | None = None) -> str:
    """Each stage's recorded seconds per folder (a world's or a seed's), and the totals."""
    from dsdtool.benchmark.stages import recorded_seconds

    rows: dict[str, list[float]] = {}
    for i, run in enumerate(runs):
        for stage, seconds in recorded_seconds(run).items():
            rows.setdefault(stage, [np.nan] * len(runs))[i] = seconds
    head = [s for s in ("data", "mde", "calibrate", "tests", "corrupt", "extract", "depth", "i2i") if s in rows]
    # the scoring stages (score_<detector>; older runs: one "score"), then the pixel level and the tables
    tail = sorted(s for s in rows if s == "score" or s.startswith("score_"))
    tail += [s for s in ("uncertainty", "report") if s in rows]
    order = head + sorted(s for s in rows if s not in head and s not in tail) + tail
    lines = ["| stage | " + " | ".join(labels or [r.name for r in runs]) + " |", "| --- |" + " ---: |" * len(runs)]
    totals = np.zeros(len(runs))
    for stage in order:
        vals = rows[stage]
        totals += np.nan_to_num(vals)
        lines.append(f"| {stage} | " + " | ".join("–" if np.isnan(v) else f"{v:.0f}" for v in vals) + " |")
    lines.append("| **total** | " + " | ".join(f"**{t:.0f}** ({t / 60:.1f} min)" for t in totals) + " |")
    return "\n".join(lines)


def i2i_preset_text(run: Path) -> str:
    """``", the I2I at ngf 32, 3 epochs (1 decaying)"`` from a run's ``preset.json`` ('' without one)."""
    path = Path(run) / "preset.json"
    i2i = json.loads(path.read_text()).get("i2i", {}) if path.is_file() else {}
    if "ngf" not in i2i:
        return ""
    epochs = i2i.get("epochs", "?")
    decay = f" ({i2i['decay_epochs']} decaying)" if i2i.get("decay_epochs") else ""
    return f", the I2I at ngf {i2i['ngf']}, {epochs} epoch{'' if epochs == 1 else 's'}{decay}"


def check_finished(runs: list[Path], out: Path, seeds: list[int], size: str, extra: str = "") -> None:
    """DsdError naming the first run without a summary.json and the command that finishes it."""
    unfinished = [r for r in runs if not (r / "summary.json").is_file()]
    if unfinished:
        raise DsdError(f"{unfinished[0]}: no finished demo run (no summary.json); run "
                       f"`python -m dsdtool.benchmark.reproduction --out {out} --seeds {','.join(map(str, seeds))} --size {size}"
                       f"{extra}` without --no-run (it resumes)")


def machine_line(runs: list[Path]) -> tuple[str, list[str]]:
    """The sentence naming the machine the runs ran on, and each run's reference speeds."""
    cfg = json.loads((runs[0] / "config.json").read_text())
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
    return machine, refs


def generate_arch(out: Path, seeds: list[int], size: str, doc: Path, arch: str, *, run: bool = True,
                  quiet: bool = True) -> dict:
    """Run (or reuse) the seeds with ``arch`` as the depth network and write its own block of ``doc``
    (:mod:`dsdtool.benchmark.second_family`), beside the ResNet block."""
    from dsdtool.benchmark import second_family

    runs = run_seeds(out, seeds, size, quiet=quiet, mde_arch=arch) if run else [out / f"seed{s}" for s in seeds]
    check_finished(runs, out, seeds, size, f" --mde-arch {arch}")
    second_family.check_runs(runs, arch)
    worlds, world_labels, _ = _worlds(out, runs)
    # the stages from the MDE on keep their markers under <world>/<arch> (the data's under <world>)
    arch_worlds = [w / arch for w in worlds if (w / arch / "stages").is_dir()]
    worlds, world_labels = worlds + arch_worlds, world_labels + [f"{lbl} ({arch})" for lbl in world_labels[:len(arch_worlds)]]
    id_ref, ood_refs, names, _ = pooled_splits(runs)
    if len(runs) > 1:
        run_tables(out / "tables", runs, id_ref, ood_refs, quiet=quiet, names=names)
        measured, facts = measured_tables(out / "tables", id_ref, ood_refs)
    else:  # one seed: its own tables, with their bootstrap intervals
        measured, facts = measured_tables(runs[0] / "tables", id_ref, ood_refs, one_run=True)
    machine, refs = machine_line(runs)
    labels = {v: k for k, v in METHOD_LABEL.items()}
    stages = stage_table(worlds + runs, world_labels + [r.name for r in runs])
    cmp = second_family.write_block(doc, arch, out=out, runs=runs, seeds_txt=",".join(map(str, seeds)), size=size,
                                    measured=measured, vit_facts=facts, depth=depth_table(runs),
                                    risk=risk_block(runs, id_ref, ood_refs, names), leaderboard=leaderboard_block(runs),
                                    stages=stages, machine=machine, main_markers=(BEGIN, END), labels=labels)
    write_section(doc.with_name("measurements.md"), f"{doc.stem}-{arch}", stages,
                  reference="bare ResNet-18 at 320x96 before / after each run's stages, images/s: " + "; ".join(refs),
                  source=f"`python -m dsdtool.benchmark.reproduction --out {out} --mde-arch {arch}`",
                  title=f"Stage seconds of the {arch} runs behind {doc.name}")
    return {"comparison": cmp, "tables": facts}


def _doc_text(doc: Path) -> str:
    """The text of ``doc`` (a new page with the markers where there is none); DsdError without its markers."""
    text = doc.read_text() if doc.is_file() else f"# Reproduction report\n\n{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        raise DsdError(f"{doc}: no GENERATED markers; add the lines {BEGIN!r} and {END!r} where the tables go")
    return text


def generate(out: Path, seeds: list[int], size: str, doc: Path, *, run: bool = True, quiet: bool = True,
             compare: tuple[Path, ...] = (), own_worlds: bool = False) -> dict:
    """Run (or reuse) the seeds, write the runs tables and the generated block of ``doc``.

    ``own_worlds``: each seed runs on a world of its own (:func:`run_seeds`); finished runs
    are read as they are, whichever way they ran (their config.json says).

    ``compare``: folders of the same seeds run on other machines or arithmetics
    (:func:`machine_check`); a section each is added after the seed-to-seed one, and
    ``facts["machines"]`` maps each folder's name to its counts.
    """
    _doc_text(doc)  # a doc without the markers fails before any run or table
    runs = run_seeds(out, seeds, size, quiet=quiet, own_worlds=own_worlds) if run else [out / f"seed{s}" for s in seeds]
    check_finished(runs, out, seeds, size, " --own-worlds" if own_worlds else "")
    for other in compare:  # a folder without the seeds, or of another size, fails before the tables are made
        compare_pairs(runs, other)
    worlds, world_labels, varied = _worlds(out, runs)
    id_ref, ood_refs, names, left_out = pooled_splits(runs)
    run_tables(out / "tables", runs, id_ref, ood_refs, quiet=quiet, names=names)
    measured, facts = measured_tables(out / "tables", id_ref, ood_refs)
    if left_out:
        varied += (f" Families some world's calibration did not pick, left out of the pooled tables: "
                   f"{', '.join(f'`{f}`' for f in left_out)}.")
        facts["families_not_in_every_world"] = left_out
    spread, facts["intervals"] = interval_check(out, runs, id_ref, ood_refs, names)
    machines = []
    for other in compare:
        text, facts.setdefault("machines", {})[other.name] = machine_check(out, runs, other, id_ref, ood_refs, names)
        machines += [f"### Machine-to-machine spread against the run intervals (Table S2 AUROC, the same seed in `{other.name}`)", text]
    cfg = json.loads((runs[0] / "config.json").read_text())
    seeds_txt = ",".join(str(s) for s in seeds)
    prov = cfg.get("provenance", {})
    machine, refs = machine_line(runs)
    block = "\n\n".join([
        BEGIN,
        f"Generated from `{folder_label(out)}` by `python -m dsdtool.benchmark.reproduction --out {folder_label(out)} "
        f"--seeds {seeds_txt} --size {size}{' --own-worlds' if own_worlds else ''}"
        f"{''.join(f' --compare {folder_label(c)}' for c in compare)}` "
        f"(`make reproduction{'-worlds' if own_worlds else ''}`); demo config of seed {seeds[0]}: detectors "
        f"{', '.join(cfg['detectors'])}, layers {', '.join(cfg['layers'])}{i2i_preset_text(runs[0])}. {varied}",
        machine,
        "### Published (the paper)",
        published_tables(),
        f"### Measured on the synthetic driving benchmark (`dsdtool demo --size {size}`, seeds {seeds_txt})",
        measured,
        "### The demo MDE's depth per split (no scaling; mean ± std over seeds)",
        depth_table(runs),
        "### Do the scores flag bad depth? Risk-coverage against each image's Abs Rel (mean ± std over seeds)",
        risk_block(runs, id_ref, ood_refs, names),
        "### Leaderboard in OpenOOD's shape (near / covariate groups; mean ± std over seeds)",
        leaderboard_block(runs),
        "### Seed-to-seed spread against the run intervals (Table S2 AUROC, each seed held out)",
        spread,
        *machines,
        "### Stage seconds per seed" + (" (the world's stages ran once, in `world`, for every seed)"
                                        if len(worlds) == 1 else " (each seed's world first)" if worlds else ""),
        stage_table(worlds + runs, world_labels + [r.name for r in runs]),
        "### Facts the reading refers to (computed from the tables above)",
        "```json\n" + json.dumps(facts, indent=1) + "\n```",
        END,
    ])
    head, rest = _doc_text(doc).split(BEGIN, 1)
    tail = rest.split(END, 1)[1]
    atomic_write_text(doc, head + block + tail)
    write_section(doc.with_name("measurements.md"), doc.stem, stage_table(worlds + runs, world_labels + [r.name for r in runs]),
                  reference="bare ResNet-18 at 320x96 before / after each run's stages, images/s: " + "; ".join(refs),
                  cpu=prov.get("cpu"), source=f"`python -m dsdtool.benchmark.reproduction --out {out}`",
                  title=f"Stage seconds of the runs behind {doc.name}")
    return facts


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m dsdtool.benchmark.reproduction`` (what :func:`main` parses)."""
    p = argparse.ArgumentParser(prog="python -m dsdtool.benchmark.reproduction", description=__doc__.split("\n\n")[0])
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
    p.add_argument("--own-worlds", action="store_true",
                   help="at the bench size: each seed makes its own world, MDE and calibration (world seed = the seed, "
                        "in OUT/world<S>), so the run intervals cover another world too (about 13 more minutes per "
                        "seed); each family is pooled at the grade its world chose")
    p.add_argument("--mde-arch", default="resnet",
                   help="the depth network of the runs (train-mde --arch): resnet (the ResNet block of the doc) or "
                        "vit-dpt (a block of its own: the ViT's Tables S1/S2 and how they compare with the ResNet's); "
                        "give each architecture its own --out")
    p.add_argument("--world-dir", type=Path, default=None,
                   help="with --run-only at the bench size: run the seeds on this finished world (another run's "
                        "OUT/world) instead of making one in OUT/world, so that only the detectors' arithmetic differs")
    return p


def main(argv: list[str] | None = None) -> int:
    a = parser().parse_args(argv)
    caps = ARITHMETICS[a.arithmetic]
    if any(os.environ.get(k) != v for k, v in caps.items()):  # before torch and numpy load their kernels
        args = sys.argv[1:] if argv is None else list(argv)
        os.execvpe(sys.executable, [sys.executable, "-m", "dsdtool.benchmark.reproduction", *args], {**os.environ, **caps})
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if caps:
        log.info("arithmetic %s: %s", a.arithmetic, " ".join(f"{k}={v}" for k, v in caps.items()))
    try:
        seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
        if a.world_dir is not None and not (a.world_dir / "stages").is_dir():
            raise DsdError(f"--world-dir {a.world_dir}: no world there (no stages/); give the --out/world of a bench run")
        if a.detectors and not a.run_only:
            raise DsdError("--detectors: only with --run-only (the report compares the demo's whole set)")
        if a.mde_arch != "resnet" and (a.compare or a.own_worlds):
            raise DsdError(f"--mde-arch {a.mde_arch}: its block has no --compare or --own-worlds; run them with the ResNet")
        if a.run_only:
            detectors = tuple(d.strip() for d in a.detectors.split(",") if d.strip()) if a.detectors else None
            runs = run_seeds(a.out, seeds, a.size, quiet=False, world_dir=a.world_dir, detectors=detectors,
                             own_worlds=a.own_worlds, mde_arch=a.mde_arch)
            log.info("ran %s; from another machine, pass this --out to the first one's reproduction as `--compare %s`", ", ".join(map(str, runs)), a.out)
            return 0
        if a.mde_arch != "resnet":
            facts = generate_arch(a.out, seeds, a.size, a.doc, a.mde_arch, run=not a.no_run)
        else:
            facts = generate(a.out, seeds, a.size, a.doc, run=not a.no_run, compare=tuple(a.compare),
                             own_worlds=a.own_worlds)
    except (DsdError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    log.info("facts: %s", json.dumps(facts))
    log.info("updated %s", a.doc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
