"""Input checks shared by the metric modules (pure numpy)."""

from __future__ import annotations

import numpy as np


def as_finite_1d(x, name: str) -> np.ndarray:
    """Return ``x`` as a 1-D float64 array, or raise ValueError naming ``name``."""
    a = np.asarray(x, dtype=np.float64).ravel()
    if a.size == 0:
        raise ValueError(f"{name} is empty: at least one value is needed")
    bad = ~np.isfinite(a)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name} holds {int(bad.sum())} NaN/inf value(s) (first at index {i}: {a[i]}); "
            "remove or fix them before computing metrics"
        )
    return a


def as_finite_map(x, name: str) -> np.ndarray:
    """Return ``x`` as a float64 array (any shape) with no NaN/inf, or raise ValueError."""
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0:
        raise ValueError(f"{name} is empty")
    bad = ~np.isfinite(a)
    if bad.any():
        raise ValueError(f"{name} holds {int(bad.sum())} NaN/inf value(s); fix them first")
    return a


def same_shape(a: np.ndarray, b: np.ndarray, name_a: str, name_b: str) -> None:
    """Raise ValueError unless ``a`` and ``b`` have the same shape."""
    if a.shape != b.shape:
        raise ValueError(
            f"{name_a} has shape {a.shape} but {name_b} has shape {b.shape}; "
            "resize the prediction to the ground-truth size first"
        )
