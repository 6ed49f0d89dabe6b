"""``dsdtool export``: the depth network and one fitted detector as ONE module, from an RGB image
to ``(score, depth, map)``, in an ONNX or TorchScript file that carries its own threshold.

The module (:func:`exported_module`):

- input ``image`` (1, 3, H, W) float32 RGB in [0, 1] at the network's input size (H, W =
  ``mde.height``, ``mde.width``). Resizing a camera frame to it is the caller's, as ``dsdtool
  monitor`` does (PIL LANCZOS, :func:`dsdtool.models.monodepth2.image_to_input`).
- inside: the network's taps (``mde.features``), rounded to float16 and back as the feature
  cache stores them (so the score is the one the detector gives on a cache, and the one the
  PyTorch path of ``dsdtool monitor`` gives), then the detector's score of one variant
  (:mod:`dsdtool.monitor.heads`: i2i, vae, ssd and ts (both variants), imgdec, post, log; drop
  with its ``passes`` fixed masks, drawn from the seed of stream row 0). ``lr`` is refused:
  it optimises per image.
- outputs ``score`` (1,) float32 (higher = more OOD), ``depth`` (1, 1, H, W) float32 = the
  network's prediction (the cache's ``disp``: a disparity, inverse depth or metres, by
  ``network.output_kind``), ``map`` (1, 1, h, w) float32 the detector's per-pixel map, or zeros
  (1, 1, 1, 1) for a detector without maps (vae, ssd).

Metadata (:func:`export_metadata`; ONNX ``metadata_props["dsdtool"]``, TorchScript extra file
``dsdtool.json``, the same JSON): the dsdtool version, the detector, variant and layer, the
threshold with its origin, TPR and the ID validation mean/std (:func:`dsdtool.monitor.model.
operating_point`), the alarm rule (``--alarm`` and its text), the network (family, source,
sha256, output kind, input size) and what the file computes. ``dsdtool monitor --model
FILE.onnx`` reads it back (:mod:`dsdtool.monitor.onnx_engine`).

ONNX: ``torch.onnx.export`` with the torch.export-based exporter (``onnx_exporter="dynamo"``,
the default; it needs ``onnxscript``) or the TorchScript-based one (``"legacy"``, deprecated
by torch, faster to export), opset :data:`OPSET`. TorchScript: ``torch.jit.trace``.
After writing, the file is run on a probe frame and its score compared with the PyTorch path's
(:func:`verify`; the summary's ``check``).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dsdtool import __version__
from dsdtool.core.errors import ConfigError
from dsdtool.monitor import alarms as alarm_rules
from dsdtool.monitor.exported_file import (
    DEPLOY_EXTRA,
    EXTRA_FILE,
    INPUT_NAMES,
    METADATA_FORMAT,
    METADATA_KEY,
    OUTPUT_NAMES,
    run_file,
)

log = logging.getLogger(__name__)

FORMATS = ("onnx", "torchscript")
ONNX_EXPORTERS = ("dynamo", "legacy")
OPSET = 18
CHECK_RTOL = 1e-4                  # the exported score against the PyTorch path's, relative


@dataclass(frozen=True)
class ExportConfig:
    """`dsdtool export`: see the module docstring. ``threshold``/``threshold_from``/``tpr`` as
    `dsdtool monitor` (:func:`dsdtool.monitor.model.operating_point`)."""

    mde: Path
    detector: str
    model: Path
    out: Path
    format: str = "onnx"
    layer: str | None = None
    variant: str | None = None
    threshold: float | None = None
    threshold_from: str | None = None
    tpr: float = 95.0
    alarm: str = alarm_rules.DEFAULT_ALARM
    seed: int = 0
    onnx_exporter: str = "dynamo"
    opset: int = OPSET
    verify: bool = True
    mde_format: str | None = None
    taps: str | None = None
    mde_size: str | None = None
    mde_output: str | None = None
    mde_normalize: str | None = None

    def __post_init__(self):
        if self.format not in FORMATS:
            raise ConfigError(f"--format: expected one of {', '.join(FORMATS)}, got {self.format!r}")
        if self.onnx_exporter not in ONNX_EXPORTERS:
            raise ConfigError(f"--onnx-exporter: expected one of {', '.join(ONNX_EXPORTERS)}, got {self.onnx_exporter!r}")
        if self.opset < 17:
            raise ConfigError(f"--opset {self.opset}: the export needs ONNX opset 17 or later")


def alarm_text(spec: alarm_rules.AlarmSpec) -> str:
    """The rule of an ``--alarm`` in words (:mod:`dsdtool.monitor.alarms`), for the file's metadata."""
    if spec.kind == "k-of-n":
        return (f"alarm at frame t while at least {spec.k} of the last {spec.n} frames (t included; fewer at the "
                f"start: the frames seen so far) score above the threshold; clears by the same rule")
    return (f"CUSUM on z_t = (score_t - val_mean) / val_std: S_t = max(0, S_(t-1) + z_t - {spec.drift:g}), S_0 = 0; "
            f"alarm while S_t > {spec.h:g}; clears by the same rule")


def export_metadata(*, det, folder: Path, variant: str, op, spec, mde, map_name: str | None, extra: dict) -> dict:
    """What an exported file says of itself (the module docstring)."""
    return {
        "format": METADATA_FORMAT, "dsdtool_version": __version__, "detector": det.name, "variant": variant,
        "layer": getattr(det.cfg, "layer", None), "model": str(folder),
        "threshold": op.threshold, "threshold_origin": op.origin, "tpr": op.tpr,
        "achieved_tpr_on_val": op.achieved_tpr, "val_mean": op.val_mean, "val_std": op.val_std, "val_n": op.val_n,
        "alarm": spec.text(), "alarm_rule": alarm_text(spec), "map": map_name,
        "network": {"family": mde.family, "source": str(mde.source), "sha256": mde.sha256,
                    "output_kind": mde.output_kind, "input": f"{mde.height}x{mde.width}",
                    "height": int(mde.height), "width": int(mde.width)},
        "inputs": {"image": f"(1, 3, {mde.height}, {mde.width}) float32 RGB in [0, 1]; resize a frame to it "
                            "with PIL LANCZOS as dsdtool extract does"},
        "outputs": {"score": f"(1,) float32, {det.name}/{variant}, higher = more OOD",
                    "depth": f"(1, 1, {mde.height}, {mde.width}) float32, the network's prediction ({mde.output_kind})",
                    "map": f"(1, 1, h, w) float32, the detector's {map_name} map" if map_name
                           else "(1, 1, 1, 1) zeros: this detector has no per-pixel map"},
        "taps": "rounded to float16 and back, as the feature cache stores them", **extra,
    }


def exported_module(mde, det, variant: str, *, seed: int = 0, portable: bool = True):
    """(module, extra metadata): the torch module ``image -> (score, depth, map)`` (the module
    docstring) of the network ``mde`` and the fitted ``det``'s head of ``variant``; ``portable``:
    only operators every ONNX exporter translates."""
    import torch
    from torch import nn

    from dsdtool.monitor.heads import build_head

    layers = tuple(n for n in det.inputs() if n != "disp")
    pred_key = mde.pred_key

    class ExportedDetector(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = mde.net  # registered: its weights are the module's
            self.head = None

        def taps(self, image):
            feats = mde.features(image)
            return ({k: feats[k].half().float() for k in layers}, feats[pred_key].float())

        def forward(self, image):
            taps, pred = self.taps(image)
            score, m = self.head(taps, pred)
            return score.float().reshape(1), pred, m.float()

    module = ExportedDetector()
    with torch.no_grad():
        example = module.taps(torch.zeros(1, 3, mde.height, mde.width))[0]
    module.head = build_head(det, variant, (mde.height, mde.width), mde=mde, example=example, seed=seed,
                             portable=portable)
    module.eval()
    extra = {}
    if det.name == "drop":
        extra["drop"] = {"passes": int(det.cfg.passes), "p": float(det.cfg.p), "mask_seed": module.head.mask_seed,
                         "masks": "fixed: drawn once from torch.Generator().manual_seed(mask_seed), the draw the "
                                  "PyTorch path makes for stream row 0 with --seed; every frame gets them"}
    return module, extra


def probe_image(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A fixed (height, width, 3) uint8 frame for the export's check (smooth, seeded)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    base = 0.5 + 0.25 * np.sin(xx[..., None] / (7 + 3 * np.arange(3)) + yy[..., None] / 11)
    return np.clip(255 * (base + 0.1 * rng.standard_normal((height, width, 3))), 0, 255).astype(np.uint8)


def _write_onnx(module, x, out: Path, meta: dict, cfg: ExportConfig) -> None:
    import torch

    from dsdtool.core.outputs import atomic_path

    try:
        import onnx
    except ImportError:
        raise ConfigError(f"--format onnx: the onnx package is not installed; {DEPLOY_EXTRA}") from None
    kw = {"input_names": list(INPUT_NAMES), "output_names": list(OUTPUT_NAMES), "opset_version": cfg.opset}
    with torch.no_grad():
        if cfg.onnx_exporter == "dynamo":
            try:
                import onnxscript  # noqa: F401 - the torch.export-based exporter translates with it
            except ImportError:
                raise ConfigError(f"--onnx-exporter dynamo: needs onnxscript; {DEPLOY_EXTRA}, or pass --onnx-exporter legacy") from None
            prog = torch.onnx.export(module, (x,), dynamo=True, verbose=False, external_data=False, **kw)
            proto = prog.model_proto
        else:
            import io
            import warnings

            buf = io.BytesIO()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # torch's deprecation and tracer warnings of a fixed-size trace
                torch.onnx.export(module, (x,), buf, dynamo=False, do_constant_folding=True, **kw)
            proto = onnx.load_from_string(buf.getvalue())
    del proto.metadata_props[:]
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(meta, sort_keys=True)
    proto.producer_name, proto.doc_string = "dsdtool", f"dsdtool export: {meta['detector']}/{meta['variant']} (metadata key {METADATA_KEY!r})"
    with atomic_path(out) as tmp:
        onnx.save_model(proto, str(tmp))


def _write_torchscript(module, x, out: Path, meta: dict) -> None:
    import warnings

    import torch

    from dsdtool.core.outputs import atomic_path

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings: the size checks are constant at a fixed input size
        traced = torch.jit.trace(module, (x,), check_trace=False)
    with atomic_path(out) as tmp:
        torch.jit.save(traced, str(tmp), _extra_files={EXTRA_FILE: json.dumps(meta, sort_keys=True)})


def verify(path: Path, scorer, image: np.ndarray, variant: str, height: int, width: int) -> dict:
    """The exported file's score and depth on ``image`` against the PyTorch path's (FrameScorer, row 0)."""
    from dsdtool.models.monodepth2 import image_to_input

    ref = scorer(image, 0, "probe")
    score, depth, _ = run_file(path, image_to_input(image, height, width)[None])
    s_ref, s = ref.scores[variant], float(score[0])
    rel = abs(s - s_ref) / max(abs(s_ref), 1e-12)
    depth_err = float(np.max(np.abs(depth[0, 0] - ref.prediction)))
    ok = rel <= CHECK_RTOL
    if not ok:
        log.warning("export: %s gives %.9g where the PyTorch path gives %.9g (relative %.2g > %g)", path, s, s_ref, rel, CHECK_RTOL)
    return {"pytorch": s_ref, "exported": s, "relative": rel, "depth_max_abs": depth_err, "ok": ok}


def export(cfg: ExportConfig, *, quiet: bool = True) -> dict:
    """Write ``cfg.out``; returns a summary (file, format, detector, variant, threshold, seconds, size, check)."""
    import torch

    from dsdtool.detectors.registry import get_detector
    from dsdtool.models import load_mde
    from dsdtool.models.mde import load_options, load_record
    from dsdtool.monitor.heads import REFUSED
    from dsdtool.monitor.model import check_same_network, load_detector, operating_point
    from dsdtool.monitor.scorer import FrameScorer

    get_detector(cfg.detector)  # ConfigError listing the names
    if cfg.detector in REFUSED:
        raise ConfigError(f"--detector {cfg.detector}: cannot be exported: {REFUSED[cfg.detector]}")
    spec = alarm_rules.parse_alarm(cfg.alarm)
    out = Path(cfg.out)
    want = ".onnx" if cfg.format == "onnx" else ".pt"
    if out.suffix.lower() != want and not (cfg.format == "torchscript" and out.suffix.lower() in (".pt", ".ts", ".torchscript")):
        raise ConfigError(f"--out {out}: a {cfg.format} file is named *{want}; pass e.g. --out {out.with_suffix(want)}")
    if not out.parent.is_dir():
        raise ConfigError(f"--out {out}: the folder {out.parent} does not exist; create it first")
    t0 = time.perf_counter()
    opts = load_options(cfg)
    mde = load_mde(cfg.mde, device="cpu", **opts)
    det, folder = load_detector(Path(cfg.model), cfg.detector, cfg.layer)
    check_same_network(det, folder, mde)
    scorer = FrameScorer(mde, det, device="cpu", load_record_json=load_record(mde, opts), seed=cfg.seed)
    probe = probe_image(mde.height, mde.width, cfg.seed)
    variants = list(scorer(probe, 0, "probe").scores)
    variant = cfg.variant or variants[0]
    if variant not in variants:
        raise ConfigError(f"--variant {variant}: {folder} scores {', '.join(variants)}; pick one of them")
    op = operating_point(folder, det.name, variant, threshold=cfg.threshold, threshold_from=cfg.threshold_from, tpr=cfg.tpr)
    alarm_rules.make_alarm(spec, threshold=op.threshold, mean=op.val_mean, std=op.val_std)  # CUSUM needs the ID stats
    module, extra = exported_module(mde, det, variant, seed=cfg.seed, portable=cfg.format == "onnx")
    map_name = _map_name(det)
    meta = export_metadata(det=det, folder=folder, variant=variant, op=op, spec=spec, mde=mde, map_name=map_name,
                           extra={**extra, "seed": int(cfg.seed), "export_format": cfg.format,
                                  "onnx_exporter": cfg.onnx_exporter if cfg.format == "onnx" else None,
                                  "opset": cfg.opset if cfg.format == "onnx" else None, "torch_version": torch.__version__})
    x = torch.zeros(1, 3, mde.height, mde.width)
    if cfg.format == "onnx":
        _write_onnx(module, x, out, meta, cfg)
    else:
        _write_torchscript(module, x, out, meta)
    summary = {"out": str(out), "format": cfg.format, "detector": det.name, "variant": variant,
               "threshold": op.threshold, "threshold_origin": op.origin, "alarm": spec.text(),
               "bytes": out.stat().st_size, "seconds": round(time.perf_counter() - t0, 3)}
    if cfg.verify:
        if cfg.format == "onnx" and not _has_onnxruntime():
            log.warning("export: onnxruntime is not installed, so %s was not run to check it (%s)", out, DEPLOY_EXTRA)
        else:
            summary["check"] = verify(out, scorer, probe, variant, mde.height, mde.width)
    return summary


def _map_name(det) -> str | None:
    """What the detector's per-pixel map is (None: it has none)."""
    if not det.has_maps:
        return None
    names = {"i2i": f"|X_N - I2I({getattr(det.cfg, 'layer', '')})| error", "ts": "sigma", "post": "disagreement"}
    return names.get(det.name, getattr(det, "map_name", "per-pixel"))


def _has_onnxruntime() -> bool:
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True
