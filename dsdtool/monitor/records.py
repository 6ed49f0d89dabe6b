"""The files ``dsdtool monitor`` appends to as it goes (``frames.csv``, ``events.csv``; the
columns are stated in :mod:`dsdtool.monitor.run`), and how they read back after a kill."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

FRAME_COLUMNS = ("frame", "source", "score", "above", "alarm", "latency_ms", "mde_ms", "detector_ms", "statistic", "error")
GT_COLUMNS = ("abs_rel", "hazardous", "depth_metric")
EVENT_COLUMNS = ("frame", "source", "event", "score", "statistic")

def read_rows(path: Path) -> list[dict]:
    """The complete rows of a frames.csv (a last line cut by a kill is dropped)."""
    if not path.is_file():
        return []
    text = path.read_text()
    if text and not text.endswith("\n"):
        text = text[:text.rfind("\n") + 1]
        path.write_text(text)
    return list(csv.DictReader(text.splitlines()))


def to_float(x) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if np.isfinite(v) else None


class Appender:
    """A CSV appended row by row, flushed (and fsynced every ``sync_every`` rows)."""

    def __init__(self, path: Path, columns: tuple[str, ...], sync_every: int = 25):
        new = not path.is_file() or path.stat().st_size == 0
        self.f = open(path, "a", newline="", encoding="utf-8")  # noqa: SIM115 - held for the run
        self.w = csv.DictWriter(self.f, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
        if new:
            self.w.writeheader()
        self.sync_every, self.k = sync_every, 0

    def row(self, rec: dict) -> None:
        self.w.writerow(rec)
        self.f.flush()
        self.k += 1
        if self.k % self.sync_every == 0:
            os.fsync(self.f.fileno())

    def close(self) -> None:
        self.f.flush()
        os.fsync(self.f.fileno())
        self.f.close()
