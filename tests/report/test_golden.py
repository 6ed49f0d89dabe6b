"""Golden numbers: a fixed scores file whose tables must not move without a reason.

tests/report/golden/scores.csv (seeded synthetic scores, kept as data) and the expected tables
beside it; regenerate with tests/report/golden/make_golden.py only for an intended change.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dsdtool.report import write_tables
from dsdtool.report.tables import ReportTablesConfig

GOLDEN = Path(__file__).parent / "golden"
ID_REF = ("golden", "test_clear")
OOD_REFS = (("golden", "test_fog"), ("golden", "test_night"))


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("golden") / "tables"
    return write_tables(ReportTablesConfig(out=out, scores=GOLDEN / "scores.csv", id_ref=ID_REF, ood_refs=OOD_REFS))


@pytest.mark.parametrize("name", sorted(p.name for p in GOLDEN.glob("ood_*.csv")))
def test_tables_match_golden(written, name):
    want = pd.read_csv(GOLDEN / name)
    got = pd.read_csv(written[name])
    assert list(got.columns) == list(want.columns)
    assert len(got) == len(want)
    for c in want.columns:
        if pd.api.types.is_float_dtype(want[c]):
            np.testing.assert_allclose(got[c], want[c], atol=1e-3, err_msg=f"{name}: column {c}")
        else:
            assert list(got[c]) == list(want[c]), f"{name}: column {c}"


def test_markdown_matches_golden(written):
    assert written["tables.md"].read_text() == (GOLDEN / "tables.md").read_text()


def test_golden_set_is_complete(written):
    assert sorted(n for n in written if n.endswith(".csv")) == sorted(p.name for p in GOLDEN.glob("ood_*.csv"))
