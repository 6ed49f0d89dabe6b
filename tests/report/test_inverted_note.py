"""The tables name a score whose AUROC lies below 50 beyond its interval: inverted, not chance."""

from __future__ import annotations

import numpy as np

from dsdtool.report.tables import ReportTablesConfig, write_tables
from tests._helpers.scores import FOG, ID_REF, scores_frame


def _tables(tmp_path, bootstrap: int) -> str:
    rng = np.random.default_rng(0)
    spec = {}
    for det, var, shift in (("ts", "sigma-mean", -3.0), ("vae", "l2", 3.0), ("ssd", "contrastive", -0.05)):
        spec[(*ID_REF, det, var)] = rng.normal(0, 1, 60)
        spec[(*FOG, det, var)] = rng.normal(shift, 1, 60)
    scores = tmp_path / "scores.csv"
    scores_frame(spec).to_csv(scores, index=False)
    out = tmp_path / f"tables{bootstrap}"
    write_tables(ReportTablesConfig(out=out, scores=scores, id_ref=ID_REF, ood_refs=(FOG,), bootstrap=bootstrap))
    return (out / "ood_methods__toy-test_clear__toy-test_fog.md").read_text()


def test_a_score_below_50_beyond_its_interval_is_named_inverted(tmp_path):
    md = _tables(tmp_path, bootstrap=200)
    line = next(x for x in md.split(". ") if x.startswith("AUROC with its whole interval below 50: "))
    named = line.split(": ", 1)[1].split(", ")
    # ts sits at AUROC ~2 (every OOD score lower): named; ssd's interval holds 50: not named; vae is above.
    assert [n.split()[0] for n in named] == ["ts"], named
    assert "inverted score rather than chance" in md and "The unit trap" in md


def test_without_intervals_a_value_below_50_is_named_as_such(tmp_path):
    md = _tables(tmp_path, bootstrap=0)
    line = next(x for x in md.split(". ") if x.startswith("AUROC below 50 (no interval computed): "))
    # without intervals ssd's AUROC just under 50 is named too: nothing tells noise from inversion
    assert [n.split()[0] for n in line.split(": ", 1)[1].split(", ")][0] == "ts"


def test_no_line_when_every_score_is_above_50(tmp_path):
    rng = np.random.default_rng(1)
    spec = {(*ID_REF, "vae", "l2"): rng.normal(0, 1, 40), (*FOG, "vae", "l2"): rng.normal(2, 1, 40)}
    scores = tmp_path / "s.csv"
    scores_frame(spec).to_csv(scores, index=False)
    write_tables(ReportTablesConfig(out=tmp_path / "t", scores=scores, id_ref=ID_REF, ood_refs=(FOG,), bootstrap=100))
    assert "inverted" not in (tmp_path / "t" / "ood_methods__toy-test_clear__toy-test_fog.md").read_text()
