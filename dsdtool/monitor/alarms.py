"""Alarm rules that turn per-frame scores into a decision (``dsdtool monitor --alarm``).

Both rules are causal (frame t decides on frames <= t only) and clear by the same rule that
raised them:

- ``k-of-n:K/N`` (default 3/5): the alarm is on at frame t while at least K of the last N
  frames (t included) scored above the threshold. The first N - 1 frames count the frames
  seen so far. K = N = 1 is the bare per-frame flag.
- ``cusum:H[,K[,CAP]]``: CUSUM (Page 1954) on the score standardised with the ID validation mean
  and standard deviation, ``z_t = (s_t - mu) / sd``; ``S_t = max(0, S_{t-1} + z_t - K)`` with
  ``S_0 = 0``; the alarm is on while ``S_t > H``. K (default 0.5) is the drift allowance: half
  the shift, in ID standard deviations, that the rule is tuned to catch soonest; H trades the
  detection delay against the mean time between false alarms. After a large shift S falls by at
  most K per ID frame, so the alarm stays on for (S_max - H) / K frames after the shift ends;
  CAP (>= H; none by default) bounds S there (``S_t = min(S_t, CAP)``) and so the clearing
  delay to (CAP - H) / K frames, without changing when the alarm is raised.

A frame without a score (it could not be decoded) leaves the state unchanged.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from dsdtool.core.errors import ConfigError

DEFAULT_ALARM = "k-of-n:3/5"
CUSUM_DRIFT = 0.5


@dataclass(frozen=True)
class AlarmSpec:
    """A parsed ``--alarm``: ``kind`` k-of-n (k, n) or cusum (h, drift)."""

    kind: str
    k: int = 3
    n: int = 5
    h: float = 5.0
    drift: float = CUSUM_DRIFT
    cap: float | None = None

    def text(self) -> str:
        if self.kind == "k-of-n":
            return f"k-of-n:{self.k}/{self.n}"
        return f"cusum:{self.h:g},{self.drift:g}" + ("" if self.cap is None else f",{self.cap:g}")


def parse_alarm(text: str | None) -> AlarmSpec:
    """``k-of-n:K/N`` or ``cusum:H[,K]`` -> AlarmSpec; ConfigError naming ``--alarm`` otherwise."""
    raw = (text or DEFAULT_ALARM).strip()
    kind, _, arg = raw.partition(":")
    kind = kind.strip().lower()
    hint = "expected k-of-n:K/N (e.g. k-of-n:3/5) or cusum:H[,K[,CAP]] (e.g. cusum:5,0.5)"
    try:
        if kind == "k-of-n":
            k_s, _, n_s = arg.partition("/")
            k, n = int(k_s), int(n_s)
            if not 1 <= k <= n:
                raise ConfigError(f"--alarm {raw}: need 1 <= K <= N, got K={k}, N={n}")
            return AlarmSpec("k-of-n", k=k, n=n)
        if kind == "cusum":
            parts = [x.strip() for x in arg.split(",")]
            if len(parts) > 3:
                raise ValueError(arg)
            h = float(parts[0])
            drift = float(parts[1]) if len(parts) > 1 and parts[1] else CUSUM_DRIFT
            cap = float(parts[2]) if len(parts) > 2 and parts[2] else None
            if not (math.isfinite(h) and h > 0 and math.isfinite(drift) and drift >= 0):
                raise ConfigError(f"--alarm {raw}: need H > 0 and K >= 0, got H={h:g}, K={drift:g}")
            if cap is not None and not (math.isfinite(cap) and cap >= h):
                raise ConfigError(f"--alarm {raw}: the cap must be >= H, got CAP={cap:g}, H={h:g}")
            return AlarmSpec("cusum", h=h, drift=drift, cap=cap)
    except ValueError:
        raise ConfigError(f"--alarm {raw}: {hint}") from None
    raise ConfigError(f"--alarm {raw}: {hint}")


class KOfN:
    """At least ``k`` of the last ``n`` frames above the threshold."""

    def __init__(self, spec: AlarmSpec, threshold: float):
        self.k, self.n, self.threshold = spec.k, spec.n, float(threshold)
        self.window: deque[bool] = deque(maxlen=spec.n)
        self.on = False

    def update(self, score: float | None) -> bool:
        if score is not None:
            self.window.append(float(score) > self.threshold)
            self.on = sum(self.window) >= self.k
        return self.on

    @property
    def statistic(self) -> float:
        """The number of frames above the threshold in the window."""
        return float(sum(self.window))


class Cusum:
    """One-sided CUSUM on the standardised score (upward shifts: higher = more OOD)."""

    def __init__(self, spec: AlarmSpec, mean: float, std: float):
        if not (math.isfinite(std) and std > 0):
            raise ConfigError(f"--alarm {spec.text()}: the ID validation scores have standard deviation {std!r}; "
                              "CUSUM needs a spread - use --alarm k-of-n:K/N or more validation images")
        self.h, self.drift, self.mean, self.std, self.cap = spec.h, spec.drift, float(mean), float(std), spec.cap
        self.s = 0.0
        self.on = False

    def update(self, score: float | None) -> bool:
        if score is not None:
            z = (float(score) - self.mean) / self.std
            self.s = max(0.0, self.s + z - self.drift)
            if self.cap is not None:
                self.s = min(self.s, self.cap)
            self.on = self.s > self.h
        return self.on

    @property
    def statistic(self) -> float:
        """S_t."""
        return self.s


def make_alarm(spec: AlarmSpec, *, threshold: float, mean: float | None, std: float | None):
    """The rule of ``spec``; CUSUM needs the ID validation mean and std (ConfigError without them)."""
    if spec.kind == "k-of-n":
        return KOfN(spec, threshold)
    if mean is None or std is None:
        raise ConfigError(f"--alarm {spec.text()}: CUSUM standardises with the ID validation scores' mean and std, "
                          "and this model has none; fit it with --val-cache, or pass --threshold-from a validation scores.csv")
    return Cusum(spec, mean, std)


def replay(spec: AlarmSpec, scores, *, threshold: float, mean: float | None = None, std: float | None = None) -> list[bool]:
    """The alarm state after each score of ``scores`` (None = a frame without a score)."""
    rule = make_alarm(spec, threshold=threshold, mean=mean, std=std)
    return [rule.update(s) for s in scores]
