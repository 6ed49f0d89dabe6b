"""The Detector protocol, its shared plumbing (checkpoints, cache checks) and the registry.

Every detector works on feature caches (``dsdtool.cache.FeatureCache``): ``fit`` on an ID
training cache, ``score`` on any cache of the same MDE and resolution. Scores are
**higher = more OOD** everywhere; a detector returns one array per variant, e.g.
``{"X3-mean": (n,), "X3-median": (n,), "X3-p95": (n,)}``.

A fitted detector is a folder: ``detector.json`` (its name, the config that made it, the
attributes of the cache it was fit on, the training history, the training criterion and
whether it was met), ``train_log.csv`` (one row per optimisation step: epoch, step, every
loss, lr, seconds; one row for a fit without steps) and ``weights.pt`` (tensors only, loaded
with ``weights_only=True``). Loading refuses a folder of another detector, and
scoring refuses a cache of another resolution, another MDE (sha256) or without the layer the
detector reads, with a one-line CacheError naming both files and the fix.

This module imports no torch at import time (the CLI reads the registry to list choices).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from dsdtool import __version__
from dsdtool.configio import apply_options, to_dict
from dsdtool.devices import require_device
from dsdtool.errors import CacheError, CheckpointError, ConfigError, ScoresError
from dsdtool.outputs import atomic_write_text

log = logging.getLogger(__name__)

DETECTOR_FILE = "detector.json"
TRAIN_LOG_FILE = "train_log.csv"
WEIGHTS_FILE = "weights.pt"
CHECKPOINT_FILE = "checkpoint.pt"
FORMAT_VERSION = 1

# The registry: name -> "module:Class". Imported lazily so listing names costs nothing.
DETECTORS: dict[str, str] = {
    "i2i": "dsdtool.detectors.i2i:I2IDetector",
    "vae": "dsdtool.detectors.vae:VAEDetector",
    "lr": "dsdtool.detectors.lr:LRDetector",
    "ssd": "dsdtool.detectors.ssd:SSDDetector",
    "ts": "dsdtool.detectors.ts:TSDetector",
    "imgdec": "dsdtool.detectors.imgdec:ImgDecDetector",
    "post": "dsdtool.detectors.post:PostDetector",
    "drop": "dsdtool.detectors.drop:DropDetector",
    "log": "dsdtool.detectors.log:LogDetector",
}
# The seed's Table S2 comparison: its method (i2i) and the four baselines it compares against.
SEED_DETECTORS: tuple[str, ...] = ("i2i", "vae", "lr", "ssd", "ts")


def baseline_names() -> tuple[str, ...]:
    """Every registered detector but the seed method (fitted by its own command, train-i2i), now."""
    return tuple(n for n in DETECTORS if n != "i2i")


BASELINES: tuple[str, ...] = baseline_names()  # as registered at import; baseline_names() sees later lines


def get_detector(name: str) -> type[Detector]:
    """The detector class registered under ``name``; ConfigError listing the names otherwise."""
    if name not in DETECTORS:
        raise ConfigError(f"--detector: unknown detector {name!r}; choose one of {', '.join(DETECTORS)}")
    module, cls = DETECTORS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def parse_size(text: str, flag: str) -> tuple[int, int]:
    """``HEIGHTxWIDTH`` (e.g. ``80x160``) -> (height, width)."""
    parts = str(text).lower().split("x")
    if len(parts) != 2 or not all(p.isdigit() for p in parts):
        raise ConfigError(f"{flag}: expected HEIGHTxWIDTH such as 80x160, got {text!r}")
    return int(parts[0]), int(parts[1])


@dataclass(frozen=True)
class CliFlag:
    """A command-line flag a detector declares for its own config (``Detector.cli_flags``).

    ``flag`` (e.g. ``--kl-weight``) sets config ``fields`` when fitting (``when="fit"``: train-i2i,
    baselines fit) or scoring (``"score"``: score, baselines score). ``type``: what the command
    line reads (int, float, str; a str reaches the config through its field's parse_value). Two
    fields take ``HEIGHTxWIDTH`` (:func:`parse_size`). ``help`` says what it does; the command's
    help adds the detectors that have it and their defaults.
    """

    flag: str
    fields: tuple[str, ...]
    help: str
    when: str = "fit"
    type: type = str

    def __post_init__(self):
        if self.when not in FLAG_TIMES or len(self.fields) not in (1, 2) or not self.flag.startswith("--"):
            raise TypeError(f"CliFlag {self.flag}: expected --name, one field (or two for HxW) and when in {FLAG_TIMES}")

    @property
    def param(self) -> str:
        """The flag as a Python identifier (``--kl-weight`` -> ``kl_weight``)."""
        return self.flag[2:].replace("-", "_")

    def values(self, value) -> dict:
        """Config field -> value for the flag's command-line ``value``."""
        if len(self.fields) == 2:
            return dict(zip(self.fields, parse_size(value, self.flag), strict=True))
        return {self.fields[0]: value}

    def default_text(self, config_cls: type) -> str:
        """The default of the fields in ``config_cls``, as the flag is written."""
        defaults = {f.name: f.default for f in dataclasses.fields(config_cls)}
        vals = [defaults.get(f, dataclasses.MISSING) for f in self.fields]
        text = [("none" if v is None else f"{v:g}" if isinstance(v, float) else ",".join(map(str, v))
                 if isinstance(v, tuple) else str(v)) for v in vals if v is not dataclasses.MISSING]
        return "x".join(text)


FLAG_TIMES = ("fit", "score")
# The flags most trained detectors share (each detector lists those its config has).
TRAINING_FLAGS = (
    CliFlag("--epochs", ("epochs",), "Training epochs.", type=int),
    CliFlag("--batch-size", ("batch_size",), "Samples per batch; under torchrun the GLOBAL batch, split evenly among the processes.", type=int),
    CliFlag("--lr", ("lr",), "Learning rate.", type=float),
)
IMAGE_SIZE_FLAG = CliFlag("--image-size", ("image_height", "image_width"), "Network input HEIGHTxWIDTH.")


def registry_flags(names, when: str) -> dict[str, list[tuple[str, CliFlag]]]:
    """flag -> [(detector name, its CliFlag)] over detectors ``names`` (registry order), for ``when``."""
    out: dict[str, list[tuple[str, CliFlag]]] = {}
    for name in names:
        for flag in get_detector(name).cli_flags:
            if flag.when == when:
                out.setdefault(flag.flag, []).append((name, flag))
    return out


def flag_help(entries: list[tuple[str, CliFlag]]) -> str:
    """The help of a flag several detectors may share: what it does, where it applies, defaults."""
    per = ", ".join(f"{name} {flag.default_text(get_detector(name).config_cls)}" for name, flag in entries)
    return f"{entries[0][1].help.rstrip('.')} ({per})."


def detector_options(name: str, values: dict, when: str, among) -> dict:
    """Config fields of detector ``name`` set by the flags given (flag param -> value, None = not
    given), ``when`` fit or score; ConfigError for a flag of another detector in ``among``."""
    mine = {f.param: f for f in get_detector(name).cli_flags if f.when == when}
    out = {}
    for param, value in values.items():
        if value is None:
            continue
        if param not in mine:
            flag = next(f for _, fs in registry_flags(among, when).items() for _, f in fs if f.param == param)
            owners = [n for n, _ in registry_flags(among, when)[flag.flag]]
            raise ConfigError(f"{flag.flag}: does not apply to {name} (it applies to {', '.join(owners)})")
        out.update(mine[param].values(value))
    return out


def detector_config(name: str, options: dict):
    """The config of detector ``name``: its defaults with ``options`` (field -> str or value) applied."""
    return apply_options(get_detector(name).config_cls(), options)
CRITERION_KINDS = ("epochs", "steps", "plateau", "closed_form")
# Fraction of the logged steps averaged at each end of training when a criterion compares them.
CURVE_WINDOW = 0.1


@dataclass(frozen=True)
class Criterion:
    """What "trained" means for a detector, checked once at the end of its fit.

    ``kind``: how long it trains (``epochs``: the config's epochs; ``closed_form``: statistics,
    nothing iterative). ``text``: the condition in words (shown under the tables when it is
    not met). ``check(detector, train_cache) -> (met, measured)``: ``measured`` a number
    (its meaning is ``measured_as``); None = nothing to check (always met).
    """

    kind: str
    text: str
    measured_as: str = ""
    check: Callable[[Any, Any], tuple[bool, float | None]] | None = None

    def __post_init__(self):
        if self.kind not in CRITERION_KINDS:
            raise ValueError(f"criterion kind {self.kind!r}: expected one of {', '.join(CRITERION_KINDS)}")

    def evaluate(self, det, train) -> dict:
        """The record detector.json stores: kind, text, measured_as, measured, met, steps, epochs."""
        met, value = (True, None) if self.check is None else self.check(det, train)
        value = None if value is None or not np.isfinite(value) else float(value)
        return {"kind": self.kind, "text": self.text, "measured_as": self.measured_as,
                "measured": value, "met": bool(met and (value is not None or self.check is None)),
                "epochs": len(det.history), "steps": len(det.train_log)}


def curve_ends(steps: list[dict], key: str, window: float = CURVE_WINDOW) -> tuple[float, float]:
    """Mean of ``key`` over the first and the last ``window`` fraction (>= 1 step) of the step log."""
    vals = np.array([float(r[key]) for r in steps if key in r], dtype=np.float64)
    if vals.size == 0:
        return float("nan"), float("nan")
    k = max(1, int(round(window * vals.size)))
    return float(vals[:k].mean()), float(vals[-k:].mean())


def loss_fell(key: str, ratio: float) -> Criterion:
    """Criterion: the last 10 % of steps' mean ``key`` is at most ``ratio`` x the first 10 %'s."""
    def check(det, train) -> tuple[bool, float]:
        first, last = curve_ends(det.train_log, key)
        r = last / first if first > 0 else float("nan")
        return bool(r <= ratio), r

    return Criterion("epochs", f"training {key} (mean of the last 10 % of steps) at most {100 * ratio:.0f} % of "
                     "the first 10 %'s", f"{key} last / first", check)


NO_TRAINING = Criterion("closed_form", "statistics of the training cache (nothing iterative to converge)")


@runtime_checkable
class DetectorProtocol(Protocol):
    """What every detector offers (the STYLE sketch)."""

    name: ClassVar[str]

    def fit(self, train, cfg=None, **kwargs) -> DetectorProtocol: ...

    def score(self, cache, **kwargs) -> dict[str, np.ndarray]: ...

    def save(self, path: Path) -> None: ...

    @classmethod
    def load(cls, path: Path) -> DetectorProtocol: ...


def cache_info(cache, inputs: tuple[str, ...]) -> dict:
    """The attributes of ``cache`` a fitted detector records (and checks when scoring)."""
    a = cache.attrs
    return {
        "path": str(cache.path), "dataset": str(a.get("dataset", "")), "split": str(a.get("split", "")),
        "model": str(a.get("model", "")), "model_sha256": str(a.get("model_sha256", "")),
        "height": int(cache.height), "width": int(cache.width), "n": int(cache.n),
        "fingerprint": str(a.get("fingerprint", "")),
        "shapes": {name: list(cache.shape(name)) for name in inputs},
    }


def check_not_empty(cache, what: str) -> None:
    """CacheError if ``cache`` holds no samples."""
    if cache.n == 0:
        raise CacheError(f"{cache.path}: the cache holds no samples; nothing to {what} "
                         "(check the split given to `dsdtool extract`)")


class Detector:
    """Shared plumbing of every detector; subclasses implement the ``_`` methods.

    Class attributes: ``name`` (registry key), ``config_cls`` (its config dataclass in
    dsdtool.config), ``has_maps`` (writes per-pixel maps), ``mde_bound`` (its scores depend on
    the MDE's outputs, so the cache's model sha256 must match the training cache's),
    ``score_options`` (config fields that may be changed at score time), ``cli_flags`` (its own
    command-line flags, :class:`CliFlag`; the commands generate their options from them),
    ``presets`` (per ``dsdtool demo --size``: config fields that differ from the defaults),
    ``criterion`` (what "trained" means; evaluated at the end of :meth:`fit`, stored in detector.json).
    """

    name: ClassVar[str] = ""
    config_cls: ClassVar[type] = object
    has_maps: ClassVar[bool] = False
    mde_bound: ClassVar[bool] = True
    score_options: ClassVar[tuple[str, ...]] = ()
    cli_flags: ClassVar[tuple[CliFlag, ...]] = ()
    presets: ClassVar[dict[str, dict]] = {}
    criterion: ClassVar[Criterion] = NO_TRAINING

    def __init__(self, cfg=None):
        self.cfg = cfg if cfg is not None else self.config_cls()
        if not isinstance(self.cfg, self.config_cls):
            raise ConfigError(f"{self.name}: expected a {self.config_cls.__name__}, got {type(self.cfg).__name__}")
        self.fit_info: dict = {}
        self.runtime = self.dist = None  # how fit() trains (set by fit; see parallel())
        self.history: list[dict] = []
        self.train_log: list[dict] = []  # one row per optimisation step (train_log.csv)

    # --- what subclasses provide ----------------------------------------------------------

    def inputs(self) -> tuple[str, ...]:
        """Cache datasets read when scoring (e.g. ``("X3", "disp")``)."""
        raise TypeError(f"{type(self).__name__} must define inputs()")

    def fit_inputs(self) -> tuple[str, ...]:
        """Cache datasets read when fitting (default: the scoring inputs)."""
        return self.inputs()

    def _fit(self, train, *, device: str, seed: int, quiet: bool, work_dir: Path | None, restart: bool) -> None:
        raise TypeError(f"{type(self).__name__} must define _fit()")

    def _score(self, cache, *, device: str, batch_size: int, quiet: bool, maps, seed: int) -> dict[str, np.ndarray]:
        raise TypeError(f"{type(self).__name__} must define _score()")

    def _state(self) -> dict:
        """Tensors (or nested dicts of tensors) to save in weights.pt."""
        raise TypeError(f"{type(self).__name__} must define _state()")

    def _load_state(self, state: dict) -> None:
        raise TypeError(f"{type(self).__name__} must define _load_state()")

    # --- the protocol ---------------------------------------------------------------------

    def fit(self, train, cfg=None, *, device: str = "cpu", seed: int = 0, quiet: bool = True,
            work_dir: Path | None = None, restart: bool = False, runtime=None, dist=None):
        """Fit on the ID training cache ``train``; returns self.

        ``work_dir`` holds a per-epoch checkpoint (optimizer state included): an interrupted
        fit with the same config resumes there; ``restart`` ignores it. ``runtime``
        (:class:`dsdtool.parallel.TrainRuntime`: ``--amp``, ``--cudnn-benchmark``) and ``dist``
        (a :class:`dsdtool.distributed.Dist`: under torchrun, the fit shared by DDP) say how the
        gradient-trained models train (:meth:`parallel`); one process at the defaults otherwise.
        """
        require_device(device)
        self.runtime, self.dist = runtime, dist
        if cfg is not None:
            if not isinstance(cfg, self.config_cls):
                raise ConfigError(f"{self.name}: expected a {self.config_cls.__name__}, got {type(cfg).__name__}")
            self.cfg = cfg
        check_not_empty(train, f"fit {self.name} on")
        for name in self.fit_inputs():
            train.shape(name)  # CacheError naming the file and the missing layer
        self.fit_info = {**cache_info(train, self.inputs()), "seed": int(seed), "device": str(device)}
        t0 = time.perf_counter()
        self.history, self.train_log = [], []
        self._fit(train, device=device, seed=seed, quiet=quiet, work_dir=work_dir, restart=restart)
        self.fit_info["fit_seconds"] = round(time.perf_counter() - t0, 3)
        self.train_log = list(getattr(self.history, "steps", [])) or [
            {"epoch": 0, "step": 0, "seconds": self.fit_info["fit_seconds"]}]  # a fit without steps
        crit = self.criterion_for().evaluate(self, train)
        self.fit_info["criterion"] = crit
        if not crit["met"]:
            log.warning("%s: training criterion not met: %s (measured %s = %s); raise the epochs or see "
                        "docs/detectors.md", self.name, crit["text"], crit["measured_as"], crit["measured"])
        return self

    def parallel(self, device: str):
        """The :class:`dsdtool.parallel.Parallel` this fit trains its models with (``fit``'s runtime, dist)."""
        from dsdtool.parallel import Parallel, TrainRuntime

        kw = {"dist": self.dist} if self.dist is not None else {}
        return Parallel(device, self.runtime or TrainRuntime(), **kw)

    def criterion_for(self) -> Criterion:
        """The criterion this fitted configuration is held to (the class's, by default)."""
        return self.criterion

    def score(self, cache, *, device: str = "cpu", batch_size: int = 16, quiet: bool = True,
              maps=None, seed: int = 0) -> dict[str, np.ndarray]:
        """Scores of every sample of ``cache``: variant -> (n,) float64, higher = more OOD."""
        require_device(device)
        if not self.fit_info:
            raise CheckpointError(f"{self.name}: the detector is not fitted; fit it or load a fitted one")
        self.check_cache(cache)
        if maps is not None and not self.has_maps:
            raise ConfigError(f"--maps: detector {self.name} has no per-pixel maps (i2i, ts, imgdec, post, drop and log do)")
        out = self._score(cache, device=device, batch_size=batch_size, quiet=quiet, maps=maps, seed=seed)
        for variant, s in out.items():
            s = np.asarray(s, dtype=np.float64)
            if s.shape != (cache.n,):
                raise ValueError(f"{self.name}/{variant}: {s.shape} scores for {cache.n} samples")
            bad = ~np.isfinite(s)
            if bad.any():
                raise ScoresError(
                    f"{self.fit_info.get('model_dir', self.name)}: detector {self.name}/{variant} gave "
                    f"{int(bad.sum())} non-finite score(s) on {cache.path} (first: key "
                    f"{cache.keys[int(np.flatnonzero(bad)[0])]!r}); the model diverged - refit it"
                )
            out[variant] = s
        return out

    def check_cache(self, cache) -> None:
        """CacheError unless ``cache`` matches the resolution, MDE and layers fitted on."""
        check_not_empty(cache, "score")
        info = self.fit_info
        src = info.get("model_dir") or f"the {self.name} model"
        for k in ("height", "width"):
            if info.get(k) is not None and int(info[k]) != int(getattr(cache, k)):
                raise CacheError(
                    f"{cache.path}: resolution {cache.height}x{cache.width}, but {src} was fit on "
                    f"{info.get('height')}x{info.get('width')} caches ({info.get('path')}); extract the "
                    "cache at that resolution or fit the detector on this one"
                )
        shapes = info.get("shapes", {})
        for name in self.inputs():
            have = list(cache.shape(name))  # CacheError names the missing layer and the fix
            want = shapes.get(name)
            if want is not None and list(want) != have:
                raise CacheError(
                    f"{cache.path}: {name} has shape {tuple(have)}, {src} was fit on {tuple(want)}; "
                    "use caches from the same MDE and resolution"
                )
        fit_sha, sha = info.get("model_sha256", ""), str(cache.attrs.get("model_sha256", ""))
        if self.mde_bound and fit_sha and sha and fit_sha != sha:
            raise CacheError(
                f"{cache.path}: extracted with MDE weights {sha[:12]}..., but {src} was fit on features "
                f"of {fit_sha[:12]}... ({info.get('path')}); extract both caches with the same --mde weights"
            )

    def with_options(self, options: dict):
        """This detector with score-time config fields replaced (only ``score_options``)."""
        if not options:
            return self
        self.cfg = apply_options(self.cfg, options, allowed=self.score_options,
                                 what=f"score option for {self.name}:")
        return self

    def save(self, path: Path) -> None:
        """Write ``detector.json`` + ``weights.pt`` into folder ``path`` (atomically each)."""
        import torch

        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        meta = {
            "format": FORMAT_VERSION, "detector": self.name, "dsdtool_version": __version__,
            "config": to_dict(self.cfg), "fit": {k: v for k, v in self.fit_info.items() if k != "model_dir"},
            "history": self.history,
        }
        tmp = path / (WEIGHTS_FILE + f".tmp{os.getpid()}")
        torch.save(self._state(), tmp)
        tmp.replace(path / WEIGHTS_FILE)
        if self.train_log:
            write_train_log(path / TRAIN_LOG_FILE, self.train_log)
        _atomic_json(path / DETECTOR_FILE, meta)

    @classmethod
    def load(cls, path: Path):
        """Load a fitted detector folder written by :meth:`save` (CheckpointError if unusable)."""
        import torch

        path = Path(path)
        meta = read_detector_meta(path)
        if meta["detector"] != cls.name:
            raise CheckpointError(
                f"{path}: holds a {meta['detector']!r} detector, not {cls.name!r}; pass "
                f"--detector {meta['detector']} or another --model folder"
            )
        cfg = config_from_dict(cls.config_cls, meta.get("config", {}), path)
        det = cls(cfg)
        det.fit_info = dict(meta.get("fit", {}))
        det.fit_info["model_dir"] = str(path)
        det.history = list(meta.get("history", []))
        wfile = path / WEIGHTS_FILE
        if not wfile.is_file():
            raise CheckpointError(f"{wfile}: missing; the fit did not finish - rerun the fit command")
        try:
            state = torch.load(wfile, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - a damaged file can raise anything from the unpickler
            raise CheckpointError(f"{wfile}: unreadable ({exc}); refit the detector") from None
        try:
            det._load_state(state)
        except (KeyError, RuntimeError, ValueError) as exc:
            raise CheckpointError(f"{wfile}: does not match the {cls.name} architecture in {path / DETECTOR_FILE} ({exc})") from None
        return det


def write_train_log(path: Path, rows: list[dict]) -> None:
    """``train_log.csv``: epoch, step, the losses (first-seen order), lr, seconds; blank where absent."""
    import csv

    cols = list(dict.fromkeys(k for r in rows for k in r))
    cols = ["epoch", "step"] + [c for c in cols if c not in ("epoch", "step", "lr", "seconds")] + \
        [c for c in ("lr", "seconds") if c in cols]
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, restval="")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in r.items()})
    tmp.replace(path)


def criterion_status(model_dir: Path) -> dict | None:
    """The criterion record of a fitted detector folder (None if it has none or no detector.json)."""
    f = Path(model_dir) / DETECTOR_FILE
    try:
        meta = json.loads(f.read_text())
    except (OSError, ValueError):
        return None
    return (meta.get("fit") or {}).get("criterion")


def _atomic_json(path: Path, payload: dict) -> None:
    atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=True, default=_json_default) + "\n")


def _json_default(v: Any):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


def read_detector_meta(path: Path) -> dict:
    """The parsed ``detector.json`` of a detector folder; CheckpointError naming the fix."""
    path = Path(path)
    f = path / DETECTOR_FILE
    if not f.is_file():
        raise CheckpointError(f"{path}: no {DETECTOR_FILE}; not a fitted dsdtool detector (fit one with "
                              "`dsdtool train-i2i` or `dsdtool baselines fit`)")
    try:
        meta = json.loads(f.read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{f}: not valid JSON ({exc}); refit the detector") from None
    if not isinstance(meta, dict) or "detector" not in meta:
        raise CheckpointError(f"{f}: no 'detector' field; not a dsdtool detector file")
    if int(meta.get("format", 0)) > FORMAT_VERSION:
        raise CheckpointError(f"{f}: format {meta.get('format')} is newer than this dsdtool reads ({FORMAT_VERSION}); upgrade dsdtool")
    return meta


def config_from_dict(cls: type, data: dict, source: Path):
    """Rebuild a config dataclass from its JSON dict (lists become tuples); CheckpointError on mismatch."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise CheckpointError(f"{source}: config fields {unknown} are unknown to {cls.__name__}; made by another dsdtool version")
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ConfigError) as exc:
        raise CheckpointError(f"{source}: stored config is invalid ({exc})") from None
