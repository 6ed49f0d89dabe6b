"""The scores file: append is safe and idempotent, reading validates."""

from __future__ import annotations

import pandas as pd
import pytest

from dsdtool.errors import ScoresError
from dsdtool.scores import SCORE_COLUMNS, append_scores, read_scores


def rows(split, det, values):
    return pd.DataFrame([dict(dataset="d", split=split, key=f"k{i}", detector=det, variant="v", score=v)
                         for i, v in enumerate(values)])


def test_append_twice_replaces_not_doubles(tmp_path):
    p = tmp_path / "scores.csv"
    append_scores(p, rows("a", "i2i", [1.0, 2.0]))
    append_scores(p, rows("a", "vae", [3.0]))
    append_scores(p, rows("a", "i2i", [5.0, 6.0]))
    df = read_scores(p)
    assert list(df.columns) == list(SCORE_COLUMNS)
    assert len(df) == 3
    assert sorted(df[df.detector == "i2i"].score) == [5.0, 6.0]


def test_keys_stay_strings(tmp_path):
    p = tmp_path / "scores.csv"
    df = rows("a", "i2i", [1.0])
    df["key"] = "0000000069"
    append_scores(p, df)
    assert read_scores(p).key.iloc[0] == "0000000069"


def test_refuses_nan(tmp_path):
    with pytest.raises(ScoresError, match="NaN"):
        append_scores(tmp_path / "s.csv", rows("a", "i2i", [float("nan")]))
