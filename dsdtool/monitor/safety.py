"""How a monitor is judged on a stream (``dsdtool monitor --onsets``, ``--gt``, ``--hazard``).

Pure functions of per-frame arrays (frame order), so they apply to a finished ``frames.csv``.

**Shift timing** (``--onsets 40:80,120``): each item is the first shifted frame, with ``:END``
the first frame after the shift (without it the shift runs to the end of the stream). Frames
outside every shift are the ID frames. Per shift, the *detection delay* is the number of frames
from the onset to the first frame with the alarm on (0: on at the onset; missed: none before
the shift ends), and the *clearing delay* the frames from END to the first frame with the alarm
off again. A *false alarm* is an alarm raised (off -> on) on an ID frame; reported per 1,000 ID
frames beside the fraction of ID frames above the threshold, which the threshold promises to be
about 1 - TPR (5 % at ``--tpr 95``).

**Safety figures** (Guerin et al., "Unifying Evaluation of Machine Learning Safety Monitors",
ISSRE 2022) where a frame's ground truth is known: a frame is *hazardous* when its depth error
passes ``--hazard`` (default ``abs_rel>0.25``); the monitor *stops* a frame when its alarm is on.
With unit returns (an accepted hazardous frame costs 1, an accepted safe frame earns 1, a stopped
frame neither) over the N frames with ground truth:
``safety_gain = stopped hazardous / N`` (the hazard the monitor removes),
``residual_hazard = accepted hazardous / N`` (the hazard left),
``availability_cost = stopped safe / N`` (the work lost to needless stops), and
``hazards_stopped = stopped hazardous / hazardous`` (the share of hazards caught).
"""

from __future__ import annotations

import math
import operator
import re
from dataclasses import dataclass

import numpy as np

from dsdtool.core.errors import ConfigError

HAZARD_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
DEFAULT_HAZARD = "abs_rel>0.25"
_HAZARD = re.compile(r"^\s*([a-z_0-9]+)\s*(>=|<=|>|<)\s*([0-9.eE+-]+)\s*$")
_OPS = {">": operator.gt, ">=": operator.ge, "<": operator.lt, "<=": operator.le}


@dataclass(frozen=True)
class Hazard:
    """``METRIC OP VALUE``: a frame whose depth metric satisfies it is hazardous."""

    metric: str
    op: str
    value: float

    def text(self) -> str:
        return f"{self.metric}{self.op}{self.value:g}"

    def __call__(self, metrics: dict) -> bool:
        return bool(_OPS[self.op](float(metrics[self.metric]), self.value))


def parse_hazard(text: str | None) -> Hazard:
    m = _HAZARD.match(text or DEFAULT_HAZARD)
    if not m or m.group(1) not in HAZARD_METRICS:
        raise ConfigError(f"--hazard {text}: expected METRIC>VALUE or METRIC<VALUE with a metric of "
                          f"{', '.join(HAZARD_METRICS)} (e.g. abs_rel>0.25 or a1<0.8)")
    try:
        value = float(m.group(3))
    except ValueError:
        raise ConfigError(f"--hazard {text}: {m.group(3)!r} is not a number") from None
    return Hazard(m.group(1), m.group(2), value)


def parse_onsets(text: str | None) -> list[tuple[int, int | None]]:
    """``"40:80,120"`` -> [(40, 80), (120, None)]; ConfigError naming ``--onsets`` otherwise."""
    if not text:
        return []
    out = []
    for item in str(text).split(","):
        a, sep, b = item.strip().partition(":")
        try:
            start = int(a)
            end = int(b) if sep else None
        except ValueError:
            raise ConfigError(f"--onsets {text}: expected frame numbers START[:END], comma-separated (e.g. 40:80,120)") from None
        if start < 0 or (end is not None and end <= start):
            raise ConfigError(f"--onsets {text}: need 0 <= START < END, got {item.strip()}")
        out.append((start, end))
    out.sort()
    for (s0, e0), (s1, _) in zip(out, out[1:], strict=False):
        if e0 is None or e0 > s1:
            raise ConfigError(f"--onsets {text}: the shifts {s0}:{e0 or ''} and {s1} overlap")
    return out


def shifted_mask(n: int, onsets: list[tuple[int, int | None]]) -> np.ndarray:
    m = np.zeros(n, dtype=bool)
    for s, e in onsets:
        m[s:n if e is None else min(e, n)] = True
    return m


def raised(alarm: np.ndarray) -> np.ndarray:
    """Frames where the alarm goes on (off at the previous frame, or at the start)."""
    a = np.asarray(alarm, dtype=bool)
    prev = np.concatenate([[False], a[:-1]])
    return a & ~prev


def stream_figures(above: np.ndarray, alarm: np.ndarray, onsets: list[tuple[int, int | None]], *,
                   tpr: float | None) -> dict:
    """Detection and clearing delay per shift, false alarms per 1,000 ID frames, the ID flag rate."""
    above, alarm = np.asarray(above, dtype=bool), np.asarray(alarm, dtype=bool)
    n = alarm.size
    shifted = shifted_mask(n, onsets)
    ident = ~shifted
    shifts = []
    for s, e in onsets:
        if s >= n:
            shifts.append({"onset": s, "end": e, "detection_delay": None, "clearing_delay": None, "note": "after the stream"})
            continue
        stop = n if e is None else min(e, n)
        on = np.flatnonzero(alarm[s:stop])
        rec = {"onset": s, "end": e, "detection_delay": int(on[0]) if on.size else None,
               "detected": bool(on.size), "frames_in_alarm": float(alarm[s:stop].mean())}
        if e is not None and e < n and on.size:
            off = np.flatnonzero(~alarm[e:])
            rec["clearing_delay"] = int(off[0]) if off.size else None
        shifts.append(rec)
    n_id = int(ident.sum())
    false = int((raised(alarm) & ident).sum())
    out = {"id_frames": n_id, "shifted_frames": int(shifted.sum()), "shifts": shifts,
           "false_alarms": false, "false_alarms_per_1000_id_frames": 1000.0 * false / n_id if n_id else None,
           "id_fraction_above": float(above[ident].mean()) if n_id else None,
           "id_fraction_in_alarm": float(alarm[ident].mean()) if n_id else None}
    if tpr is not None:
        out["id_fraction_above_promised"] = round(1.0 - tpr, 6)
    return out


def safety_figures(hazardous: np.ndarray, stopped: np.ndarray) -> dict:
    """Safety Gain, Residual Hazard, Availability Cost (unit returns; see the module docstring)."""
    h = np.asarray(hazardous, dtype=bool)
    m = np.asarray(stopped, dtype=bool)
    n = h.size
    if n == 0:
        return {"frames_with_gt": 0}
    tp, fn, fp = int((h & m).sum()), int((h & ~m).sum()), int((~h & m).sum())
    return {"frames_with_gt": n, "hazardous": int(h.sum()), "safety_gain": tp / n, "residual_hazard": fn / n,
            "availability_cost": fp / n, "hazards_stopped": tp / (tp + fn) if tp + fn else math.nan,
            "stopped_hazardous": tp, "accepted_hazardous": fn, "stopped_safe": fp}


def rule_sweep(scores, rules, *, threshold: float, mean: float | None, std: float | None,
               onsets: list[tuple[int, int | None]], tpr: float | None) -> list[dict]:
    """Each alarm rule of ``rules`` (``--alarm`` texts) replayed on one stream's ``scores``:
    its detection and clearing delay per shift and its false alarms (the trade-off of
    docs/deployment.md). Rules that need the ID validation statistics are left out without them."""
    from dsdtool.monitor.alarms import parse_alarm, replay

    above = np.asarray([s is not None and s > threshold for s in scores], dtype=bool)
    out = []
    for text in rules:
        spec = parse_alarm(text)
        if spec.kind == "cusum" and (mean is None or not std):
            continue
        alarm = np.asarray(replay(spec, scores, threshold=threshold, mean=mean, std=std), dtype=bool)
        fig = stream_figures(above, alarm, onsets, tpr=tpr)
        first = fig["shifts"][0] if fig["shifts"] else {}
        out.append({"rule": spec.text(), "detection_delay": first.get("detection_delay"),
                    "clearing_delay": first.get("clearing_delay"), "false_alarms": fig["false_alarms"],
                    "false_alarms_per_1000_id_frames": fig["false_alarms_per_1000_id_frames"],
                    "id_fraction_in_alarm": fig["id_fraction_in_alarm"]})
    return out
