"""The reproduction page (dsdtool.benchmark.reproduction, run_checks) from finished runs: copies of
the session's tiny demo run (tests/benchmark/conftest.py) stand in for the seeds and machines."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from dsdtool.benchmark.run_checks import folder_label


def _copy_run(src, dst):
    import shutil

    dst.mkdir(parents=True)
    for name in ("summary.json", "config.json", "preset.json", "scores.csv", "scores.csv.runs.jsonl"):  # (its models: the run's)
        shutil.copy(src / name, dst / name)
    shutil.copytree(src / "stages", dst / "stages")
    shutil.copytree(src / "tables", dst / "tables")


def _seed_runs(out, runs):
    """Three "seeds" of one finished run: copies, two with their scores jittered so the std is not zero."""
    import numpy as np

    for s in (0, 1, 2):
        _copy_run(out, runs / f"seed{s}")
    for s in (1, 2):
        df = pd.read_csv(runs / f"seed{s}" / "scores.csv")
        df["score"] = df["score"] + np.random.default_rng(s).normal(0, df["score"].std(), len(df))
        df.to_csv(runs / f"seed{s}" / "scores.csv", index=False)


@pytest.mark.slow  # reads the demo run
def test_reproduction_report_from_finished_runs(demo_run, tmp_path):
    from dsdtool.benchmark.reproduction import BEGIN, END, generate, main

    out, _, _, _ = demo_run
    runs = tmp_path / "runs"
    _seed_runs(out, runs)
    doc = tmp_path / "reproduction.md"
    doc.write_text(f"# Reproduction\n\nreading before\n\n{BEGIN}\nold\n{END}\n\nreading after\n")
    facts = generate(runs, [0, 1, 2], "tiny", doc, run=False)
    text = doc.read_text()
    assert "reading before" in text and "reading after" in text and "\nold\n" not in text
    assert "layers X0, X1, X2, X3, X4, the I2I at ngf 8, 1 epoch. " in text  # the tiny preset, from preset.json
    assert "| X3 | **36.01** | **13.34** | **93.90** | **94.65** | **92.13** |" in text  # the paper, DDAD
    assert "Per layer (i2i, mean aggregate): ID kitti:test_clear, OOD kitti:test_domain" in text
    assert " ± " in text and "n/a" in text  # mean ± std cells; the illegible published row
    assert "[95 % run interval]" in text and "] |" in text  # every measured cell carries its run interval
    # the tiny models miss their criteria: the rows say so, as report tables' own do
    assert "| i2i X3 (Ours) † |" in text and "† the model of at least one seed missed its training criterion" in text
    assert set(facts) == {f"kitti:test_{c}" for c in ("fog", "night", "rain", "domain")} | {"intervals"}
    iv = facts["intervals"]
    assert iv["cells"] > 0 and iv["heldout_checks"] == 3 * iv["cells"]  # each seed held out once per cell
    assert 0 <= iv["heldout_inside"] <= iv["heldout_checks"]
    assert iv["cells_all_seeds_inside_all_seeds_interval"] <= iv["cells"]
    assert all(iv[f"median_width_{k}"] >= 0 for k in ("all_seeds", "heldout", "single_run"))  # AUROC points
    assert "Seed-to-seed spread against the run intervals" in text
    # each seed's risk tables and leaderboard, folded over the seeds
    risk = text.split("Risk-coverage against each image's Abs Rel", 1)[1].split("\n###", 1)[0]
    assert "| AURC↓ | test_fog |" in risk and "| spearman_abs_rel↑ |" in risk and "| i2i |" in risk
    board = text.split("Leaderboard in OpenOOD's shape", 1)[1].split("\n###", 1)[0]
    assert "| monodepth2-resnet18 | i2i (X3-mean) |" in board and "Near_AUROC" in board
    # the seeds share the depth errors: a constant score's AURC, the same in each, has std 0 and no mark
    const = next(r for r in _grids(risk)["AURC↓"] if r["AURC↓"] == "constant score (reference)")
    assert const["test_fog"].endswith(" ± 0.000") and "**" not in str(const) and "Mean ± sample std over 3 seeds" in risk
    assert (runs / "tables_heldout" / "without_seed1" / "config.json").is_file()
    assert facts["kitti:test_fog"]["best_layer_auroc"] in {f"X{i}" for i in range(5)}
    _check_vit_block(runs / "seed0", tmp_path / "vit", doc)
    # a doc without the markers is refused with a one-line error, and left as it was
    bad = tmp_path / "bad.md"
    bad.write_text("# no markers\n")
    assert main(["--out", str(runs), "--seeds", "0,1", "--doc", str(bad), "--no-run"]) == 2
    assert bad.read_text() == "# no markers\n"


def _grids(section: str) -> dict[str, list[dict[str, str]]]:
    """The Markdown grids of ``section`` by their first header cell: each row as {column: cell}."""
    out = {}
    for grid in (g for g in section.split("\n\n") if g.startswith("|")):
        cells = [[c.strip() for c in x.strip().strip("|").split("|")] for x in grid.splitlines()]
        out[cells[0][0]] = [dict(zip(cells[0], c, strict=True)) for c in cells[2:]]
    return out


def _plain(cell: str) -> float:
    return float(cell.replace("**", "").replace("<ins>", "").replace("</ins>", ""))


def _check_vit_block(seed_run, vit, doc):
    """The ViT block (second_family) shows one seed's risk tables and leaderboard, the cells as that seed's
    CSVs hold them, with the constant score's AURC beside; the ResNet block stays byte for byte; a run
    whose report stage predates the tables says so."""
    from dsdtool.benchmark.reproduction import BEGIN, END, generate_arch
    from dsdtool.benchmark.second_family import markers

    _copy_run(seed_run, vit / "seed0")
    cfg = json.loads((vit / "seed0" / "config.json").read_text())
    (vit / "seed0" / "config.json").write_text(json.dumps({**cfg, "mde_arch": "vit-dpt"}))
    before = doc.read_text()
    generate_arch(vit, [0], "tiny", doc, "vit-dpt", run=False)
    text = doc.read_text()
    assert text.split(BEGIN, 1)[1].split(END, 1)[0] == before.split(BEGIN, 1)[1].split(END, 1)[0]
    block = text.split(markers("vit-dpt")[0], 1)[1].split(markers("vit-dpt")[1], 1)[0]
    risk = block.split("Risk-coverage against each image's Abs Rel", 1)[1].split("\n###", 1)[0]
    fog = pd.read_csv(vit / "seed0" / "tables" / "risk__kitti-test_clear__kitti-test_fog.csv").set_index("row")
    grids = {head: {r[head]: r for r in rows} for head, rows in _grids(risk).items()}
    assert list(grids) == ["AURC↓", "AUGRC↓", "spearman_abs_rel↑"]
    for head, rows in grids.items():
        col = head.rstrip("↓↑")
        got = {row: _plain(r["test_fog"]) for row, r in rows.items() if row in fog.index}
        assert got == pytest.approx(fog[col].to_dict(), abs=5e-4 + 1e-9), col  # one seed: its values to 3 digits, no ± std
    const = {h.rstrip("↓"): _plain(grids[h]["constant score (reference)"]["test_fog"]) for h in ("AURC↓", "AUGRC↓")}
    mean = fog["abs_rel_mean"].iloc[0]
    assert const == pytest.approx({"AURC": mean, "AUGRC": mean / 2}, abs=5e-4 + 1e-9)
    assert "constant score (reference)" not in grids["spearman_abs_rel↑"] and "One seed's `tables/risk__*.csv`" in risk
    board = block.split("leaderboard in OpenOOD's shape", 1)[1].split("\n###", 1)[0]
    lb = pd.read_csv(vit / "seed0" / "tables" / "leaderboard.csv", comment="#")
    assert [r["Detector"] for r in _grids(board)["Backbone"]] == list(lb["Detector"])
    assert "One seed's `tables/leaderboard.csv`" in board and " ± " not in board
    for path in (vit / "seed0" / "tables").glob("risk__*"):
        path.unlink()
    (vit / "seed0" / "tables" / "leaderboard.csv").unlink()
    generate_arch(vit, [0], "tiny", doc, "vit-dpt", run=False)
    block = doc.read_text().split(markers("vit-dpt")[0], 1)[1]
    assert block.count("their report stage predates the table") == 2


def _machine_section(text: str, name: str) -> str:
    """The Machine-to-machine section of the compare folder ``name`` (the first one of that name)."""
    head = f"### Machine-to-machine spread against the run intervals (Table S2 AUROC, the same seed in `{name}`)"
    assert head in text, name
    return text.split(head, 1)[1].split("\n###", 1)[0]


@pytest.mark.slow  # reads the demo run
def test_reproduction_sets_another_machines_seed_against_the_intervals(demo_run, tmp_path):
    """Another machine's seed run against this run's intervals, one --compare folder per case, all
    in one generate(): there = here digit for digit; fog calibrated to another grade there; another
    corruption family picked there; the detectors run on this run's world (given twice); one
    cell moved out of every interval."""
    import shutil

    from dsdtool.benchmark.reproduction import BEGIN, END, generate, main
    from dsdtool.core.errors import DsdError

    out, _, _, _ = demo_run
    runs, same = tmp_path / "runs", tmp_path / "same"
    _seed_runs(out, runs)
    doc = tmp_path / "reproduction.md"
    doc.write_text(f"{BEGIN}\n{END}\n")
    # "another machine" without a finished seed run: a one-line error naming the folder and the command
    assert main(["--out", str(runs), "--seeds", "0,1,2", "--doc", str(doc), "--no-run", "--compare", str(same)]) == 2
    _copy_run(out, same / "seed0")  # there = here digit for digit
    cfg = json.loads((same / "seed0" / "config.json").read_text())
    cfg["provenance"]["env"] = {"MKL_CBWR": "AVX", "OMP_NUM_THREADS": "2"}
    (same / "seed0" / "config.json").write_text(json.dumps(cfg))
    # a world of its own calibrated fog to another grade there: the family is compared at its grade
    regraded = tmp_path / "regraded"
    shutil.copytree(same, regraded)
    summary = json.loads((regraded / "seed0" / "summary.json").read_text())
    summary["ood"] = [o.replace("test_fog", "test_fog_s0.3") for o in summary["ood"]]
    (regraded / "seed0" / "summary.json").write_text(json.dumps(summary))
    for path in (regraded / "seed0" / "tables").glob("ood_*test_fog*"):
        path.rename(path.with_name(path.name.replace("test_fog", "test_fog_s0.3")))
    # ... and picked another corruption family: rain here is compared with nothing, shot noise there too
    picked = tmp_path / "picked"
    shutil.copytree(regraded, picked)
    refs = summary["ood"]
    (picked / "seed0" / "summary.json").write_text(json.dumps(
        {**summary, "ood": [o for o in refs if "test_rain" not in o] + ["kitti:test_clear_shot_noise_s3"]}))
    # both on one world: only the detectors differ
    shared = tmp_path / "shared"
    shutil.copytree(regraded, shared)
    for run in (runs / "seed0", shared / "seed0"):
        c = json.loads((run / "config.json").read_text())
        (run / "config.json").write_text(json.dumps({**c, "world_dir": str(tmp_path / "world")}))
    # one cell moved out of every interval there: exactly one fewer inside each
    moved = tmp_path / "moved"
    shutil.copytree(regraded, moved)
    name = next((moved / "seed0" / "tables").glob("ood_methods__*test_fog*.csv"))  # (regraded above)
    table = pd.read_csv(name)
    table.loc[(table["detector"] == "i2i") & (table["variant"] != "nll"), "AUROC"] = 250.0
    table.to_csv(name, index=False)
    folders = (same, regraded, picked, shared, shared, moved)  # a folder given twice gets a section each
    facts = generate(runs, [0, 1, 2], "tiny", doc, run=False, compare=folders)["machines"]
    text = doc.read_text()
    assert list(facts) == ["same", "regraded", "picked", "shared", "moved"]
    assert text.count("### Machine-to-machine spread") == len(folders)
    cmd = "".join(f" --compare {folder_label(f)}" for f in folders)
    assert f"--size tiny{cmd}` (`make reproduction`)" in text  # the command that made the page
    # there = here
    sec, got = _machine_section(text, "same"), facts["same"]
    assert "`MKL_CBWR=AVX`" in sec and "OMP_NUM_THREADS" not in sec  # caps only
    assert got["cells"] > 0 and got["median_abs_difference"] == 0.0 and got["max_abs_difference"] == 0.0
    assert "the world, the MDE and the detectors were all made anew" in sec  # each run made its own world
    assert got["regraded"] == [] and "other grades" not in sec
    # regraded
    sec, got = _machine_section(text, "regraded"), facts["regraded"]
    assert got["cells"] == facts["same"]["cells"] and got["regraded"] == ["test_fog_s0.3"]
    assert "| test_fog (there test_fog_s0.3) |" in sec and "chose other grades" in sec
    # picked
    sec, got = _machine_section(text, "picked"), facts["picked"]
    assert got["only_here"] == ["test_rain"] and got["only_there"] == ["test_clear_shot_noise_s3"]
    assert 0 < got["cells"] < facts["same"]["cells"] and "| test_rain |" not in sec
    assert "picked other families: `test_clear_shot_noise_s3` there, compared with nothing, where this run has `test_rain`" in sec
    # one world
    assert "the detectors ran on this run's world and MDE" in _machine_section(text, "shared")
    # moved
    got, ref = facts["moved"], facts["same"]
    assert got["cells"] == ref["cells"]
    assert got["inside_run_interval"] == ref["inside_run_interval"] - 1
    assert got["inside_single_run_interval"] == ref["inside_single_run_interval"] - 1
    assert "(+" in _machine_section(text, "moved") and got["max_abs_difference"] > 100
    cfg["size"] = "bench"  # runs of another size are refused, naming the file
    (same / "seed0" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(DsdError, match=r"seed0/config.json: size 'bench'"):
        generate(runs, [0, 1, 2], "tiny", doc, run=False, compare=(same,))


def _regrade_fog(run, grade, world):
    """Make ``run`` one of a world of its own (``world``) whose calibration graded fog to ``grade``."""
    split = f"test_fog_s{grade}"
    df = pd.read_csv(run / "scores.csv")
    df.loc[df["split"] == "test_fog", "split"] = split
    df.to_csv(run / "scores.csv", index=False)
    depth = pd.read_csv(run / "tables" / "depth.csv")
    depth.loc[depth["split"] == "test_fog", "split"] = split
    depth.to_csv(run / "tables" / "depth.csv", index=False)
    for path in (run / "tables").glob("ood_*__kitti-test_fog.*"):
        path.rename(path.with_name(path.name.replace("test_fog.", f"{split}.")))
    summary = json.loads((run / "summary.json").read_text())
    summary["ood"] = [o.replace(":test_fog", f":{split}") if o.endswith(":test_fog") else o for o in summary["ood"]]
    (run / "summary.json").write_text(json.dumps(summary))
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, "world_dir": str(world)}))


@pytest.mark.slow  # reads the demo run
def test_reproduction_pools_worlds_of_their_own_family_by_family(demo_run, tmp_path):
    import numpy as np

    from dsdtool.benchmark.reproduction import BEGIN, END, generate

    out, _, _, _ = demo_run
    runs, plain = tmp_path / "runs", tmp_path / "plain"
    _seed_runs(out, runs)
    _seed_runs(out, plain)
    doc = tmp_path / "reproduction.md"
    doc.write_text(f"{BEGIN}\n{END}\n")
    before = generate(plain, [0, 1, 2], "tiny", doc, run=False)
    pooled_before = pd.read_csv(plain / "tables" / "ood_methods__kitti-test_clear__kitti-test_fog.csv")
    for s, grade in ((0, 0.2), (1, 0.3), (2, 0.4)):  # each world graded fog its own way
        _regrade_fog(runs / f"seed{s}", grade, tmp_path / f"world{s}")
    summary = json.loads((runs / "seed2" / "summary.json").read_text())  # and one did not pick rain
    (runs / "seed2" / "summary.json").write_text(json.dumps({**summary, "ood": [o for o in summary["ood"] if "rain" not in o]}))
    facts = generate(runs, [0, 1, 2], "tiny", doc, run=False, own_worlds=True)
    text = doc.read_text()
    assert "Each seed made its own world, MDE and calibration" in text and "--own-worlds` (`make reproduction-worlds`)" in text
    assert facts["families_not_in_every_world"] == ["test_rain"] and "left out of the pooled tables: `test_rain`" in text
    assert "kitti:test_rain" not in facts and "OOD kitti:test_fog_s0.2 / kitti:test_fog_s0.3 / kitti:test_fog_s0.4" in text
    pooled = pd.read_csv(runs / "tables" / "ood_methods__kitti-test_clear__kitti-test_fog_s0.2.csv")
    cols = ["AUROC", "AUROC_std", "FPR", "FPR_std"]  # the same scores, pooled by family: the same means and spreads
    np.testing.assert_allclose(pooled[cols].to_numpy(float), pooled_before[cols].to_numpy(float))
    iv, iv_before = facts["intervals"], before["intervals"]
    assert iv["cells"] == iv_before["cells"] * 3 // 4 and iv["heldout_checks"] == 3 * iv["cells"]  # rain left out
    assert "| test_fog at s0.2 / s0.3 / s0.4 | i2i X3 (Ours) |" in text
    assert "| test_fog grade 1 |" in text and "| world of seed0 | world of seed1 | world of seed2 | seed0 |" in text
    assert (runs / "tables_heldout" / "without_seed0" / "ood_methods__kitti-test_clear__kitti-test_fog_s0.2.csv").is_file()


def test_a_pooled_row_names_every_worlds_grade_in_run_order_repeats_kept():
    from dsdtool.benchmark.run_checks import _label

    names = {f"seed{s}": {"kitti:test_rain_s0.9": f"kitti:test_rain_s{g}"} for s, g in enumerate((0.9, 0.03, 0.26, 0.03))}
    assert _label("kitti:test_rain_s0.9", names) == "test_rain at s0.9 / s0.03 / s0.26 / s0.03"  # two worlds at one grade: both named
    same = {f"seed{s}": {"kitti:test_fog": "kitti:test_fog"} for s in range(3)}
    assert _label("kitti:test_fog", same) == "test_fog"


def test_reproduction_refuses_a_world_dir_without_a_world(tmp_path, caplog):
    from dsdtool.benchmark.reproduction import main

    assert main(["--out", str(tmp_path / "o"), "--seeds", "0", "--run-only", "--world-dir", str(tmp_path / "w")]) == 2
    assert "--world-dir" in caplog.text and "no world there" in caplog.text
    assert not (tmp_path / "o").exists()  # refused before any work
    caplog.clear()  # a subset of detectors is for a second machine's runs, not for the report
    assert main(["--out", str(tmp_path / "o"), "--seeds", "0", "--no-run", "--detectors", "vae"]) == 2
    assert "--detectors: only with --run-only" in caplog.text and not (tmp_path / "o").exists()
    caplog.clear()  # a world of its own per seed is a bench-size run's
    assert main(["--out", str(tmp_path / "o"), "--seeds", "0", "--run-only", "--own-worlds", "--size", "tiny"]) == 2
    assert "--own-worlds: only at the bench size" in caplog.text and not (tmp_path / "o").exists()


@pytest.mark.slow  # a subprocess that imports torch
def test_reproduction_reexecutes_itself_under_another_arithmetic(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("ONEDNN_MAX_CPU_ISA", "MKL_CBWR")}
    r = subprocess.run([sys.executable, "-m", "dsdtool.benchmark.reproduction", "--arithmetic", "avx", "--no-run",
                        "--out", str(tmp_path / "none"), "--seeds", "0,1", "--doc", str(tmp_path / "r.md")],
                       env={**env, "PYTHONPATH": str(Path(__file__).parents[2])}, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr  # no runs there: a clear error, after the re-execution
    assert "arithmetic avx: ONEDNN_MAX_CPU_ISA=AVX" in r.stderr and "MKL_CBWR=AVX" in r.stderr
    assert "none" in r.stderr and "Traceback" not in r.stderr
