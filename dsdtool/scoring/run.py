"""The generic score runner: any registered detector, any cache -> ``scores.csv``.

``run_score(cfg)`` opens the cache, loads the fitted detector(s) from ``cfg.model`` (a
detector folder, a folder of per-layer folders such as ``i2i/X0..X4``, or for ``i2i`` a
released pix2pix ``latest_net_G.pth``), scores every sample, appends the rows
(dataset, split, key, detector, variant, score; higher = more OOD) with
:func:`dsdtool.scoring.scores_file.append_scores`, and records the run (config, seconds, images/s) as one
JSON line in ``<out>.runs.jsonl`` (written with the rows, under the scores file's lock).

Per-pixel maps (``--maps DIR``; i2i, ts, imgdec, post, drop, log): one float16 ``.npy`` per
sample (``DIR/<variant group>/<row>.npy``, shape (H, W), disparity units), an ``index.csv``
(row, key, file) and a colour PNG of the first few; the ``.npy`` files are written by a
background thread (:mod:`dsdtool.scoring.maps`), all of them on disk when a detector's scoring
ends, fails or is interrupted.

Under torchrun (``WORLD_SIZE`` > 1) each rank scores its batch-aligned share of the rows on
its own device (a view of the cache, :meth:`dsdtool.cache.FeatureCache.rows`); rank 0 gathers
the scores and the map indexes and writes ``scores.csv``, ``index.csv`` and the PNGs: the same
rows in the same order as one process writes. ``amp`` (bf16, fp16) changes the compute dtype
of the detector's forward passes; scores stay float64.

Thresholds: the operating point at 95 % ID TPR is picked on an **ID validation** scores file
only (:func:`thresholds_from_scores`, via ``dsdtool.metrics.threshold_at_tpr``): a sample is
flagged OOD when its score is above the threshold. With ``threshold_from`` the run writes
``<out stem>.thresholds.json`` (threshold, target and achieved TPR, source split) and
``<out stem>.flags.csv`` (key, detector, variant, score, threshold, ood).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dsdtool.compute import distributed
from dsdtool.compute.devices import autocast, check_amp, check_device, setup_backends
from dsdtool.core.config import to_dict
from dsdtool.core.errors import CheckpointError, ConfigError
from dsdtool.core.outputs import atomic_write_csv, atomic_write_text
from dsdtool.scoring.maps import MapWriter
from dsdtool.scoring.scores_file import append_scores, score_frame
from dsdtool.scoring.thresholds import apply_thresholds, load_thresholds


@dataclass(frozen=True)
class ScoreConfig:
    """`dsdtool score NAME` (alias `baselines score NAME`): per-image OOD scores of one cache.

    ``options``: score-time overrides of the detector's config (e.g. LR ``steps``);
    ``maps``: folder for per-pixel maps (the detectors that have them); ``threshold_from``: an ID validation
    scores.csv or a thresholds JSON, giving the 95 %-TPR operating point per variant.
    """

    cache: Path
    model: Path
    detector: str = "i2i"
    out: Path = Path("scores.csv")
    maps: Path | None = None
    maps_png: int = 8
    maps_vmax: float = 0.0
    threshold_from: Path | None = None
    threshold_split: tuple[str, str] | None = None
    tpr: float = 0.95
    options: dict = dataclasses.field(default_factory=dict)
    device: str = "cpu"
    batch_size: int = 16
    seed: int = 0
    amp: str = "off"
    cudnn_benchmark: bool = False

    def __post_init__(self):
        if self.batch_size < 1:
            raise ConfigError(f"--batch-size: expected >= 1, got {self.batch_size}")
        if self.maps_png < 0:
            raise ConfigError(f"--maps-png: expected >= 0, got {self.maps_png}")
        if self.maps_vmax < 0:
            raise ConfigError(f"--maps-vmax: expected >= 0 (0 = per-run 99th percentile), got {self.maps_vmax}")
        if not 0.0 < self.tpr <= 1.0:
            raise ConfigError(f"--tpr: expected (0, 1], got {self.tpr}")
        check_device(self.device)
        check_amp(self.amp, self.device)


log = logging.getLogger(__name__)


def score_detector(name: str | None, detector: str | None) -> str:
    """The detector of ``dsdtool score NAME`` or ``score --detector NAME`` (given both, they must
    agree); the config's default when neither is given."""
    if name is not None and detector is not None and name != detector:
        raise ConfigError(f"NAME {name} and --detector {detector}: two detectors; give one of them")
    return name or detector or ScoreConfig.detector


# --- loading fitted detectors ----------------------------------------------------------------


def load_detectors(model: Path, detector: str) -> list:
    """The fitted detector(s) of ``detector`` at ``model`` (a folder, a parent of folders, or a .pth)."""
    from dsdtool.detectors.registry import get_detector
    from dsdtool.detectors.storage import DETECTOR_FILE, read_detector_meta

    cls = get_detector(detector)
    model = Path(model)
    if model.is_file():
        if detector == "i2i" and model.suffix in (".pth", ".pt"):
            return [cls.from_pix2pix(model)]
        raise CheckpointError(f"{model}: a file; --model takes a fitted detector folder"
                              + (" (or a pix2pix latest_net_G.pth)" if detector == "i2i" else ""))
    if not model.is_dir():
        raise CheckpointError(f"{model}: no such model folder; fit one with `dsdtool fit {detector} --out DIR`")
    if (model / DETECTOR_FILE).is_file():
        return [cls.load(model)]
    subs = sorted(p for p in model.iterdir() if (p / DETECTOR_FILE).is_file())
    if not subs:
        raise CheckpointError(f"{model}: no {DETECTOR_FILE} in it or its sub-folders; not a fitted detector folder - pass "
                              f"the --out of `dsdtool fit {detector}`")
    mine = [p for p in subs if read_detector_meta(p)["detector"] == detector]
    if not mine:
        found = sorted({read_detector_meta(p)["detector"] for p in subs})
        raise CheckpointError(f"{model}: holds {', '.join(found)} detector(s), none of {detector!r}; pass --detector {found[0]}")
    return [cls.load(p) for p in mine]


# --- the run ---------------------------------------------------------------------------------


def run_score(cfg: ScoreConfig, *, quiet: bool = False) -> dict:
    """Score ``cfg.cache`` with the fitted ``cfg.detector`` at ``cfg.model``; append to ``cfg.out``.

    Returns a summary: n, variants, seconds, images_per_s, per-variant mean score and (with
    thresholds) the flagged fraction, also in percent (``flagged_percent``) as printed. Under
    torchrun every rank scores its share and rank 0 writes; every rank returns rank 0's summary.
    """
    dist = distributed.context()
    if not dist.active:
        return _run_score(cfg, quiet=quiet, dist=dist)
    with distributed.session(cfg.device):  # a caller's process group stays the caller's
        return _run_score(cfg, quiet=quiet or not dist.is_main, dist=dist)


def _score_rows(det, cache, cfg: ScoreConfig, device: str, maps, quiet: bool, dist) -> dict[str, np.ndarray]:
    """One detector's scores of every row of ``cache``: in this process, or shared out over the ranks."""
    from dsdtool.cache.shards import shard_rows

    def score(part):
        with autocast(device, cfg.amp):
            return det.score(part, device=device, batch_size=cfg.batch_size, quiet=quiet, maps=maps, seed=cfg.seed)

    if not dist.active or cache.n == 0:
        return score(cache)
    # Shares aligned to whole batches (LR batches by parallel_images): every batch holds the
    # rows it holds in one process, so the gathered scores are bit-identical to one process's.
    align = math.lcm(int(cfg.batch_size), int(getattr(det.cfg, "parallel_images", 1) or 1))
    start, stop = shard_rows(cache.n, align, *dist.shard)
    parts = distributed.gather_or_raise(lambda: score(cache.rows(start, stop)) if stop > start else {},
                                        f"score {det.name}")
    variants = next(p for p in parts if p)
    return {v: np.concatenate([p[v] for p in parts if p]) for v in variants}


def _score_rows_and_maps(det, cache, cfg: ScoreConfig, device: str, maps, quiet: bool, dist) -> dict[str, np.ndarray]:
    """:func:`_score_rows`, then every map handed to the writer threads is on disk, also when the
    scoring failed or was interrupted (their failure is raised unless that one is on its way)."""
    done = False
    try:
        scores = _score_rows(det, cache, cfg, device, maps, quiet, dist)
        done = True
        return scores
    finally:
        if maps is not None:
            maps.finish(raise_errors=done)


def _run_score(cfg: ScoreConfig, *, quiet: bool, dist) -> dict:
    import pandas as pd

    from dsdtool.cache.reader import FeatureCache

    out = Path(cfg.out)
    if out.suffix.lower() != ".csv":
        raise ConfigError(f"--out {out}: expected a scores .csv file to append to")
    cache = FeatureCache.open(cfg.cache)
    dets = load_detectors(cfg.model, cfg.detector)
    th = None
    if cfg.threshold_from is not None:
        th = load_thresholds(cfg.threshold_from, tpr=cfg.tpr, split=cfg.threshold_split)
        here = f"{cache.attrs.get('dataset')}:{cache.attrs.get('split')}"
        if th.get("id_split") == here:
            log.warning("thresholds were picked on %s, the split being scored: pick them on an ID validation split", here)
    device = distributed.rank_device(cfg.device, dist)
    setup_backends(device, cfg.cudnn_benchmark)
    maps = (MapWriter(cfg.maps, cache.keys, n_png=cfg.maps_png, vmax=cfg.maps_vmax, detector=cfg.detector,
                      cache=Path(cfg.cache).resolve(), defer=dist.active) if cfg.maps else None)
    frames, records, summary_variants, seconds = [], [], {}, 0.0
    for det in dets:
        det.with_options(cfg.options)
        t0 = time.perf_counter()
        scores = _score_rows_and_maps(det, cache, cfg, device, maps, quiet, dist)
        dt = time.perf_counter() - t0
        seconds += dt
        frames.append(score_frame(cache, det.name, scores))
        summary_variants.update({variant: float(np.mean(s)) for variant, s in scores.items()})
        records.append({"config": to_dict(cfg), "model": det.fit_info.get("model_dir"), "detector": det.name,
                        "detector_config": to_dict(det.cfg), "cache": str(cache.path), "n": cache.n,
                        "variants": list(scores), "seconds": round(dt, 3),
                        "seconds_per_image": round(dt / cache.n, 6), "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                        **({"world_size": dist.world_size} if dist.active else {})})
        log.info("%s %s: %d images in %.2f s (%.2f images/s)", det.name, det.fit_info.get("model_dir"),
                 cache.n, dt, cache.n / dt if dt > 0 else float("inf"))
    summary = {"n": cache.n, "detector": cfg.detector, "variants": summary_variants, "seconds": round(seconds, 3),
               "images_per_s": round(cache.n * len(dets) / seconds, 3) if seconds > 0 else None, "out": str(out)}
    rows = pd.concat(frames, ignore_index=True)
    if not dist.active:
        return _write_results(cfg, rows, records, summary, th)
    map_parts = distributed.gather_or_raise(lambda: maps.parts() if maps is not None else [], "score maps")

    def write():
        if maps is not None:
            maps.join(map_parts)
        return _write_results(cfg, rows, records, summary, th)

    return distributed.gather_or_raise(lambda: write() if dist.is_main else None, "score (rank 0 writing)")[0]


def _write_results(cfg: ScoreConfig, rows, records: list[dict], summary: dict, th: dict | None) -> dict:
    """Append the rows and run records to ``cfg.out``; with thresholds, the flags and thresholds files."""
    out = Path(cfg.out)
    append_scores(out, rows, runs=records)  # the rows and the run records under one lock
    if th is not None:
        flags = apply_thresholds(rows, th, cfg.threshold_from)
        stem = out.with_suffix("")
        atomic_write_csv(Path(f"{stem}.flags.csv"), flags, float_format="%.9g")
        atomic_write_text(Path(f"{stem}.thresholds.json"), json.dumps(th, indent=2) + "\n")
        summary["flagged"] = {v: float(g["ood"].mean()) for v, g in flags.groupby("variant")}
        summary["flagged_percent"] = {v: 100.0 * f for v, f in summary["flagged"].items()}
    return summary
