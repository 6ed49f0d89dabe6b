"""A tiny deterministic in-memory dataset registered as ``memtest``, for cache/extract tests.

Its root folder holds ``mem.json`` ({"n": N, "seed": S, "hw": [h, w]}); images, K and dense
depth are pure functions of (seed, index). Run as a script it is ``dsdtool`` with that
dataset registered, so subprocess tests can drive the real CLI (and kill it).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from dsdtool.core.errors import DatasetError
from dsdtool.data.base import DATASETS, Sample


class MemDataset:
    name = "memtest"

    def __init__(self, root, split=None, **options):
        self.root, self.split = Path(root), split
        meta_file = self.root / "mem.json"
        if not meta_file.is_file():
            raise DatasetError(f"{meta_file}: missing")
        meta = json.loads(meta_file.read_text())
        self.n, self.seed = int(meta["n"]), int(meta["seed"])
        self.hw = tuple(meta.get("hw", (70, 100)))
        self.gt = bool(meta.get("gt", True))
        n = self.n if split in (None, "all") else int(str(split).split("_")[-1])
        self._keys = [f"seq/{i:05d} l" for i in range(min(n, self.n))]

    @property
    def keys(self):
        return list(self._keys)

    def __len__(self):
        return len(self._keys)

    def __getitem__(self, i):
        if not 0 <= i < len(self):
            raise IndexError(i)
        rng = np.random.default_rng([self.seed, i])
        h, w = self.hw
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        depth = None
        if self.gt:
            depth = rng.uniform(1.0, 60.0, (h, w)).astype(np.float32)
            depth[: h // 4] = 0.0
        K = np.array([[0.58 * w, 0, (w - 1) / 2], [0, 0.58 * w, (h - 1) / 2], [0, 0, 1.0]])
        return Sample(key=self._keys[i], image=img, K=K, depth_m=depth)


def register() -> None:
    DATASETS[MemDataset.name] = MemDataset


def make_root(path: Path, n: int, seed: int = 0, hw=(70, 100), gt: bool = True) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    (path / "mem.json").write_text(json.dumps({"n": n, "seed": seed, "hw": list(hw), "gt": gt}))
    return path


if __name__ == "__main__":
    from tests._helpers.reference import shorten_reference_speed

    register()
    shorten_reference_speed()  # as in the test session (tests/_helpers/reference.py)
    from dsdtool.cli import app

    sys.exit(app(sys.argv[1:], standalone_mode=True))
