"""`dsdtool demo --size tiny` twice from scratch: byte-identical scores and tables (one machine,
one thread count)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from dsdtool.cli import app

pytestmark = pytest.mark.slow

runner = CliRunner()


def test_demo_tiny_repeats_byte_for_byte(tmp_path):
    outs = []
    for run in ("a", "b"):
        out = tmp_path / run
        res = runner.invoke(app, ["--quiet", "demo", "--out", str(out), "--size", "tiny", "--workers", "1"])
        assert res.exit_code == 0, res.output
        outs.append(out)
    a, b = outs
    assert (a / "scores.csv").read_bytes() == (b / "scores.csv").read_bytes()
    tables = sorted(p.relative_to(a) for p in (a / "tables").rglob("*") if p.suffix in (".csv", ".md"))
    assert tables
    for rel in tables:
        ta, tb = (a / rel).read_text(), (b / rel).read_text()
        # model folders are named in the criterion footnotes: the runs differ only there
        assert ta.replace(str(a), "OUT") == tb.replace(str(b), "OUT"), rel
