"""The exported path of ``dsdtool monitor``: a file written by ``dsdtool export --format onnx``,
run through onnxruntime (the ``deploy`` extra), so what is deployed is what is measured.

The engine has the interface of :class:`dsdtool.monitor.frames_out.TorchEngine`; its threshold,
variant, alarm statistics and network come from the file's metadata
(:func:`dsdtool.monitor.exported_file.read_metadata`).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from dsdtool.core.errors import ConfigError
from dsdtool.monitor.exported_file import INPUT_NAMES, OUTPUT_NAMES, read_metadata, session_of


def operating_from(meta: dict, cfg, path: Path):
    """The :class:`~dsdtool.monitor.model.Operating` of an exported file, or of ``--threshold`` /
    ``--threshold-from SCORES.csv`` where given (``--tpr`` applies to the latter only)."""
    from dsdtool.monitor.model import Operating, operating_point

    variant = meta["variant"]
    stats = {"val_mean": meta.get("val_mean"), "val_std": meta.get("val_std"), "val_n": int(meta.get("val_n") or 0)}
    if cfg.threshold is not None and cfg.threshold_from is not None:
        raise ConfigError("--threshold and --threshold-from: give one of them")
    if cfg.threshold is not None:
        op = Operating(variant, float(cfg.threshold), "value", None, **stats)
        if not np.isfinite(op.threshold):
            raise ConfigError(f"--threshold {op.threshold}: not a finite number")
        return op
    if cfg.threshold_from not in (None, "val"):
        return operating_point(path.parent, meta["detector"], variant, threshold=None,
                               threshold_from=cfg.threshold_from, tpr=cfg.tpr)
    default_tpr = next(f.default for f in dataclasses.fields(type(cfg)) if f.name == "tpr")  # MonitorConfig's
    stored = meta.get("tpr")
    asked = cfg.tpr / 100.0 if cfg.tpr > 1.0 else cfg.tpr  # 95 or 0.95, as operating_point reads it
    if stored is not None and cfg.tpr != default_tpr and abs(asked - float(stored)) > 1e-9:
        raise ConfigError(f"--tpr {cfg.tpr:g}: {path} holds the threshold at {100 * float(stored):g} % TPR; pass "
                          "--threshold-from ID_VAL_scores.csv to pick another, or export again with that --tpr")
    return Operating(variant, float(meta["threshold"]), str(meta.get("threshold_origin", "exported")),
                     None if stored is None else float(stored), achieved_tpr=meta.get("achieved_tpr_on_val"), **stats)


class OnnxEngine:
    """``engine(image_uint8, row, key) -> FrameResult`` of an exported ONNX file (``cfg.model``).

    The frame is resized as ``dsdtool extract`` resizes (PIL LANCZOS to the network's input size)
    and goes through one onnxruntime session: the network and the detector are one graph, so
    ``mde_ms`` is the resize and the whole session run and ``detector_ms`` is 0 (not measurable
    apart). ``scores`` holds the exported variant only; ``row`` does not change a score (drop's
    masks are fixed in the file).
    """

    path = "onnxruntime"

    def __init__(self, cfg):
        model = Path(cfg.model)
        if not model.is_file():
            raise ConfigError(f"--model {model}: no such file; pass a file written by dsdtool export --format onnx")
        self.meta = meta = read_metadata(model)
        self.session = session_of(model, cfg.device)
        if cfg.detector and cfg.detector != meta["detector"]:
            raise ConfigError(f"--detector {cfg.detector}: {model} is an exported {meta['detector']}; "
                              f"pass --detector {meta['detector']} or leave it out")
        if cfg.variant and cfg.variant != meta["variant"]:
            raise ConfigError(f"--variant {cfg.variant}: {model} scores {meta['variant']} only; "
                              f"export again with --variant {cfg.variant}")
        if cfg.layer and meta.get("layer") and cfg.layer != meta["layer"]:
            raise ConfigError(f"--layer {cfg.layer}: {model} is the {meta['detector']} of layer {meta['layer']}")
        self.op = operating_from(meta, cfg, model)
        net = meta["network"]
        if cfg.mde is not None:  # optional here; when given it must be the network inside the file
            from dsdtool.models import load_mde
            from dsdtool.models.mde import load_options

            sha = load_mde(cfg.mde, **load_options(cfg)).sha256
            if sha != net["sha256"]:
                raise ConfigError(f"--mde {cfg.mde}: {net['family']} weights {sha[:12]}..., but {model} holds the network "
                                  f"{net['sha256'][:12]}... ({net['source']}); leave --mde out or pass the network it was exported with")
        self.height, self.width = int(net["height"]), int(net["width"])
        self.device, self.detector_name, self.output_kind = str(cfg.device), meta["detector"], net["output_kind"]
        self.network = {"family": net["family"], "source": net["source"], "sha256": net["sha256"],
                        "input": net["input"], "output_kind": net["output_kind"], "model": str(model)}
        self.has_map = meta.get("map") is not None  # else the file's map output is zeros (1, 1, 1, 1)

    def __call__(self, image: np.ndarray, row: int = 0, key: str = ""):
        from dsdtool.models.monodepth2 import image_to_input
        from dsdtool.monitor.scorer import FrameResult

        t0 = time.perf_counter()
        x = image_to_input(image, self.height, self.width)[None]
        score, depth, det_map = self.session.run(list(OUTPUT_NAMES), {INPUT_NAMES[0]: x})
        t1 = time.perf_counter()
        return FrameResult(scores={self.op.variant: float(score[0])}, prediction=depth[0, 0],
                           map=det_map[0, 0] if self.has_map else None, mde_ms=1e3 * (t1 - t0), detector_ms=0.0)
