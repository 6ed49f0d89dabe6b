"""The Sample record, the Dataset protocol and the DATASETS registry.

Every format module registers one class here with :func:`register`; :func:`open_dataset`
is the one entry point (``dsdtool.data.open_dataset``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np

from dsdtool.errors import DatasetError


@dataclass(frozen=True)
class Sample:
    """One frame of a dataset.

    key: the sample key as the split file names it.
    image: (H, W, 3) uint8 RGB.
    K: (3, 3) float64 intrinsics of ``image`` in pixels.
    depth_m: (H, W) float32 z-depth in metres, 0 = no ground truth; None if the dataset has none.
    right: (H, W, 3) uint8 RGB right image of a rectified pair, if any.
    disp_px: (H, W) float32 disparity of the left image in px, 0 = invalid, if any.
    baseline_m: stereo baseline in metres, if any.
    fg_mask: (H, W) bool foreground mask (KITTI 2015 obj_map > 0), if any.
    pose: (4, 4) float64 camera-to-world in metres, if any.
    timestamp: seconds, if any.
    meta: format-specific extras (e.g. ground-truth provenance, navigation samples).
    """

    key: str
    image: np.ndarray
    K: np.ndarray
    depth_m: np.ndarray | None = None
    right: np.ndarray | None = None
    disp_px: np.ndarray | None = None
    baseline_m: float | None = None
    fg_mask: np.ndarray | None = None
    pose: np.ndarray | None = None
    timestamp: float | None = None
    meta: dict = field(default_factory=dict)


@runtime_checkable
class Dataset(Protocol):
    """A readable dataset: ``len(ds)``, ``ds.keys`` and ``ds[i] -> Sample``."""

    name: ClassVar[str]
    root: Path
    split: str | None

    @property
    def keys(self) -> list[str]: ...

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> Sample: ...


DATASETS: dict[str, Callable[..., Dataset]] = {}


def register(cls):
    """Class decorator: add a dataset class to DATASETS under ``cls.name``."""
    DATASETS[cls.name] = cls
    return cls


def _load_registry() -> None:
    # Importing the format modules registers them; done lazily, not at package import.
    import importlib

    for mod in ("kitti", "kitti2015", "cityscapes", "ddad", "midair", "folder"):
        try:
            importlib.import_module(f"dsdtool.data.{mod}")
        except ModuleNotFoundError as exc:
            if exc.name != f"dsdtool.data.{mod}":
                raise


def open_dataset(name: str, root, split: str | None = None, **options) -> Dataset:
    """Open dataset ``name`` at ``root`` with an optional split (bundled name or split-file path)."""
    _load_registry()
    if name not in DATASETS:
        raise DatasetError(f"unknown dataset {name!r}; choose one of {', '.join(sorted(DATASETS))}")
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"{root}: dataset root not found; pass the folder that holds the {name} data (see datasets/README.md)")
    return DATASETS[name](root, split=split, **options)
