"""The budget curves at size tiny on the session's tiny demo world: the CSV, the verdict, the block, the resume."""

from __future__ import annotations

import json
import logging

import pandas as pd
import pytest

from dsdtool.benchmark.budget_curves import BEGIN, CSV_COLUMNS, END, FIGURE_NAME, curve_verdict
from dsdtool.benchmark.budgets import BudgetsConfig, main, run_budgets
from dsdtool.core.errors import DsdError


@pytest.mark.slow  # reads the session demo run (the call itself: about 3 s)
def test_budgets_tiny_curves_verdict_block_and_resume(demo_run, tmp_path, caplog):
    doc = tmp_path / "docs" / "reproduction.md"
    doc.parent.mkdir()
    doc.write_text(f"# page\n\nbefore\n\n{BEGIN}\nnot run yet\n{END}\n\nafter\n")
    out = tmp_path / "budgets"
    cfg = BudgetsConfig(world_dir=demo_run.out, out=out, size="tiny", detectors=("vae",), lengths=(1.0, 2.0),
                        ngf=(), val_images=4, doc=doc, workers=1)
    with caplog.at_level(logging.INFO, logger="dsdtool.benchmark.budgets"):
        first = run_budgets(cfg)
    msgs = [r.getMessage() for r in caplog.records]
    est = next(i for i, m in enumerate(msgs) if "2 fits x 1 seed(s), 2 to run; estimated cost" in m)
    assert est < next(i for i, m in enumerate(msgs) if ": fitting " in m)  # the estimate comes first
    assert first["cells"] == 2 and first["skipped"] == 0
    assert first["shift"]["family"] == "gaussian_noise" and first["val_seed"] == 1000
    # what the full plan (the paper's table, x1/x3/x10, ngf 8/16/32) still lacks is listed: vae's x2 is not on it
    assert {"vae x3", "vae x10", "i2i x1", "i2i ngf 16", "i2i ngf 32", "ts x10"} <= set(first["not_run"])
    assert "vae x1" not in first["not_run"] and not any(c.startswith("i2i ngf 8") for c in first["not_run"])

    df = pd.read_csv(out / "curves.csv")
    assert list(df.columns) == list(CSV_COLUMNS)
    assert list(zip(df["detector"], df["variant"], df["knob"], df["value"], strict=True)) == [
        ("vae", "l2", "length", 1.0), ("vae", "l2", "length", 2.0)]
    assert ((df["lo"] <= df["hi"]) & df["auroc"].between(0, 1) & (df["fit_s"] > 0) & (df["score_s"] >= 0)).all()
    assert df["steps"].iloc[1] == 2 * df["steps"].iloc[0]  # x2 is twice the preset's epochs

    # the verdict is the rule applied to the CSV's curve
    (v,) = first["verdicts"]
    want = curve_verdict(df["value"], df["auroc"], df["lo"], df["hi"], preset=1.0)
    assert (v["justified"], v["plateau"], v["status"]) == (want.justified, want.plateau, want.status)
    assert json.loads((out / "verdict.json").read_text())["verdicts"][0]["justified"] == want.justified

    text = doc.read_text()
    assert text.startswith("# page\n\nbefore\n\n") and text.endswith("\n\nafter\n") and "not run yet" not in text
    assert f"figures/{FIGURE_NAME}" in text and "| vae | l2 |" in text and v["sentence"] in text
    assert "**Not run yet** (" in text and "ts x10" in text
    assert (doc.parent / "figures" / FIGURE_NAME).stat().st_size > 0
    assert "reproduction-budgets" in (doc.parent / "measurements.md").read_text()

    # --report-only fits nothing: the block of the done cells, and the fits left named
    import dataclasses

    report = run_budgets(dataclasses.replace(cfg, lengths=(1.0, 2.0, 5.0), report_only=True))
    assert report["cells"] == 0 and report["cells_read"] == 2
    assert not (out / "cells" / "vae" / "length5").exists() and "--report-only" in doc.read_text()
    with pytest.raises(DsdError, match="no done cell to report"):  # before any validation data is made
        run_budgets(dataclasses.replace(cfg, out=tmp_path / "empty", report_only=True))
    assert not (tmp_path / "empty").exists()

    # a rerun skips every done cell; a cell killed before its record is redone alone
    marker = out / "cells" / "vae" / "length1" / "seed0" / "cell.json"
    before = marker.stat().st_mtime_ns
    again = run_budgets(cfg)
    assert again["skipped"] == 2 and marker.stat().st_mtime_ns == before
    (out / "cells" / "vae" / "length2" / "seed0" / "cell.json").unlink()
    resumed = run_budgets(cfg)
    assert resumed["skipped"] == 1
    cols = ["detector", "variant", "value", "auroc", "lo", "hi", "steps"]
    assert pd.read_csv(out / "curves.csv")[cols].equals(df[cols])  # the refit loaded its finished model


def test_budgets_refuses_a_folder_without_a_world_or_a_page_without_markers(tmp_path):
    with pytest.raises(DsdError, match="no finished data, mde, extract stage"):
        run_budgets(BudgetsConfig(world_dir=tmp_path, out=tmp_path / "b", size="tiny"))
    page = tmp_path / "page.md"
    page.write_text("# a page without the markers\n")
    with pytest.raises(DsdError, match="no budgets markers"):  # before the world is even read
        run_budgets(BudgetsConfig(world_dir=tmp_path, out=tmp_path / "b", size="tiny", doc=page))
    assert main(["--world-dir", str(tmp_path), "--size", "tiny", "--out", str(tmp_path / "b"), "--no-doc"]) == 2
    assert main(["--world-dir", str(tmp_path), "--size", "tiny", "--lengths", "1,x"]) == 2
