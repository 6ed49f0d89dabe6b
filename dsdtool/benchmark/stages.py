"""The resumable stage runner of ``dsdtool demo``: declared stages, fingerprinted, resumed, timed.

A :class:`Stage` names what it reads and the options it depends on; :func:`run_stages` runs a
list of them in order, writes a marker per stage (``<home>/stages/<name>.json``: fingerprint,
seconds, result) and reuses a stage whose marker holds its fingerprint. A stage may keep its
marker in a ``home`` folder of its own, so that several runs share its work (the bench size's
world, rendered and trained once for every detector seed).
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dsdtool.core.outputs import atomic_write_text

log = logging.getLogger(__name__)


def _fingerprint(payload: dict) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _jsonable(value):
    """``value`` as it reads back from a stage marker (paths and the like become strings)."""
    return json.loads(json.dumps(value, default=str))


@dataclass(frozen=True)
class Stage:
    """One resumable step of the demo, as :func:`run_stages` runs it.

    name: its marker (``OUT/stages/<name>.json``) and the key of its result and seconds.
    run: the results of the earlier stages by name -> this stage's result (JSON-able, paths as
    strings: it is stored in the marker and read back from there when the stage is reused).
    reads: the stage whose fingerprint this one's covers (a name), or the stages whose
    fingerprints it covers in that order (a tuple); every stage it takes results from reaches
    it through these. options: the rest of what its fingerprint covers (JSON-able).
    outputs: the files and folders it owns, removed when its marker is stale. home: the folder
    whose ``stages/`` holds its marker (None: the run's own ``out``).
    """

    name: str
    run: Callable[[dict[str, Any]], Any]
    reads: str | tuple[str, ...] = ()
    options: dict = field(default_factory=dict)
    outputs: tuple[Path, ...] = ()
    home: Path | None = None

    def upstream(self) -> tuple[str, ...]:
        return (self.reads,) if isinstance(self.reads, str) else tuple(self.reads)

    def fingerprint(self, fingerprints: dict[str, str]) -> str:
        """16 hex digits of sha256 over the name, the options and the fingerprints it reads."""
        if isinstance(self.reads, str):
            up = {"up": fingerprints[self.reads]}
        else:
            up = {"up": [fingerprints[r] for r in self.reads]} if self.reads else {}
        return _fingerprint({"stage": self.name, **up, **self.options})


@dataclass
class StageRun:
    """What :func:`run_stages` did, per stage name in running order."""

    results: dict[str, Any] = field(default_factory=dict)
    fingerprints: dict[str, str] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)  # this run (0 for a reused stage)
    seconds_when_run: dict[str, float] = field(default_factory=dict)  # the run that did it


def _check_stages(stages: list[Stage]) -> None:
    seen: set[str] = set()
    for stage in stages:
        if stage.name in seen:
            raise ValueError(f"demo stages: {stage.name!r} is listed twice")
        missing = [r for r in stage.upstream() if r not in seen]
        if missing:
            raise ValueError(f"demo stage {stage.name!r} reads {', '.join(missing)}, which does not run before it")
        seen.add(stage.name)


def _reusable(marker: Path, fp: str, stage: Stage, tag: str) -> dict | None:
    """The marker's record if it holds ``fp``; a stale marker goes, with the stage's outputs."""
    if not marker.is_file():
        return None  # never run, or killed midway: its partial outputs stay for its own resume
    rec = json.loads(marker.read_text())
    if rec.get("fingerprint") == fp:
        return rec
    log.info("%s: options changed since the last run; removing its outputs", tag)
    for path in map(Path, stage.outputs):
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
    marker.unlink()
    return None


def run_stages(stages: list[Stage], out: Path, *, label: str = "demo") -> StageRun:
    """Run ``stages`` in order with markers under ``out/stages/``; numbers, resumes and times them.

    ``label`` names the run in the log lines ("demo stage 3/12 extract ...").

    A stage's fingerprint covers its options and the fingerprints of the stages it reads, so a
    changed option reruns that stage and every stage downstream of it, and nothing else. A stage
    whose marker holds its fingerprint is reused (its result read back, 0 s this run).
    """
    _check_stages(stages)
    run = StageRun()
    for index, stage in enumerate(stages, 1):
        fp = run.fingerprints[stage.name] = stage.fingerprint(run.fingerprints)
        tag = f"{label} stage {index}/{len(stages)} {stage.name}"
        marker_dir = Path(stage.home if stage.home is not None else out) / "stages"
        marker_dir.mkdir(parents=True, exist_ok=True)
        marker = marker_dir / f"{stage.name}.json"
        rec = _reusable(marker, fp, stage, tag)
        if rec is not None:
            log.info("%s: done before, reused", tag)
            run.results[stage.name], run.seconds[stage.name] = rec.get("result"), 0.0
            run.seconds_when_run[stage.name] = float(rec.get("seconds", 0.0))
            continue
        log.info("%s ...", tag)
        t0 = time.perf_counter()
        result = _jsonable(stage.run(run.results))  # what a later run reads back from the marker
        dt = time.perf_counter() - t0
        atomic_write_text(marker, json.dumps({"fingerprint": fp, "seconds": round(dt, 2), "result": result},
                                             indent=2, default=str) + "\n")
        run.results[stage.name] = result
        run.seconds[stage.name] = run.seconds_when_run[stage.name] = dt
        log.info("%s: %.1f s", tag, dt)
    return run


def recorded_seconds(home) -> dict[str, float]:
    """{stage: seconds of the run that did it} from the markers under ``home/stages``, in the order they were written."""
    markers = sorted((Path(home) / "stages").glob("*.json"), key=lambda p: p.stat().st_mtime)
    return {m.stem: float(json.loads(m.read_text()).get("seconds", float("nan"))) for m in markers}
