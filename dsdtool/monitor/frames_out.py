"""The frame loop of ``dsdtool monitor`` (:mod:`dsdtool.monitor.run` states the outputs) and the
PyTorch engine that scores a frame (:class:`TorchEngine`; an exported file's is
:mod:`dsdtool.monitor.onnx_engine`)."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from dsdtool.core.errors import ConfigError

log = logging.getLogger(__name__)


class TorchEngine:
    """The network and the detector in this process (:class:`dsdtool.monitor.scorer.FrameScorer`)."""

    path = "pytorch"

    def __init__(self, cfg):
        from dsdtool.models import load_mde
        from dsdtool.models.mde import load_options, load_record
        from dsdtool.monitor.model import check_same_network, load_detector, operating_point
        from dsdtool.monitor.scorer import FrameScorer

        self.mde = load_mde(cfg.mde, device=cfg.device, **load_options(cfg))
        self.det, folder = load_detector(Path(cfg.model), cfg.detector, cfg.layer)
        check_same_network(self.det, folder, self.mde)
        self.detector_name = self.det.name
        self.scorer = FrameScorer(self.mde, self.det, device=cfg.device, load_record_json=load_record(self.mde, load_options(cfg)),
                                  seed=cfg.seed, want_map=cfg.overlay)
        variants = self._variants()
        variant = cfg.variant or variants[0]
        if variant not in variants:
            raise ConfigError(f"--variant {variant}: {folder} scores {', '.join(variants)}; pick one of them")
        self.op = operating_point(folder, self.det.name, variant, threshold=cfg.threshold,
                                  threshold_from=cfg.threshold_from, tpr=cfg.tpr)
        self.device, self.output_kind = cfg.device, self.mde.output_kind
        self.network = {"family": self.mde.family, "source": str(self.mde.source), "sha256": self.mde.sha256,
                        "input": f"{self.mde.height}x{self.mde.width}", "output_kind": self.mde.output_kind,
                        "model": str(folder)}

    def _variants(self) -> list[str]:
        """The variants the detector scores, in its order (one black frame through it)."""
        probe = np.zeros((self.mde.height, self.mde.width, 3), np.uint8)
        return list(self.scorer(probe, 0, "probe").scores)

    def __call__(self, image: np.ndarray, row: int, key: str):
        return self.scorer(image, row, key)


def _colour(a: np.ndarray, vmax: float | None = None) -> np.ndarray:
    import cv2

    a = np.nan_to_num(np.asarray(a, dtype=np.float32))
    hi = vmax or float(np.percentile(a, 99)) or 1.0
    u8 = np.clip(a / hi * 255.0, 0, 255).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_MAGMA), cv2.COLOR_BGR2RGB)


def overlay_strip(image: np.ndarray, prediction: np.ndarray, det_map: np.ndarray | None, *, alarm: bool,
                  score: float, threshold: float) -> np.ndarray:
    """image | prediction | map (or grey) with a red or green bar: one (h, 3w or 4w, 3) uint8 strip."""
    import cv2

    h, w = prediction.shape
    img = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    tiles = [img, _colour(prediction)]
    tiles.append(_colour(det_map) if det_map is not None else np.full_like(img, 64))
    strip = np.concatenate(tiles, axis=1)
    bar = np.zeros((max(h // 8, 8), strip.shape[1], 3), np.uint8)
    bar[:] = (200, 30, 30) if alarm else (30, 160, 60)
    cv2.putText(bar, f"{'ALARM' if alarm else 'ok'} score {score:.4g} / {threshold:.4g}", (4, bar.shape[0] - 2),
                cv2.FONT_HERSHEY_SIMPLEX, max(bar.shape[0] / 30.0, 0.3), (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([strip, bar], axis=0)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    from dsdtool.core.outputs import atomic_write_bytes

    ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if ok:
        atomic_write_bytes(path, png.tobytes())


class FrameWriter:
    """Runs the frames through the engine and the alarm rule, writing rows as it goes."""

    def __init__(self, out: Path, cfg, engine, hazard, *, with_gt: bool):
        from dsdtool.monitor.records import EVENT_COLUMNS, FRAME_COLUMNS, GT_COLUMNS, Appender
        from dsdtool.monitor.truth import GroundTruth

        self.out, self.cfg, self.engine, self.hazard = out, cfg, engine, hazard
        self.gt = GroundTruth(cfg.gt) if with_gt else None
        cols = FRAME_COLUMNS + (GT_COLUMNS if with_gt else ())
        self.frames = Appender(out / "frames.csv", cols)
        self.events = Appender(out / "events.csv", EVENT_COLUMNS, sync_every=1)
        if cfg.overlay:
            (out / "overlay").mkdir(exist_ok=True)

    def _depth_row(self, index: int, name: str, prediction: np.ndarray) -> dict:
        from dsdtool.evaluation.depth import prediction_depth, resolved_scaling
        from dsdtool.metrics.depth import MAX_DEPTH_M, MIN_DEPTH_M, depth_metrics

        gt = self.gt(index, name)
        if gt is None:
            return {"hazardous": "", "abs_rel": "", "depth_metric": ""}
        how = resolved_scaling("auto", self.engine.output_kind)
        pred, _ = prediction_depth(prediction, self.engine.output_kind, gt, scaling=how, min_depth=MIN_DEPTH_M,
                                   max_depth=MAX_DEPTH_M)
        try:
            m = depth_metrics(gt, pred, median_scaling=how == "median")
        except ValueError:
            return {"hazardous": "", "abs_rel": "", "depth_metric": ""}
        return {"abs_rel": f"{m['abs_rel']:.6g}", "hazardous": int(self.hazard(m)),
                "depth_metric": f"{m[self.hazard.metric]:.6g}"}

    def loop(self, source, start: int, rule, check, *, quiet: bool, should_stop=lambda: False) -> None:
        """Score the frames from ``start`` on; ``should_stop()`` true after a frame ends the loop there."""
        from dsdtool.core.progress import bar

        cfg, engine, thr = self.cfg, self.engine, self.engine.op.threshold
        total = source.total
        stop = None if cfg.limit is None else cfg.limit
        with bar("monitor", total if stop is None else min(total or stop, stop), quiet=quiet, completed=start) as b:
            for frame in source.frames(start):
                if stop is not None and frame.index >= stop:
                    break
                rec = {"frame": frame.index, "source": frame.name, "error": frame.error}
                was = rule.on
                if frame.image is None:
                    rec.update(score="", above="", alarm=int(rule.on), latency_ms="", mde_ms="", detector_ms="",
                               statistic=f"{rule.statistic:.6g}")
                    log.warning("frame %d (%s): %s; logged, the stream goes on", frame.index, frame.name, frame.error)
                else:
                    t0 = time.perf_counter()
                    image = check(frame)
                    res = engine(image, frame.index, frame.name)
                    score = res.scores[engine.op.variant]
                    on = rule.update(score)
                    latency = 1e3 * (time.perf_counter() - t0)
                    rec.update(score=f"{score:.9g}", above=int(score > thr), alarm=int(on), latency_ms=f"{latency:.3f}",
                               mde_ms=f"{res.mde_ms:.3f}", detector_ms=f"{res.detector_ms:.3f}",
                               statistic=f"{rule.statistic:.6g}")
                    if self.gt is not None:
                        rec.update(self._depth_row(frame.index, frame.name, res.prediction))
                    if cfg.overlay:
                        _write_png(self.out / "overlay" / f"{frame.index:06d}.png",
                                   overlay_strip(image, res.prediction, res.map, alarm=on, score=score, threshold=thr))
                self.frames.row(rec)
                if bool(rule.on) != bool(was):
                    self.events.row({"frame": frame.index, "source": frame.name, "event": "on" if rule.on else "off",
                                     "score": rec["score"], "statistic": rec["statistic"]})
                info = (f"score {rec['score'] or '-'} / {thr:.4g} {'ALARM' if rule.on else 'ok'} "
                        f"{rec['latency_ms'] or '-'} ms")
                b.advance(1, info=info)
                if should_stop():
                    break

    def close(self) -> None:
        self.frames.close()
        self.events.close()
