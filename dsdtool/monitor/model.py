"""What ``dsdtool monitor`` decides with: one fitted detector (``--model DIR``, ``--layer``),
its operating threshold (from ID validation data only) and the ID validation statistics the
CUSUM rule standardises with.

``--threshold VALUE`` is taken as given. ``--threshold-from val`` (the default when the model
folder has them) reads the model's own ``val_scores.csv`` (written by a fit with
``--val-cache``) and picks the score at ``--tpr`` (95 %) ID acceptance with
:func:`dsdtool.metrics.threshold_at_tpr`, the operating point of the tables' FPR95; any other
``--threshold-from PATH`` is an ID validation ``scores.csv``. Test or OOD scores are never used.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dsdtool.core.errors import CheckpointError, ConfigError, ScoresError
from dsdtool.metrics import threshold_at_tpr

VAL_SCORES = "val_scores.csv"


@dataclass
class Operating:
    """The threshold of one (detector, variant) and where it came from."""

    variant: str
    threshold: float
    origin: str          # "value" or the validation scores file
    tpr: float | None    # the ID acceptance it was picked at (None for --threshold)
    val_mean: float | None = None
    val_std: float | None = None
    val_n: int = 0
    achieved_tpr: float | None = None

    def as_dict(self) -> dict:
        return {"variant": self.variant, "threshold": self.threshold, "origin": self.origin, "tpr": self.tpr,
                "achieved_tpr_on_val": self.achieved_tpr, "val_mean": self.val_mean, "val_std": self.val_std,
                "val_n": self.val_n}


def load_detector(model: Path, detector: str, layer: str | None):
    """The one fitted detector at ``model`` (a detector folder, or a folder of per-layer folders
    picked by ``--layer``); returns (detector, its folder)."""
    from dsdtool.detectors.storage import read_detector_meta
    from dsdtool.scoring.run import load_detectors

    model = Path(model)
    if model.suffix.lower() == ".onnx":
        raise ConfigError(f"--model {model}: an exported ONNX detector; pass it without --detector/--mde "
                          "(dsdtool monitor --model FILE.onnx) - see docs/deployment.md")
    dets = load_detectors(model, detector)
    if len(dets) == 1:
        det = dets[0]
        if layer and getattr(det.cfg, "layer", layer) != layer:
            raise ConfigError(f"--layer {layer}: {model} holds the {detector} of layer {det.cfg.layer}; "
                              f"pass --layer {det.cfg.layer} or the model folder of {layer}")
        return det, Path(det.fit_info.get("model_dir", model))
    layers = {str(getattr(d.cfg, "layer", "")): d for d in dets}
    if not layer:
        raise ConfigError(f"--layer: {model} holds one {detector} per layer ({', '.join(sorted(layers))}); pick one with --layer")
    if layer not in layers:
        raise ConfigError(f"--layer {layer}: {model} holds {detector} models of {', '.join(sorted(layers))}")
    det = layers[layer]
    folder = Path(det.fit_info["model_dir"])
    read_detector_meta(folder)  # CheckpointError when damaged
    return det, folder


def _val_scores(path: Path, detector: str) -> dict[str, np.ndarray]:
    from dsdtool.scoring.scores_file import read_scores

    df = read_scores(path)
    sub = df[df["detector"] == detector]
    if sub.empty:
        raise ScoresError(f"{path}: no rows of detector {detector}; pass the ID validation scores of this detector")
    pairs = sorted({(d, s) for d, s in zip(sub["dataset"], sub["split"], strict=True)})
    if len(pairs) != 1:
        raise ScoresError(f"{path}: holds {len(pairs)} splits ({', '.join(f'{d}:{s}' for d, s in pairs)}); "
                          "--threshold-from takes the scores of one ID validation split")
    return {v: g["score"].to_numpy(dtype=float) for v, g in sub.groupby("variant", sort=True)}


def operating_point(folder: Path, detector: str, variant: str, *, threshold: float | None,
                    threshold_from: str | None, tpr: float) -> Operating:
    """The threshold of ``variant`` (see the module docstring); ConfigError naming the fix when there is none."""
    if not 0.0 < tpr <= 100.0:
        raise ConfigError(f"--tpr {tpr}: the ID acceptance, in percent (95) or as a fraction (0.95)")
    frac = tpr / 100.0 if tpr > 1.0 else tpr  # 95 or 0.95 (the fit commands' --tpr is a fraction)
    if threshold is not None and threshold_from is not None:
        raise ConfigError("--threshold and --threshold-from: give one of them")
    src = None
    if threshold_from is None or threshold_from == "val":
        cand = Path(folder) / VAL_SCORES
        if cand.is_file():
            src = cand
        elif threshold_from == "val" or threshold is None:
            raise ConfigError(f"{folder}: the model has no ID validation scores ({VAL_SCORES}); pass --threshold VALUE, "
                              f"or refit it with --val-cache ID_VAL.h5, or give --threshold-from ID_VAL_scores.csv")
    else:
        src = Path(threshold_from)
        if not src.is_file():
            raise ConfigError(f"--threshold-from {src}: no such file; pass an ID validation scores.csv or 'val' "
                              "(the model's own val_scores.csv)")
    stats: dict = {}
    if src is not None:
        vals = _val_scores(src, detector)
        if variant not in vals:
            raise ConfigError(f"--variant {variant}: {src} has scores of {', '.join(vals)}; pick one of them")
        s = vals[variant]
        stats = {"val_mean": float(np.mean(s)), "val_std": float(np.std(s, ddof=1)) if s.size > 1 else None,
                 "val_n": int(s.size)}
    if threshold is not None:
        op = Operating(variant, float(threshold), "value", None, **stats)
    else:
        s = _val_scores(src, detector)[variant]
        thr = threshold_at_tpr(s, frac)
        op = Operating(variant, thr, str(src), frac, achieved_tpr=float(np.mean(s <= thr)), **stats)
    if not np.isfinite(op.threshold):
        raise ConfigError(f"--threshold {op.threshold}: not a finite number")
    return op


def check_same_network(det, folder: Path, mde) -> None:
    """CheckpointError unless ``det`` was fit on features of the network ``mde`` (sha256 and input size)."""
    info = det.fit_info
    fit_sha = str(info.get("model_sha256", ""))
    if det.mde_bound and fit_sha and fit_sha != mde.sha256:
        raise CheckpointError(
            f"{folder}: fit on features of {info.get('mde_family', 'monodepth2')} weights {fit_sha[:12]}..., but --mde "
            f"{mde.source} is {mde.family} weights {mde.sha256[:12]}...; pass the --mde that made its training cache")
    hw = (info.get("height"), info.get("width"))
    if None not in hw and (int(hw[0]), int(hw[1])) != (mde.height, mde.width):
        raise CheckpointError(f"{folder}: fit on {hw[0]}x{hw[1]} features, --mde {mde.source} takes "
                              f"{mde.height}x{mde.width}; pass --mde-size {hw[0]}x{hw[1]} or the matching network")
