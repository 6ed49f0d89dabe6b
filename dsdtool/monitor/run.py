"""``dsdtool monitor``: a depth network and one fitted detector on a live stream, with an alarm.

Per frame: the network's prediction, the detector's score of ``--variant``, whether it is
above the threshold (picked on ID validation data only, :mod:`dsdtool.monitor.model`) and the
alarm state (:mod:`dsdtool.monitor.alarms`). Outputs under ``--out``:

- ``frames.csv``: one row per frame, appended and flushed as it goes (a killed run leaves every
  finished row): ``frame, source, score, above, alarm, latency_ms, mde_ms, detector_ms,
  statistic, error`` (+ ``abs_rel, hazardous`` with ``--gt``). ``latency_ms`` runs from the
  decoded frame to the decision (resize, network, detector, alarm); ``mde_ms`` is the resize and
  the network, ``detector_ms`` the detector; ``statistic`` is the alarm rule's (frames above in
  the window, or the CUSUM sum); a frame that could not be decoded has an ``error`` and no score.
- ``events.csv``: ``frame, source, event (on|off), score, statistic``, appended as they happen.
- ``summary.json``: frames, scored frames, errors, alarms raised, the fraction above the
  threshold, latency p50/p95/p99, the device, the threshold and its origin, the alarm rule,
  and with ``--onsets`` / ``--gt`` the stream and safety figures of :mod:`dsdtool.monitor.safety`.
- ``config.json`` (what the run was asked), and with ``--overlay`` ``overlay/<frame>.png``
  strips (image | depth | the detector's map | the alarm state).

A rerun with the same config continues after the last row of ``frames.csv`` (the alarm state is
replayed from its scores); another config needs ``--overwrite``. Ctrl-C (SIGINT) or SIGTERM (``kill``,
``docker stop``, systemd) stops after the frame in progress with every file written
(``summary.json`` says ``"interrupted": true`` and which signal; exit code 130 or 143); a second
signal stops at once, dropping the frame in progress (:class:`StopSignals`). A signal the parent
process ignores stays ignored, as POSIX has it: a job started with ``&`` from a script or under
``nohup`` ignores SIGINT, so stop it with SIGTERM.
"""

from __future__ import annotations

import json
import logging
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dsdtool.core.config import to_dict
from dsdtool.core.errors import ConfigError
from dsdtool.core.outputs import atomic_write_text, ensure_out_dir
from dsdtool.monitor import alarms as alarm_rules
from dsdtool.monitor import safety
from dsdtool.monitor.records import read_rows, to_float

log = logging.getLogger(__name__)

RESUME_KEYS = ("source", "mde", "detector", "model", "layer", "variant", "threshold", "threshold_from", "tpr",
               "alarm", "gt", "hazard", "mde_format", "taps", "mde_size", "mde_output", "mde_normalize", "seed")


@dataclass(frozen=True)
class MonitorConfig:
    """`dsdtool monitor`: see the module docstring; ``model`` may be an exported ``.onnx`` file."""

    source: str
    out: Path
    model: Path
    mde: Path | None = None
    detector: str | None = None
    layer: str | None = None
    variant: str | None = None
    threshold: float | None = None
    threshold_from: str | None = None
    tpr: float = 95.0
    alarm: str = alarm_rules.DEFAULT_ALARM
    gt: Path | None = None
    hazard: str = safety.DEFAULT_HAZARD
    onsets: str | None = None
    overlay: bool = False
    strict: bool = False
    limit: int | None = None
    device: str = "cpu"
    seed: int = 0
    overwrite: bool = False
    mde_format: str | None = None
    taps: str | None = None
    mde_size: str | None = None
    mde_output: str | None = None
    mde_normalize: str | None = None

    def check(self) -> tuple:
        spec = alarm_rules.parse_alarm(self.alarm)
        hazard = safety.parse_hazard(self.hazard)
        onsets = safety.parse_onsets(self.onsets)
        if self.limit is not None and self.limit < 1:
            raise ConfigError(f"--limit {self.limit}: the number of frames to monitor, at least 1")
        onnx = Path(self.model).suffix.lower() == ".onnx"
        if not onnx and (self.mde is None or not self.detector):
            raise ConfigError("--mde and --detector: the PyTorch path needs the depth network and the detector's name "
                              "(or pass an exported --model FILE.onnx)")
        return spec, hazard, onsets


class Interrupted(KeyboardInterrupt):
    """The monitor stopped by a signal; ``signum`` makes the CLI's exit code (128 + it)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopSignals:
    """SIGINT and SIGTERM as a request to stop after the frame in progress; a second one stops at once.

    A context manager; inside it ``requested`` holds the first signal's number (or None). A
    signal whose handler is not the default one when entering (ignored by the parent, or
    another handler) is left alone. Only in the main thread (Python delivers signals there).
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.requested: int | None = None
        self._before: dict = {}

    def _handler(self, signum, frame):
        if self.requested is not None:
            raise Interrupted(signum)
        self.requested = signum
        log.warning("monitor: %s; stopping after the frame in progress (again to stop now)", signal.Signals(signum).name)

    def __enter__(self):
        import threading

        if threading.current_thread() is not threading.main_thread():
            return self
        for sig in self.SIGNALS:
            now = signal.getsignal(sig)
            if now in (signal.SIG_DFL, signal.default_int_handler):
                self._before[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        for sig, before in self._before.items():
            signal.signal(sig, before)
        return False


def _percentiles(values) -> dict:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"p50": None, "p95": None, "p99": None, "mean": None}
    p = np.percentile(v, [50, 95, 99])
    return {"p50": round(float(p[0]), 3), "p95": round(float(p[1]), 3), "p99": round(float(p[2]), 3),
            "mean": round(float(v.mean()), 3)}


def _resume_point(cfg: MonitorConfig, out: Path, source) -> list[dict]:
    """The finished rows to continue after ([] for a fresh run); ConfigError when the folder holds another run."""
    from dsdtool.core.outputs import remove_files

    frames, cfg_file = out / "frames.csv", out / "config.json"
    if cfg.overwrite:
        remove_files(frames, out / "events.csv", out / "summary.json")
        return []
    if not frames.is_file():
        return []
    try:
        before = json.loads(cfg_file.read_text())
    except (OSError, ValueError):
        before = {}
    now = to_dict(cfg)
    changed = [k for k in RESUME_KEYS if str(before.get(k)) != str(now.get(k))]
    if changed:
        raise ConfigError(f"{out}: holds a monitor run with other {', '.join('--' + k.replace('_', '-') for k in changed)}; "
                          "pass another --out, or --overwrite to start again")
    if not source.resumable:
        raise ConfigError(f"{out}: holds a run of camera {cfg.source}, which cannot be resumed; pass another --out or --overwrite")
    return read_rows(frames)


def build_engine(cfg: MonitorConfig):
    """The engine of ``cfg``: an exported ``.onnx`` model through onnxruntime, else PyTorch."""
    if Path(cfg.model).suffix.lower() == ".onnx":
        from dsdtool.monitor.onnx_engine import OnnxEngine

        return OnnxEngine(cfg)
    from dsdtool.monitor.frames_out import TorchEngine

    return TorchEngine(cfg)


def run_monitor(cfg: MonitorConfig, *, quiet: bool = False) -> dict:
    """Monitor ``cfg.source``; returns the summary (also written to ``summary.json``)."""
    from dsdtool.core.lock import locked
    from dsdtool.monitor.frames_out import FrameWriter
    from dsdtool.monitor.source import FrameCheck, Source

    spec, hazard, onsets = cfg.check()
    source = Source(cfg.source)
    out = ensure_out_dir(cfg.out)
    try:
        with locked(out / "frames.csv", what="monitor output"):
            done = _resume_point(cfg, out, source)
            engine = build_engine(cfg)
            atomic_write_text(out / "config.json", json.dumps(to_dict(cfg), indent=2, sort_keys=True, default=str) + "\n")
            rule = alarm_rules.make_alarm(spec, threshold=engine.op.threshold, mean=engine.op.val_mean, std=engine.op.val_std)
            for r in done:
                rule.update(to_float(r.get("score")))
            start = int(done[-1]["frame"]) + 1 if done else 0
            writer = FrameWriter(out, cfg, engine, hazard, with_gt=cfg.gt is not None)
            stop_sig = None
            t_run = time.perf_counter()
            with StopSignals() as stop:
                try:
                    writer.loop(source, start, rule, FrameCheck(cfg.strict), quiet=quiet,
                                should_stop=lambda: stop.requested is not None)
                    stop_sig = stop.requested
                except KeyboardInterrupt as exc:
                    stop_sig = getattr(exc, "signum", signal.SIGINT)
                finally:
                    writer.close()
                if stop_sig is not None:
                    log.warning("monitor: stopped by %s; every finished frame is in %s",
                                signal.Signals(stop_sig).name, out / "frames.csv")
                summary = summarize(out, cfg, engine, spec, onsets, seconds=time.perf_counter() - t_run,
                                    interrupted=stop_sig is not None)
                if stop_sig is not None:
                    summary["stopped_by"] = signal.Signals(stop_sig).name
                atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=str) + "\n")
    finally:
        source.close()
    if stop_sig is not None:
        raise Interrupted(stop_sig)
    return summary


def summarize(out: Path, cfg: MonitorConfig, engine, spec, onsets, *, seconds: float, interrupted: bool) -> dict:
    """summary.json of the rows in ``frames.csv``."""
    rows = read_rows(out / "frames.csv")
    scored = [r for r in rows if to_float(r.get("score")) is not None]
    above = np.array([r["above"] == "1" for r in rows], dtype=bool)
    alarm = np.array([r["alarm"] == "1" for r in rows], dtype=bool)
    summary = {
        "frames": len(rows), "scored_frames": len(scored), "errors": len(rows) - len(scored),
        "alarms_raised": int(safety.raised(alarm).sum()), "fraction_above": float(above[[to_float(r.get("score")) is not None for r in rows]].mean()) if scored else None,
        "fraction_in_alarm": float(alarm.mean()) if rows else None,
        "latency_ms": _percentiles(to_float(r["latency_ms"]) for r in scored),
        "mde_ms": _percentiles(to_float(r["mde_ms"]) for r in scored),
        "detector_ms": _percentiles(to_float(r["detector_ms"]) for r in scored),
        "device": engine.device, "path": engine.path, "detector": engine.detector_name, "variant": engine.op.variant,
        "threshold": engine.op.threshold, "threshold_origin": engine.op.origin, "operating_point": engine.op.as_dict(),
        "alarm": spec.text(), "network": engine.network, "source": cfg.source, "interrupted": interrupted,
        "seconds_this_run": round(seconds, 3),
    }
    if onsets:
        summary["stream"] = safety.stream_figures(above, alarm, onsets, tpr=engine.op.tpr)
    if cfg.gt is not None:
        have = [i for i, r in enumerate(rows) if r.get("hazardous") in ("0", "1")]
        summary["safety"] = {"hazard": safety.parse_hazard(cfg.hazard).text(), "decision": "alarm on",
                             **safety.safety_figures(np.array([rows[i]["hazardous"] == "1" for i in have], dtype=bool),
                                                     alarm[have])}
    return summary
