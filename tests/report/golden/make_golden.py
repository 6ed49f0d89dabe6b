"""Regenerate the golden benchmark of tests/report (run from the repo root).

    .venv/bin/python tests/report/golden/make_golden.py            # rewrite the expected tables
    .venv/bin/python tests/report/golden/make_golden.py --scores   # also redraw scores.csv

scores.csv is drawn once with a seeded generator and then kept as data, so the expected tables
depend only on the metric and table code, never on numpy's random streams. Only rewrite the
expected tables when a change of the numbers or of the layout is intended, and say why in the
commit message.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
ID_REF = ("golden", "test_clear")
OOD_REFS = (("golden", "test_fog"), ("golden", "test_night"))
# (detector, variant, shift of the OOD mean per unit of split shift, spread)
DETECTORS = (
    ("ts", "mean", 0.5, 1.0), ("lr", "regret", 0.7, 1.0), ("ssd", "contrastive", 0.6, 1.2),
    ("ssd", "pooled", 0.3, 1.0), ("vae", "mse", 0.9, 1.0),
    *(("i2i", f"X{i}-mean", g, 1.0) for i, g in enumerate((0.8, 0.7, 1.1, 1.6, 1.0))),
)
SPLITS = ((ID_REF[1], 0.0, 60), (OOD_REFS[0][1], 1.0, 50), (OOD_REFS[1][1], 0.6, 40))


def draw_scores(seed: int = 20240901) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for split, shift, n in SPLITS:
        for det, var, gain, spread in DETECTORS:
            s = np.round(rng.normal(shift * gain, spread, n), 6)
            rows += [(ID_REF[0], split, f"{split}/{i:03d}", det, var, float(v)) for i, v in enumerate(s)]
    return pd.DataFrame(rows, columns=["dataset", "split", "key", "detector", "variant", "score"])


def write_expected() -> None:
    from dsdtool.report import write_tables
    from dsdtool.report.tables import ReportTablesConfig

    tmp = Path(tempfile.mkdtemp())
    try:
        written = write_tables(ReportTablesConfig(out=tmp / "t", scores=HERE / "scores.csv",
                                                  id_ref=ID_REF, ood_refs=OOD_REFS))
        for name, path in written.items():
            if name.endswith(".csv") or name == "tables.md":
                shutil.copy(path, HERE / name)
    finally:
        shutil.rmtree(tmp)


if __name__ == "__main__":
    if "--scores" in sys.argv[1:]:
        draw_scores().to_csv(HERE / "scores.csv", index=False)
    write_expected()
