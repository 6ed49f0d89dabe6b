"""Fit runners behind ``dsdtool fit NAME`` (aliases ``train-i2i``, ``baselines fit NAME``).

:func:`fit_config` builds the I2I's config or a baseline's (both share :class:`FitConfig`) and
:func:`run_fit` runs it, through :func:`fit_detector`: fit (resumable from the per-epoch
checkpoint in the model folder), save, drop the checkpoint, and with a validation cache score
it and write the 95 %-TPR operating point (``thresholds.json``) picked on that ID validation split only. A
rerun of a finished fit with the same options loads it instead of refitting; other options
in the same folder are refused (pass ``restart`` to refit).

Under torchrun (docs/scale_out.md, "Training under torchrun") every rank trains its share of each global batch
(DistributedDataParallel, :mod:`dsdtool.compute.parallel`) and rank 0 alone writes the model folder:
config.json, the checkpoint, weights.pt, detector.json, train_log.csv and the validation
scores. ``train-i2i --split-layers`` instead gives each rank whole layers (no DDP): rank r
trains layers r, r + N, ... in one process, exactly as a sequential run trains them.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path

from dsdtool.compute import distributed
from dsdtool.compute.devices import check_amp, deterministic_cuda_env, require_device
from dsdtool.compute.parallel import TrainRuntime, check_global_batch
from dsdtool.core.config import to_dict, write_config
from dsdtool.core.errors import ConfigError, StaleFitError
from dsdtool.core.outputs import atomic_write_csv, atomic_write_text
from dsdtool.detectors.flags import detector_config
from dsdtool.detectors.i2i import I2IConfig
from dsdtool.detectors.registry import baseline_names, get_detector
from dsdtool.detectors.storage import DETECTOR_FILE, read_detector_meta
from dsdtool.detectors.training import fingerprint, remove_checkpoint
from dsdtool.models.layers import LAYER_NAMES
from dsdtool.scoring.scores_file import score_frame
from dsdtool.scoring.thresholds import thresholds_from_scores


@dataclass(frozen=True, kw_only=True)
class FitConfig:
    """What every fit takes (``dsdtool fit NAME``): the ID training cache, the validation cache
    whose 95 %-TPR thresholds go to ``thresholds.json``, and how to compute."""

    cache: Path
    val_cache: Path | None = None
    tpr: float = 0.95
    device: str = "cpu"
    seed: int = 0
    restart: bool = False
    amp: str = "off"
    cudnn_benchmark: bool = False
    deterministic: bool = False  # CUDA: repeatable bit for bit, slower (the CPU always is)

    def __post_init__(self):
        check_amp(self.amp, self.device)
        if self.deterministic and self.cudnn_benchmark:
            raise ConfigError("--deterministic with --cudnn-benchmark: the autotuner picks kernels by their timing, "
                              "which varies from run to run; pass one of them")
        if not 0.0 < self.tpr <= 1.0:
            raise ConfigError(f"--tpr: expected (0, 1], got {self.tpr}")


@dataclass(frozen=True, kw_only=True)
class TrainI2IConfig(FitConfig):
    """`dsdtool fit i2i` (alias `train-i2i`): one I2I per layer in ``layers`` from a training cache."""

    out: Path = Path("i2i")
    layers: tuple[str, ...] = ("X3",)
    i2i: I2IConfig = dataclasses.field(default_factory=I2IConfig)
    init_from: Path | None = None
    split_layers: bool = False  # under torchrun: whole layers per rank instead of DDP per layer

    def __post_init__(self):
        super().__post_init__()
        if not self.layers or any(x not in LAYER_NAMES for x in self.layers):
            raise ConfigError(f"--layer: expected some of {', '.join(LAYER_NAMES)}, got {list(self.layers)}")
        if self.init_from is not None and self.layers != ("X0",):
            raise ConfigError("--init-from: a published pix2pix generator takes the 3-channel image: use it with --layer 0 only")


@dataclass(frozen=True, kw_only=True)
class BaselineFitConfig(FitConfig):
    """`dsdtool fit NAME` (alias `baselines fit NAME`) for any detector but the I2I."""

    name: str
    out: Path = Path("baseline")
    detector: object = None


# The options of `dsdtool fit` that only the I2I takes: config field -> flag.
I2I_ONLY = {"layers": "--layer", "init_from": "--init-from", "split_layers": "--split-layers"}


def fit_config(name: str, *, options: dict | None = None, **values) -> FitConfig:
    """The config of ``dsdtool fit NAME``: a :class:`TrainI2IConfig` for ``i2i``, else a
    :class:`BaselineFitConfig`; ``options`` (config field -> value or ``--opt`` string) set the
    detector's own config. ConfigError for an option another detector takes."""
    options = options or {}
    if name == "i2i":
        return TrainI2IConfig(i2i=I2IConfig.from_options(options), **values)
    extra = [flag for field, flag in I2I_ONLY.items() if field in values]
    if extra:
        raise ConfigError(f"{extra[0]}: applies to i2i only, not to {name}")
    return BaselineFitConfig(name=name, detector=detector_config(name, options), **values)


log = logging.getLogger(__name__)


def fit_detector(det, train, folder: Path, *, val=None, tpr: float = 0.95, device: str = "cpu",
                 seed: int = 0, quiet: bool = True, restart: bool = False, extra_fp: dict | None = None,
                 runtime: TrainRuntime | None = None, dist: distributed.Dist | None = None) -> dict:
    """Fit ``det`` on cache ``train`` into ``folder`` (resumable); returns a summary dict.

    ``dist`` (under torchrun): every rank fits (DDP shares the gradient-trained models), rank 0
    alone writes ``folder`` and scores ``val``; every rank returns rank 0's summary.
    """
    folder = Path(folder)
    dist = dist or distributed.Dist()
    runtime = runtime or TrainRuntime()
    fp = fingerprint({"detector": det.name, "config": to_dict(det.cfg), "seed": seed,
                      "train": train.attrs.get("fingerprint") or str(train.path), **(extra_fp or {}),
                      **runtime.fingerprint()})
    done = (folder / DETECTOR_FILE).is_file()
    if dist.active:
        done = distributed.broadcast_object(done)  # rank 0's view, before it may remove the file
    if done and not restart:
        meta = read_detector_meta(folder)
        if meta.get("fit", {}).get("fit_fingerprint") != fp:
            raise StaleFitError(
                f"{folder}: holds a {meta['detector']} detector fit with other options or data; pass "
                "--restart to refit it there, or another --out"
            )
        log.info("%s: already fitted with these options; loading it (pass --restart to refit)", folder)
        det = type(det).load(folder)
    else:
        if done and dist.is_main:
            (folder / DETECTOR_FILE).unlink()
        det.fit(train, device=device, seed=seed, quiet=quiet or not dist.is_main, work_dir=folder,
                restart=restart, runtime=runtime, dist=dist)
        det.fit_info["fit_fingerprint"] = fp
        det.fit_info.update({"world_size": dist.world_size} if dist.active else {},
                            **({"amp": runtime.amp} if runtime.amp != "off" else {}))
        if dist.is_main:
            det.save(folder)
            remove_checkpoint(folder)
    summary = {"folder": str(folder), "detector": det.name, "fit_seconds": det.fit_info.get("fit_seconds"),
               "last_epoch": det.history[-1] if det.history else {}, "criterion": det.fit_info.get("criterion")}
    if val is not None and dist.is_main:
        summary["thresholds"] = _score_val(det, val, folder, tpr=tpr, device=device, seed=seed, quiet=quiet)
    if dist.active:
        distributed.barrier()
        summary = distributed.broadcast_object(summary)
    return summary


def _score_val(det, val, folder: Path, *, tpr: float, device: str, seed: int, quiet: bool) -> dict:
    """Score the validation cache into ``val_scores.csv`` and write ``thresholds.json``; variant -> threshold."""
    scores = det.score(val, device=device, quiet=quiet, seed=seed)
    df = score_frame(val, det.name, scores)
    vpath = folder / "val_scores.csv"
    atomic_write_csv(vpath, df, float_format="%.9g")
    th = thresholds_from_scores(df, tpr=tpr, source=vpath)
    atomic_write_text(folder / "thresholds.json", json.dumps(th, indent=2) + "\n")
    return {t["variant"]: t["threshold"] for t in th["thresholds"]}


def _open(path: Path):
    from dsdtool.cache.reader import FeatureCache

    return FeatureCache.open(path)


def _start(device: str, batch_size: int | None, deterministic: bool = False) -> None:
    """Checks before any work: the device exists; under DDP the global batch divides among the
    ranks. ``deterministic`` on CUDA: cuBLAS's workspace fixed before CUDA starts."""
    if require_device(device).type == "cuda" and deterministic:
        deterministic_cuda_env()
    dist = distributed.context()
    if dist.active and batch_size is not None:
        check_global_batch(int(batch_size), dist)


def train_i2i(cfg: TrainI2IConfig, *, quiet: bool = False) -> list[dict]:
    """Fit one pix2pix I2I per layer of ``cfg.layers`` into ``cfg.out/<layer>``; summaries per layer.

    Under torchrun: each layer trained by DDP over every rank, or (``split_layers``) whole
    layers per rank; rank 0 writes config.json and returns every layer's summary.
    """
    _start(cfg.device, None if cfg.split_layers else cfg.i2i.batch_size, cfg.deterministic)
    with distributed.session(cfg.device) as dist:
        return _train_i2i(cfg, dist, quiet=quiet)


def _train_i2i(cfg: TrainI2IConfig, dist: distributed.Dist, *, quiet: bool) -> list[dict]:
    from dsdtool.detectors.i2i import I2IDetector

    device = distributed.rank_device(cfg.device, dist)
    train = _open(cfg.cache)
    val = _open(cfg.val_cache) if cfg.val_cache is not None else None
    if val is not None:
        train.check_compatible(val, layers=cfg.layers)
    for layer in cfg.layers:
        train.shape(layer)  # fail before any training if a layer is missing
    if dist.is_main:
        write_config(cfg, cfg.out)
    runtime = TrainRuntime(cfg.amp, cfg.cudnn_benchmark, cfg.deterministic)
    split = cfg.split_layers and dist.active
    layers = cfg.layers[dist.rank::dist.world_size] if split else cfg.layers
    if split:
        log.info("train-i2i --split-layers: rank %d of %d trains %s", dist.rank, dist.world_size,
                 ", ".join(layers) or "no layer (more ranks than layers)")
    out = []
    for layer in layers:
        det = I2IDetector(dataclasses.replace(cfg.i2i, layer=layer), init_from=cfg.init_from)
        out.append({"layer": layer, **fit_detector(
            det, train, Path(cfg.out) / layer, val=val, tpr=cfg.tpr, device=device, seed=cfg.seed,
            quiet=quiet or (split and not dist.is_main), restart=cfg.restart,
            extra_fp={"init_from": str(cfg.init_from or "")}, runtime=runtime,
            dist=distributed.Dist() if split else dist)})
    if split:  # rank 0 waits for every rank's layers and returns them in the order asked
        done = {r["layer"]: r for part in distributed.all_gather_when_done(out) for r in part}
        out = [done[layer] for layer in cfg.layers]
    return out


def fit_baseline(cfg: BaselineFitConfig, *, quiet: bool = False) -> dict:
    """Fit baseline ``cfg.name`` on ``cfg.cache`` into ``cfg.out``; returns its summary (DDP under torchrun)."""
    baselines = baseline_names()
    if cfg.name not in baselines:
        raise ConfigError(f"NAME: {cfg.name!r} is not a baseline; choose one of {', '.join(baselines)} "
                          "(fit the I2I with `dsdtool fit i2i`)")
    cls = get_detector(cfg.name)
    det = cls(cfg.detector) if cfg.detector is not None else cls()
    trained = hasattr(det.cfg, "epochs") and hasattr(det.cfg, "batch_size")
    _start(cfg.device, det.cfg.batch_size if trained else None, cfg.deterministic)
    with distributed.session(cfg.device) as dist:
        device = distributed.rank_device(cfg.device, dist)
        train = _open(cfg.cache)
        val = _open(cfg.val_cache) if cfg.val_cache is not None else None
        if val is not None:
            train.check_compatible(val, layers=det.inputs())
        if dist.is_main:
            write_config(cfg, cfg.out)
        return fit_detector(det, train, cfg.out, val=val, tpr=cfg.tpr, device=device, seed=cfg.seed,
                            quiet=quiet, restart=cfg.restart, runtime=TrainRuntime(cfg.amp, cfg.cudnn_benchmark, cfg.deterministic),
                            dist=dist)


def run_fit(cfg: FitConfig, *, quiet: bool = False) -> list[dict]:
    """Run a config of :func:`fit_config`: the I2I's summary per layer (each names its ``layer``),
    or a baseline's one summary."""
    if isinstance(cfg, TrainI2IConfig):
        return train_i2i(cfg, quiet=quiet)
    return [fit_baseline(cfg, quiet=quiet)]
