"""The scores file: ``scores.csv`` in long format, one row per (sample, detector, variant).

Columns: ``dataset, split, key, detector, variant, score`` (higher score = more OOD).
This module owns reading, validating and appending; appending runs is safe (a run's rows are
written to a temporary file, then appended in one write under a lock file).
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dsdtool.errors import ScoresError

if TYPE_CHECKING:
    import pandas as pd

SCORE_COLUMNS = ("dataset", "split", "key", "detector", "variant", "score")
ID_COLUMNS = ("dataset", "split", "key", "detector", "variant")


def read_scores(path: Path) -> pd.DataFrame:
    """Read and validate a scores file; raise ScoresError naming the file and the fix."""
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        raise ScoresError(f"{path}: scores file not found; write one with `dsdtool score` or `dsdtool baselines score`")
    try:
        df = pd.read_csv(path, dtype={c: str for c in ID_COLUMNS}, keep_default_na=False)
    except (pd.errors.ParserError, UnicodeDecodeError, pd.errors.EmptyDataError) as exc:
        raise ScoresError(f"{path}: not a readable CSV ({exc}); expected columns {', '.join(SCORE_COLUMNS)}") from None
    missing = [c for c in SCORE_COLUMNS if c not in df.columns]
    if missing:
        raise ScoresError(
            f"{path}: missing column(s) {', '.join(missing)}; a scores file has the header "
            f"{','.join(SCORE_COLUMNS)}"
        )
    score = pd.to_numeric(df["score"], errors="coerce")
    bad = ~np.isfinite(score.to_numpy(dtype=float))
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise ScoresError(
            f"{path}: line {row + 2}: score {df['score'].iloc[row]!r} is not a finite number "
            f"({int(bad.sum())} such row(s)); rescore or drop those rows"
        )
    df["score"] = score.astype(float)
    dup = df.duplicated(list(ID_COLUMNS), keep=False)
    if dup.any():
        r = df[dup].iloc[0]
        raise ScoresError(
            f"{path}: {int(dup.sum())} duplicate rows, e.g. {r['dataset']}:{r['split']} key "
            f"{r['key']!r} {r['detector']}/{r['variant']}; the same run was appended twice - "
            "remove the duplicates or write to a new file"
        )
    return df[list(SCORE_COLUMNS)]


def append_scores(path: Path, rows: pd.DataFrame) -> None:
    """Append ``rows`` (the SCORE_COLUMNS) to ``path``, writing the header if the file is new.

    Rows already present for the same (dataset, split, key, detector, variant) are replaced,
    so rerunning a scoring step never doubles rows.
    """
    import pandas as pd

    path = Path(path)
    missing = [c for c in SCORE_COLUMNS if c not in rows.columns]
    if missing:
        raise ScoresError(f"internal: rows to append lack column(s) {missing}")
    rows = rows[list(SCORE_COLUMNS)].copy()
    if not np.isfinite(rows["score"].to_numpy(dtype=float)).all():
        raise ScoresError(f"{path}: refusing to write NaN/inf scores; the detector produced invalid values")
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = path.with_suffix(path.suffix + ".lock")
    with open(lock, "w") as lf:
        fcntl.flock(lf, fcntl.LOCK_EX)
        if path.exists() and path.stat().st_size > 0:
            old = read_scores(path)
            merged = pd.concat([old, rows], ignore_index=True)
            merged = merged.drop_duplicates(list(ID_COLUMNS), keep="last")
        else:
            merged = rows
        tmp = path.with_suffix(path.suffix + f".tmp{os.getpid()}")
        merged.to_csv(tmp, index=False, float_format="%.9g")
        os.replace(tmp, path)


def select(df: pd.DataFrame, dataset: str, split: str, path: Path | None = None) -> pd.DataFrame:
    """Rows of one (dataset, split); ScoresError listing what the file holds if none."""
    sub = df[(df["dataset"] == dataset) & (df["split"] == split)]
    if sub.empty:
        have = sorted({f"{d}:{s}" for d, s in zip(df["dataset"], df["split"], strict=True)})
        raise ScoresError(
            f"{path or 'scores'}: no rows for {dataset}:{split}; the file holds {', '.join(have) or 'nothing'}"
        )
    return sub
