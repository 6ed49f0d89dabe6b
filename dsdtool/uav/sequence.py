"""Sequences of frames: frame numbers from sample keys, reference frames, causal scale smoothing."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

_TOKEN = re.compile(r"[^/\s]+")


@dataclass(frozen=True)
class FrameKey:
    """A sample key split into its sequence and frame number.

    The frame number is the last all-digit token of the key (tokens are separated by "/" or
    whitespace): KITTI "2011_09_26/2011_09_26_drive_0001_sync 0000000069 l" -> frame 69 of
    sequence "2011_09_26/2011_09_26_drive_0001_sync l"; Mid-Air
    "Kite_training/sunny/trajectory_0000/000004" -> frame 4.
    """

    key: str
    sequence: str
    frame: int
    _start: int
    _width: int  # characters of the frame token in the key (0: the key has no frame number)
    _padded: bool  # the token is zero-padded to its width ("0000000069"), else plain ("69")

    def neighbour(self, offset: int) -> str | None:
        """The key of frame ``frame + offset`` in the same sequence (None below frame 0 or without a number)."""
        f = self.frame + offset
        if f < 0 or self._width == 0:
            return None
        num = f"{f:0{self._width}d}" if self._padded else str(f)
        return f"{self.key[: self._start]}{num}{self.key[self._start + self._width :]}"


def parse_key(key: str) -> FrameKey:
    """Split a sample key into sequence and frame number; keys without a number form their own sequence."""
    digits = [m for m in _TOKEN.finditer(key) if m.group().isdigit()]
    if not digits:
        return FrameKey(key, key, 0, len(key), 0, False)
    m = digits[-1]
    # The key without its frame token, separators tidied: "seq_a/000004" -> "seq_a".
    seq = re.sub(r"\s+", " ", re.sub(r"/+", "/", f"{key[: m.start()]} {key[m.end():]}")).strip(" /")
    seq = seq.replace("/ ", "/").replace(" /", "/")
    tok = m.group()
    return FrameKey(key, seq, int(tok), m.start(), len(tok), len(tok) > 1 and tok.startswith("0"))


def group_sequences(keys: list[str]) -> dict[str, list[FrameKey]]:
    """Keys grouped by sequence (first-seen order), each sorted by frame number."""
    groups: dict[str, list[FrameKey]] = {}
    for k in keys:
        fk = parse_key(k)
        groups.setdefault(fk.sequence, []).append(fk)
    for seq in groups.values():
        seq.sort(key=lambda f: f.frame)
    return groups


class CausalSmoother:
    """Causal smoothing of a scale series in the log domain, held through frames without a scale.

    method: "none", "median" (running median of the last ``window`` valid scales) or "ema"
    (exponential moving average of log scale with weight ``alpha`` on the newest). ``update``
    returns (smoothed scale or NaN before the first valid one, held = True if the frame had no
    scale of its own and the last smoothed value was carried over).
    """

    def __init__(self, method: str = "none", *, window: int = 5, alpha: float = 0.3):
        if method not in ("none", "median", "ema"):
            raise ValueError(f"method must be none, median or ema, got {method!r}")
        self.method, self.window, self.alpha = method, int(window), float(alpha)
        self._logs: list[float] = []
        self._ema: float | None = None

    def update(self, scale: float) -> tuple[float, bool]:
        valid = np.isfinite(scale) and scale > 0
        if valid:
            ls = float(np.log(scale))
            self._logs = (self._logs + [ls])[-self.window :]
            self._ema = ls if self._ema is None else self.alpha * ls + (1 - self.alpha) * self._ema
        if not self._logs:
            return float("nan"), False
        if self.method == "none":
            cur = self._logs[-1]
        elif self.method == "median":
            cur = float(np.median(self._logs))
        else:
            cur = self._ema
        return float(np.exp(cur)), not valid
