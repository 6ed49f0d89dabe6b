"""`report tables --risk`, `--groups` and `--leaderboard`: hand-computed cells, the OpenOOD rows
against the per-method tables, mean ± std over runs, and the refusals (exit 2, one line)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from dsdtool.cli import app
from dsdtool.core.errors import ConfigError
from dsdtool.report.openood import LEADERBOARD_COLUMNS, parse_groups, resolve_groups
from dsdtool.report.tables import ReportTablesConfig, method_table, write_tables
from dsdtool.scoring.scores_file import read_scores
from tests._helpers.scores import FOG, ID_REF, NIGHT, scores_frame, toy_spec

runner = CliRunner()


def depth_csv(path, ref, abs_rel) -> str:
    """An `eval depth`-shaped CSV: one row per image k000.., then the mean row."""
    rows = [{"dataset": ref[0], "split": ref[1], "key": f"k{i:03d}", "abs_rel": v} for i, v in enumerate(abs_rel)]
    rows.append({"dataset": ref[0], "split": ref[1], "key": "mean", "abs_rel": float(np.mean(abs_rel))})
    pd.DataFrame(rows).to_csv(path, index=False)
    return str(path)


@pytest.fixture
def hand_risk(tmp_path):
    """ID scores 0.5, 0.2 with Abs Rel 0.4, 0.1; fog 0.2, 0.9 with 0.3, 0.2 (tests/metrics/test_risk.py's 4-image case)."""
    spec = {(*ID_REF, "vae", "mse"): [0.5, 0.2], (*FOG, "vae", "mse"): [0.2, 0.9],
            (*ID_REF, "ts", "mean"): [1.0, 1.0], (*FOG, "ts", "mean"): [1.0, 1.0]}
    scores = tmp_path / "scores.csv"
    scores_frame(spec).to_csv(scores, index=False)
    depth = [depth_csv(tmp_path / "clear.csv", ID_REF, [0.4, 0.1]), depth_csv(tmp_path / "fog.csv", FOG, [0.3, 0.2])]
    return scores, depth


def test_risk_table_hand_computed(hand_risk, tmp_path):
    scores, depth = hand_risk
    out = tmp_path / "t"
    written = write_tables(ReportTablesConfig(out=out, scores=scores, id_ref=ID_REF, ood_refs=(FOG,), bootstrap=0,
                                              depth=tuple(map(type(out), depth)), risk=True), quiet=True)
    assert "risk__toy-test_clear__toy-test_fog.csv" in written
    t = pd.read_csv(out / "risk__toy-test_clear__toy-test_fog.csv").set_index("detector")
    assert list(t.index) == ["ts", "vae"]  # the Table S2 order
    assert t.loc["vae", "AURC"] == pytest.approx(107 / 480, abs=1e-4)
    assert t.loc["vae", "AUGRC"] == pytest.approx(0.11875, abs=1e-4)
    assert t.loc["vae", "spearman_abs_rel"] == pytest.approx(1 / np.sqrt(22.5), abs=1e-4)
    # a constant score: AURC = the mean Abs Rel, AUGRC half of it, no rank correlation
    assert t.loc["ts", "AURC"] == pytest.approx(0.25, abs=1e-4) and t.loc["ts", "AUGRC"] == pytest.approx(0.125, abs=1e-4)
    assert np.isnan(t.loc["ts", "spearman_abs_rel"]) and (t["abs_rel_mean"] == 0.25).all()
    md = (out / "tables.md").read_text()
    assert "Risk-coverage against depth error" in md and "**0.2229**" in md


def test_risk_refusals_exit_2_one_line(hand_risk, tmp_path):
    scores, depth = hand_risk
    base = ["report", "tables", "--scores", str(scores), "--id", "toy:test_clear", "--ood", "toy:test_fog",
            "--bootstrap", "0", "--risk", "--out", str(tmp_path / "t")]
    r = runner.invoke(app, base)
    assert r.exit_code == 2 and "--risk: needs each image's Abs Rel; give --depth" in r.output
    r = runner.invoke(app, [*base, "--depth", depth[0]])  # the fog images have no Abs Rel
    assert r.exit_code == 2, r.output
    assert "image(s) of toy:test_fog have no per-image Abs Rel" in r.output and "dsdtool eval depth" in r.output
    assert len(r.output.strip().splitlines()) == 1 and not (tmp_path / "t").exists()
    other = depth_csv(tmp_path / "other.csv", FOG, [0.9, 0.2])  # the same image with another value
    r = runner.invoke(app, [*base, "--depth", ",".join([*depth, other])])
    assert r.exit_code == 2 and "has another abs_rel" in r.output


def test_parse_groups():
    assert parse_groups(["near=a,b,far=c", " covariate = toy:d "]) == (
        ("near", ("a", "b")), ("far", ("c",)), ("covariate", ("toy:d",)))
    for bad, msg in ((["a,near=b"], "before any group"), (["mid=a"], "unknown group"), (["near=a,near=b"], "named twice"),
                     (["near=,far=a"], "group near has no split")):
        with pytest.raises(ConfigError, match=msg):
            parse_groups(bad)
    refs = (FOG, NIGHT)
    assert resolve_groups(parse_groups(["covariate=test_fog,near=toy:test_night"]), refs) == {"near": (1,), "covariate": (0,)}
    for bad, msg in ((["near=test_fog"], "toy:test_night are in no group"), (["near=test_fog,test_rain"], "not one of the --ood"),
                     (["near=test_fog,far=toy:test_fog,test_night"], "is in near and in far")):
        with pytest.raises(ConfigError, match=msg):
            resolve_groups(parse_groups(bad), refs)


def _toy_runs(tmp_path, n=2):
    paths = []
    for seed in range(n):
        p = tmp_path / f"run{seed}.csv"
        scores_frame(toy_spec(seed)).to_csv(p, index=False)
        paths.append(p)
    return paths


def test_groups_rows_are_the_method_tables_and_their_mean(tmp_path):
    (scores,) = _toy_runs(tmp_path, 1)
    out = tmp_path / "t"
    board = tmp_path / "board.csv"
    write_tables(ReportTablesConfig(out=out, scores=scores, id_ref=ID_REF, ood_refs=(FOG, NIGHT), bootstrap=0,
                                    groups=parse_groups(["covariate=test_fog,test_night"]), leaderboard=board), quiet=True)
    t = pd.read_csv(out / "openood.csv")
    vae = t[t["detector"] == "vae"]
    assert list(vae["dataset"]) == ["toy:test_fog", "toy:test_night", "covariate mean"]
    df = read_scores(scores)
    per = [method_table(df, ID_REF, ref).set_index("detector").loc["vae"] for ref in (FOG, NIGHT)]
    for col, m in (("AUROC", "AUROC"), ("FPR@95", "FPR"), ("AUPR_IN", "AUIN"), ("AUPR_OUT", "AUOUT")):
        assert list(vae[col].iloc[:2]) == pytest.approx([100 * p[m] for p in per], abs=1e-3)
        assert vae[col].iloc[2] == pytest.approx(50 * (per[0][m] + per[1][m]), abs=1e-3)
    assert vae["ID_AbsRel"].isna().all()  # no --depth: the cell is empty, and the Markdown says why
    assert "no --depth CSV holds the ID split" in (out / "tables.md").read_text()
    head, *lines = board.read_text().splitlines()
    assert head.startswith("# ") and "OOD the positive class" in head
    lb = pd.read_csv(board, comment="#")
    assert tuple(lb.columns) == LEADERBOARD_COLUMNS
    row = lb[lb["Detector"] == "vae (mse)"].iloc[0]
    assert row["Covariate_AUROC"] == pytest.approx(vae["AUROC"].iloc[2], abs=0.01) and np.isnan(row["Near_AUROC"])


def test_runs_give_mean_and_std(tmp_path):
    runs = _toy_runs(tmp_path)
    depth = [depth_csv(tmp_path / f"{r[1]}.csv", r, np.linspace(0.05, 0.5, n))
             for r, n in ((ID_REF, 40), (FOG, 30), (NIGHT, 30))]
    out, board = tmp_path / "t", tmp_path / "board.csv"
    r = runner.invoke(app, ["--quiet", "report", "tables", "--runs", ",".join(map(str, runs)), "--id", "toy:test_clear",
                            "--ood", "toy:test_fog,toy:test_night", "--bootstrap", "0", "--out", str(out), "--risk",
                            "--depth", ",".join(depth), "--groups", "near=test_night,covariate=test_fog",
                            "--leaderboard", str(board)])
    assert r.exit_code == 0, r.output
    risk = pd.read_csv(out / "risk__toy-test_clear__toy-test_fog.csv")
    assert {"AURC", "AUGRC", "spearman_abs_rel", "AURC_std", "n_runs"} <= set(risk.columns)
    each = []
    for p in runs:
        one = tmp_path / f"one_{p.stem}"
        write_tables(ReportTablesConfig(out=one, scores=p, id_ref=ID_REF, ood_refs=(FOG,), bootstrap=0, risk=True,
                                        depth=tuple(map(type(one), depth))), quiet=True)
        each.append(pd.read_csv(one / "risk__toy-test_clear__toy-test_fog.csv").set_index("row").loc["vae", "AURC"])
    vae = risk.set_index("row").loc["vae"]
    assert vae["AURC"] == pytest.approx(np.mean(each), abs=2e-4)
    assert vae["AURC_std"] == pytest.approx(np.std(each, ddof=1), abs=2e-4)
    t = pd.read_csv(out / "openood.csv")
    assert (t["n_runs"] == 2).all() and t["AUROC_std"].notna().all()
    assert t["ID_AbsRel"].iloc[0] == pytest.approx(0.275, abs=1e-4)
    assert "±" in (out / "tables.md").read_text().split("OOD field layout")[1]
    lb = pd.read_csv(board, comment="#")
    assert lb["Near_AUROC"].str.contains("±").all() and (lb["ID_AbsRel"] == 0.275).all()


def test_leaderboard_and_groups_refusals(tmp_path):
    (scores,) = _toy_runs(tmp_path, 1)
    base = ["report", "tables", "--scores", str(scores), "--id", "toy:test_clear", "--ood", "toy:test_fog,toy:test_night",
            "--bootstrap", "0", "--out", str(tmp_path / "t")]
    r = runner.invoke(app, [*base, "--leaderboard", str(tmp_path / "b.csv")])
    assert r.exit_code == 2 and "--leaderboard: its Near/Far/Covariate columns need --groups" in r.output
    r = runner.invoke(app, [*base, "--groups", "near=test_fog"])
    assert r.exit_code == 2 and "toy:test_night are in no group" in r.output
    r = runner.invoke(app, [*base, "--groups", "near=test_fog,test_night,test_rain"])
    assert r.exit_code == 2 and "test_rain: not one of the --ood splits" in r.output
    assert not (tmp_path / "t").exists()
