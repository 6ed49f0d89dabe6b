"""`dsdtool demo`: the paper's whole evaluation on the built-in synthetic data, one command.

Stages (:func:`demo_stages` declares them, :func:`run_stages` numbers, fingerprints, resumes
and times them; a rerun with the same options reuses what is finished):

- ``data``      render the synthetic world in a real format (driving: KITTI raw; drone: Mid-Air)
                with an ID training/validation set and paired test splits per condition;
- ``mde``       train the depth network (``mde_arch``: the Monodepth2 ResNet or a small ViT + DPT)
                on the ID training split;
- ``extract``   cache X0..X4 and the disparity of every split to HDF5;
- ``depth``     depth metrics of every test split (the MDE degrades under the shifts);
- ``i2i``       one pix2pix I2I per layer (the paper's method), if asked for;
- ``baseline_<name>`` one stage per other detector asked for (vae, lr, ssd, ts, ...);
- ``score_<name>`` one stage per detector: score ``val`` and every test split into ``scores.csv``
                (the detectors with per-pixel maps write them under ``maps/<split>/<map>/``);
- ``uncertainty`` pixel level: sparsification (AUSE / AURG) of every map against the depth error;
- ``report``    tables (Table S1 per layer, Table S2 per method, depth, pixel level, risk-coverage,
                the OpenOOD layout and ``tables/leaderboard.csv``) and plots.

Everything lands under ``cfg.out``. The world, data and MDE numbers of each size are in
:data:`PRESETS`; each detector's options per size are in :mod:`dsdtool.benchmark.presets`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from dsdtool.benchmark.field_groups import demo_groups
from dsdtool.benchmark.monitor_stage import monitor_stage
from dsdtool.benchmark.presets import PRESETS, detector_preset, detector_presets
from dsdtool.benchmark.stages import Stage, run_stages
from dsdtool.core.config import write_config
from dsdtool.core.errors import ConfigError
from dsdtool.core.outputs import atomic_write_text
from dsdtool.data.base import DatasetRef
from dsdtool.detectors.registry import DETECTORS, PAPER_DETECTORS, get_detector
from dsdtool.models.layers import LAYER_NAMES
from dsdtool.models.train_mde import MDE_ARCHS

DEMO_WORLDS = ("driving", "drone")
DEMO_SIZES = ("tiny", "small", "bench", "paper")


@dataclass(frozen=True)
class DemoConfig:
    """`dsdtool demo`: the whole DSD evaluation on the built-in synthetic data.

    size: ``small`` (default: the quick look, a smoke run of every stage in minutes on 2 CPU
    cores; its numbers do not rank detectors), ``bench`` (the size that ranks them: >= 300 ID
    and 300 images per OOD split, six shift families at three calibrated severities, within
    an hour per seed on 2 cores, docs/demo.md; driving world), ``paper`` (640x192 and the paper's epochs, for a
    machine with a GPU), ``tiny`` (seconds; the test suite's smoke run). The per-size numbers live in ``dsdtool.benchmark.presets.PRESETS`` and in
    ``dsdtool.benchmark.presets.DETECTOR_PRESETS``.
    detectors: which detectors to run; the default is the paper's comparison (i2i and the four
    baselines of Table S2), ``imgdec``, ``post``, ``drop`` and ``log`` can be added (each costs
    minutes of CPU at size small). layers: the I2I inputs. world_dir: where the world's
    stages (data, MDE, calibration, caches, depth) keep their outputs and markers (None: in
    ``out``); runs that share it (other detector seeds) reuse the world. world_seed: the seed of
    the world and MDE (None: ``seed``); ``seed`` alone then seeds the detectors. mde_arch:
    ``train-mde --arch`` (resnet; vit-dpt: the MDE and the stages after it under ``<world>/vit-dpt``).
    plots: draw the report's figures (False: tables only, `dsdtool report plots` draws them later;
    a run that turns them off removes the figures of an earlier run, which showed other scores).
    """

    out: Path = Path("demo_out")
    world: str = "driving"
    size: str = "small"
    detectors: tuple[str, ...] = PAPER_DETECTORS
    layers: tuple[str, ...] = ("X0", "X1", "X2", "X3", "X4")
    table_layer: int = 3
    device: str = "cpu"
    seed: int = 0
    workers: int = 2
    world_dir: Path | None = None
    world_seed: int | None = None
    mde_arch: str = "resnet"
    plots: bool = True

    def __post_init__(self):
        if self.world not in DEMO_WORLDS:
            raise ConfigError(f"--world: expected one of {', '.join(DEMO_WORLDS)}, got {self.world!r}")
        if self.mde_arch not in MDE_ARCHS:
            raise ConfigError(f"--mde-arch: expected one of {', '.join(MDE_ARCHS)}, got {self.mde_arch!r}")
        if self.size not in DEMO_SIZES:
            raise ConfigError(f"--size: expected one of {', '.join(DEMO_SIZES)}, got {self.size!r}")
        if not self.detectors:
            raise ConfigError("--detectors: give at least one detector")
        unknown = [d for d in self.detectors if d not in DETECTORS]
        if unknown:
            raise ConfigError(f"--detectors: unknown detector(s) {', '.join(map(repr, unknown))}; choose from {', '.join(DETECTORS)}")
        if len(set(self.detectors)) != len(self.detectors):
            raise ConfigError(f"--detectors: a detector is named twice in {','.join(self.detectors)}")
        bad = [x for x in self.layers if x not in LAYER_NAMES]
        if bad or not self.layers:
            raise ConfigError(f"layers: expected some of {', '.join(LAYER_NAMES)}, got {list(self.layers)}")
        if not 0 <= self.table_layer <= 4:
            raise ConfigError(f"--layer: expected 0..4, got {self.table_layer}")
        if self.workers < 1:
            raise ConfigError(f"--workers: expected >= 1, got {self.workers}")
        if PRESETS[self.size].get("graded") and self.world != "driving":
            raise ConfigError(f"--size {self.size}: its graded shifts (the other camera at three severities) are "
                              "defined for the driving world; use --world driving, or --size small for the drone world")

    @property
    def world_seed_used(self) -> int:
        """The seed of the world and the MDE: ``world_seed``, else ``seed``."""
        return self.seed if self.world_seed is None else self.world_seed



log = logging.getLogger(__name__)

CONDITIONS = {
    # The synthetic analogues of the paper's shifts (DDAD / Cityscapes: other cameras, other
    # places; plus weather and light).
    "driving": ("clear", "fog", "night", "rain", "domain"),
    # Mid-Air's climates: sunny (ID) vs foggy and sunset; plus an other-camera domain.
    "drone": ("clear", "fog", "dusk", "domain"),
}
FORMAT = {"driving": "kitti", "drone": "midair"}


# --- the demo's stages -----------------------------------------------------------------------


def _detector_config(name: str, overrides: dict):
    """The detector's config dataclass with the preset's overrides applied."""
    base = get_detector(name)().cfg
    fields = {f.name for f in dataclasses.fields(base)}
    unknown = sorted(set(overrides) - fields)
    if unknown:  # a typo in a preset must not be dropped silently
        raise ConfigError(f"demo preset for {name}: unknown option(s) {', '.join(unknown)}")
    return dataclasses.replace(base, **overrides)


@dataclass(frozen=True)
class _Demo:
    """What the stage functions of one demo share: its config and the paths it writes."""

    cfg: DemoConfig
    quiet: bool

    @property
    def preset(self) -> dict:
        return PRESETS[self.cfg.size]

    @property
    def fmt(self) -> str:
        return FORMAT[self.cfg.world]

    @property
    def out(self) -> Path:
        return Path(self.cfg.out)

    @property
    def world(self) -> Path:
        """Where the world's stages write: ``world_dir``, else the run's own folder."""
        return Path(self.cfg.world_dir) if self.cfg.world_dir is not None else self.out

    @property
    def world_home(self) -> Path | None:
        """The marker folder of the world's stages (None: the run's own)."""
        return Path(self.cfg.world_dir) if self.cfg.world_dir is not None else None

    @property
    def arch_world(self) -> Path:
        """Where the stages from the MDE on write: ``world``; ``world/<arch>`` for a ViT, so that
        runs of two architectures never share an MDE, a calibration or a cache."""
        return self.world if self.cfg.mde_arch == "resnet" else self.world / self.cfg.mde_arch

    @property
    def arch_home(self) -> Path | None:
        """The marker folder of those stages (``world_home`` for the ResNet)."""
        return self.world_home if self.cfg.mde_arch == "resnet" else self.arch_world

    @property
    def mde_preset(self) -> dict:
        """The preset's MDE schedule for this run's architecture (``mde_by_arch`` overrides)."""
        return {**self.preset, **self.preset.get("mde_by_arch", {}).get(self.cfg.mde_arch, {})}

    @property
    def graded(self) -> dict | None:
        return self.preset.get("graded")

    @property
    def data_root(self) -> Path:
        return self.world / "data" / f"{self.cfg.world}_{self.fmt}"

    @property
    def test_root(self) -> Path:
        """The root of the graded test splits (bench size: rendered after the calibration)."""
        return self.arch_world / "data" / f"{self.cfg.world}_{self.fmt}_test"

    @property
    def scores(self) -> Path:
        return self.out / "scores.csv"


def _split_refs(d: _Demo, done: dict) -> dict[str, DatasetRef]:
    """Every split the demo caches, in order (train, val, the test splits), as dataset references."""
    refs = {name: DatasetRef(d.fmt, d.data_root, path) for name, path in done["data"]["splits"].items()}
    for name, path in (done.get("tests") or {}).get("splits", {}).items():
        refs[name] = DatasetRef(d.fmt, d.test_root, path)
    for name, rec in (done.get("corrupt") or {}).items():
        refs[name] = DatasetRef(d.fmt, Path(rec["root"]), rec["split"])
    head = [n for n in ("train", "val") if n in refs]
    return {n: refs[n] for n in head + [n for n in refs if n.startswith("test_")]}


def _test_splits(done: dict) -> list[str]:
    return [s for s in done["extract"] if s.startswith("test_")]


def _caches(done: dict) -> dict[str, Path]:
    return {k: Path(v) for k, v in done["extract"].items()}


def _refs(d: _Demo, done: dict) -> tuple[tuple, tuple, tuple]:
    """(ID split, every OOD split, the OOD splits of the tables: not the fog sweep)."""
    from dsdtool.cache.reader import FeatureCache

    ds_name = str(FeatureCache.open(_caches(done)["train"]).attrs.get("dataset", d.fmt))
    ood_refs = tuple((ds_name, s) for s in _test_splits(done) if s != "test_clear")
    if done.get("calibrate"):  # bench: the tables take each family's middle severity
        from dsdtool.benchmark.severities import table_splits

        middle = set(table_splits(done["calibrate"]))
        return (ds_name, "test_clear"), ood_refs, tuple(r for r in ood_refs if r[1] in middle)
    return (ds_name, "test_clear"), ood_refs, tuple(r for r in ood_refs if not r[1].startswith("test_fog_b"))


def _data(d: _Demo, done: dict) -> dict:
    from dsdtool.data.synth.build import SynthConfig, synthesize

    p, cfg = d.preset, d.cfg
    height, width = p[f"{cfg.world}_hw"]
    graded = d.graded is not None  # bench: the test splits come after the calibration (_tests)
    m = synthesize(SynthConfig(
        out=d.data_root, world=cfg.world, fmt=d.fmt, frames=p["frames"], val_frames=p["val_frames"],
        test_frames=0 if graded else p["test_frames"], seq_frames=p["seq_frames"], height=height, width=width,
        conditions=("clear",) if graded else CONDITIONS[cfg.world], fog_betas=tuple(p["fog_betas"]), stereo=False,
        seed=cfg.world_seed_used, workers=cfg.workers, quiet=d.quiet))
    return {"root": str(m["root"]), "splits": {k: str(v) for k, v in m["splits"].items()},
            "frames": m.get("frames", {})}


def _mde(d: _Demo, done: dict) -> dict:
    from dsdtool.models.train_mde import TrainMDEConfig, train_mde

    p, cfg, splits = d.mde_preset, d.cfg, done["data"]["splits"]
    height, width = p[f"{cfg.world}_hw"]
    crop = p.get("mde_crop_width")  # driving only: the drone frames are narrower than the crop
    res = train_mde(TrainMDEConfig(
        data=DatasetRef(d.fmt, d.data_root, splits["train"]), out=d.arch_world / "mde", val_split=splits["val"],
        epochs=p["mde_epochs"], lr=p["mde_lr"], height=height, width=width, batch_size=p["mde_batch"],
        crop_width=crop if crop and crop < width else None,
        arch=cfg.mde_arch, device=cfg.device, seed=cfg.world_seed_used, workers=0), quiet=d.quiet)
    return res


def _calibrate(d: _Demo, done: dict) -> dict:
    """Bench: the three severities per family, measured with this world's MDE (dsdtool.benchmark.severities)."""
    from dsdtool.benchmark.severities import CalibrateConfig, calibrate

    g, (height, width) = d.graded, d.preset[f"{d.cfg.world}_hw"]
    return calibrate(CalibrateConfig(
        out=d.arch_world / "calibration", mde=d.arch_world / "mde", world=d.cfg.world, fmt=d.fmt, height=height,
        width=width, frames=g["calib_frames"], seq_frames=g["calib_seq_frames"],
        seed=d.cfg.world_seed_used + g["calib_seed_offset"], device=d.cfg.device, workers=d.cfg.workers,
        **{k: tuple(g[k]) for k in ("grid", "corrupt_families") if k in g}))


def _tests(d: _Demo, done: dict) -> dict:
    """Bench: the clear test split and every synth family at its calibrated severities."""
    from dsdtool.benchmark.severities import split_conditions
    from dsdtool.data.synth.build import SynthConfig, synthesize

    p, cfg = d.preset, d.cfg
    height, width = p[f"{cfg.world}_hw"]
    m = synthesize(SynthConfig(
        out=d.test_root, world=cfg.world, fmt=d.fmt, frames=0, val_frames=0, test_frames=p["test_frames"],
        seq_frames=p["seq_frames"], height=height, width=width,
        conditions=("clear", *split_conditions(done["calibrate"])), stereo=False, seed=cfg.world_seed_used,
        workers=cfg.workers, quiet=d.quiet))
    return {"root": str(m["root"]), "splits": {k: str(v) for k, v in m["splits"].items()}}


def _corrupt(d: _Demo, done: dict) -> dict:
    """Bench: the picked ``datasets corrupt`` families of test_clear at their calibrated levels."""
    from dsdtool.benchmark.severities import corrupt_levels
    from dsdtool.data.corruption.copies import DatasetsCorruptConfig, corrupt_dataset

    out = {}
    for fam, levels in corrupt_levels(done["calibrate"]).items():
        res = corrupt_dataset(DatasetsCorruptConfig(
            data=DatasetRef(d.fmt, d.test_root, done["tests"]["splits"]["test_clear"]),
            out=d.arch_world / "data" / "corrupt" / fam, corruptions=(fam,), severities=levels,
            seed=d.cfg.world_seed_used, workers=0), quiet=d.quiet)
        for t in res.targets:
            out[t.split_name] = {"root": str(t.root), "split": str(t.split_file)}
    return out


def _extract(d: _Demo, done: dict) -> dict[str, str]:
    from dsdtool.cache.extract import ExtractConfig, extract

    written = {}
    for name, ref in _split_refs(d, done).items():
        path = extract(ExtractConfig(data=ref, out=d.arch_world / "cache", mde=d.arch_world / "mde",
                                     layers=tuple(d.cfg.layers), batch_size=16, device=d.cfg.device), quiet=d.quiet)
        written[name] = str(path)
    return written


def _depth(d: _Demo, done: dict) -> list[str]:
    from dsdtool.evaluation.depth import EvalDepthConfig, eval_depth

    caches, written = _caches(done), []
    for name in _test_splits(done):
        path = d.arch_world / "depth" / f"{name}.csv"
        eval_depth(EvalDepthConfig(cache=caches[name], out=path, scaling="none"))
        written.append(str(path))
    return written


def _fit_owned(fit, cfg, quiet: bool):
    """``fit(cfg)``; the stage owns its folder, so a finished fit with other options left there by
    a failed run (no stage marker) is refit, while a same-options fit still loads or resumes."""
    from dsdtool.core.errors import StaleFitError

    try:
        return fit(cfg, quiet=quiet)
    except StaleFitError:
        log.warning("%s: a finished fit with other options (left by a failed run); refitting it", cfg.out)
        return fit(dataclasses.replace(cfg, restart=True), quiet=quiet)


def _fit_i2i(d: _Demo, i2i_cfg, done: dict) -> list:
    from dsdtool.detectors.fitting import TrainI2IConfig, train_i2i
    caches = _caches(done)
    cfg = TrainI2IConfig(
        cache=caches["train"], out=d.out / "models" / "i2i", layers=tuple(d.cfg.layers), i2i=i2i_cfg,
        val_cache=caches["val"], device=d.cfg.device, seed=d.cfg.seed)
    return _fit_owned(train_i2i, cfg, d.quiet)


def _fit_baseline(d: _Demo, name: str, det_cfg, done: dict) -> dict:
    from dsdtool.detectors.fitting import BaselineFitConfig, fit_baseline
    caches = _caches(done)
    cfg = BaselineFitConfig(
        name=name, cache=caches["train"], out=d.out / "models" / name, detector=det_cfg,
        val_cache=caches["val"], device=d.cfg.device, seed=d.cfg.seed)
    return _fit_owned(fit_baseline, cfg, d.quiet)


def _score(d: _Demo, det: str, done: dict) -> dict:
    """Score ``val`` and every test split with ``det`` into ``scores.csv`` (its rows only: a rerun
    first drops the rows and maps it wrote before, so the other detectors' stay)."""
    from dsdtool.detectors.registry import get_detector
    from dsdtool.scoring.maps import drop_maps
    from dsdtool.scoring.run import ScoreConfig, run_score
    from dsdtool.scoring.scores_file import drop_scores

    caches, timing = _caches(done), {}
    id_ref, _, main_ood = _refs(d, done)
    drop_scores(d.scores, detector=det)
    drop_maps(d.out / "maps", det)
    with_maps = get_detector(det).has_maps
    # the pixel-level evaluation reads maps: of every test split, or at the bench size of the
    # tables' splits (clear and each family's middle severity)
    map_splits = set(_test_splits(done)) if d.graded is None else {id_ref[1], *(r[1] for r in main_ood)}
    for name in ("val", *_test_splits(done)):
        maps = d.out / "maps" / name if with_maps and name in map_splits else None
        res = run_score(ScoreConfig(
            cache=caches[name], detector=det, model=d.out / "models" / det, out=d.scores, maps=maps,
            device=d.cfg.device, seed=d.cfg.seed), quiet=d.quiet)
        timing[name] = res.get("images_per_s")
    return timing


def _uncertainty(d: _Demo, done: dict) -> list[str]:
    """Pixel level: sparsification of every detector map against the depth error, per test split."""
    from dsdtool.evaluation.uncertainty import EvalUncertaintyConfig, eval_uncertainty

    caches, written = _caches(done), []
    for name in _test_splits(done):
        maps = d.out / "maps" / name
        if not maps.is_dir():
            continue
        out = d.out / "uncertainty" / f"{name}.csv"
        eval_uncertainty(EvalUncertaintyConfig(cache=caches[name], maps=maps, out=out))
        written.append(str(out))
    return written


def _report(d: _Demo, done: dict) -> dict:
    from dsdtool.report.plots import ReportPlotsConfig, write_plots
    from dsdtool.report.tables import ReportTablesConfig, write_tables

    id_ref, ood_refs, main_ood = _refs(d, done)
    # beside Tables S1 / S2: the risk tables, the OpenOOD layout and the leaderboard (groups: field_groups)
    tables = write_tables(ReportTablesConfig(
        out=d.out / "tables", scores=d.scores, id_ref=id_ref, ood_refs=main_ood,
        layer=d.cfg.table_layer, depth=tuple(Path(x) for x in done["depth"]), seed=d.cfg.seed,
        uncertainty=tuple(Path(x) for x in done["uncertainty"]), risk=True, groups=demo_groups(main_ood),
        leaderboard=d.out / "tables" / "leaderboard.csv"), quiet=d.quiet)
    plots = [] if not d.cfg.plots else write_plots(ReportPlotsConfig(
        out=d.out / "plots", scores=d.scores, id_ref=id_ref, ood_refs=ood_refs, layer=d.cfg.table_layer,
        examples=d.out / "maps" if "i2i" in d.cfg.detectors else None, seed=d.cfg.seed,
        uncertainty=tuple(Path(x) for x in done["uncertainty"])), quiet=d.quiet)
    return {"tables": {k: str(v) for k, v in tables.items()}, "plots": [str(x) for x in plots]}


def _fit_stage_name(detector: str) -> str:
    return "i2i" if detector == "i2i" else f"baseline_{detector}"


def _fit_stages(d: _Demo) -> list[Stage]:
    """One stage per detector, each with its preset: ``i2i`` (an I2I per layer) first, then the baselines."""
    cfg, models = d.cfg, d.out / "models"
    stages = []
    for name in sorted(cfg.detectors, key=lambda n: n != "i2i"):  # stable: the baselines keep their order
        preset = detector_preset(name, cfg.size)
        det_cfg = _detector_config(name, preset)  # a bad preset fails here, before any stage runs
        if name == "i2i":
            stages.append(Stage("i2i", partial(_fit_i2i, d, det_cfg), reads="extract", outputs=(models / "i2i",),
                                options={"i2i": preset, "layers": list(cfg.layers), "seed": cfg.seed}))
        else:
            stages.append(Stage(f"baseline_{name}", partial(_fit_baseline, d, name, det_cfg), reads="extract",
                                outputs=(models / name,), options={"detector": name, "preset": preset, "seed": cfg.seed}))
    return stages


def _world_stages(d: _Demo) -> list[Stage]:
    """The world's stages: data, MDE, (bench: calibration, graded test splits, corruptions), caches, depth.

    They keep their markers in ``world_dir`` when one is given, so the runs of several detector
    seeds share one world.
    """
    cfg, p, w, home = d.cfg, d.preset, d.arch_world, d.arch_home
    data_keys = ("frames", "val_frames", "test_frames", "seq_frames", f"{cfg.world}_hw", "fog_betas")
    mde_keys = ("mde_epochs", "mde_batch", "mde_lr", "mde_crop_width")
    stages = [
        Stage("data", partial(_data, d), outputs=(d.data_root,), home=d.world_home,
              options={"world": cfg.world, "seed": cfg.world_seed_used, **{k: p[k] for k in data_keys},
                       **({"graded": p["graded"]} if d.graded else {})}),
        Stage("mde", partial(_mde, d), reads="data", outputs=(w / "mde",), home=home,
              options={k: d.mde_preset.get(k) for k in mde_keys} | ({} if cfg.mde_arch == "resnet" else {"arch": cfg.mde_arch})),
    ]
    last = "mde"
    if d.graded is not None:
        stages += [
            Stage("calibrate", partial(_calibrate, d), reads="mde", outputs=(w / "calibration",), home=home),
            Stage("tests", partial(_tests, d), reads="calibrate", outputs=(d.test_root,), home=home),
            Stage("corrupt", partial(_corrupt, d), reads="tests", outputs=(w / "data" / "corrupt",), home=home),
        ]
        last = "corrupt"
    return stages + [
        Stage("extract", partial(_extract, d), reads=last, outputs=(w / "cache",), home=home,
              options={"layers": list(cfg.layers)}),
        Stage("depth", partial(_depth, d), reads="extract", outputs=(w / "depth",), home=home),
    ]


def demo_stages(cfg: DemoConfig, *, quiet: bool = False) -> list[Stage]:
    """The demo's stages for ``cfg``, in running order (:func:`run_stages` numbers them)."""
    d = _Demo(cfg, quiet)
    out = d.out
    return [
        *_world_stages(d),
        *_fit_stages(d),
        *_score_stages(d),
        Stage("uncertainty", partial(_uncertainty, d), reads=_score_names(cfg), outputs=(out / "uncertainty",)),
        Stage("report", partial(_report, d), reads=(*_score_names(cfg), "depth", "uncertainty"),
              outputs=(out / "tables", out / "plots"),
              options={"layer": cfg.table_layer, "tables": "risk+openood"} | ({} if cfg.plots else {"plots": False})),
        Stage("monitor", partial(monitor_stage, d, split_refs=_split_refs), reads=("score_i2i",) if "i2i" in cfg.detectors else "report",
              outputs=(out / "monitor",), options={"layer": cfg.table_layer}),
    ]


def _score_names(cfg: DemoConfig) -> tuple[str, ...]:
    return tuple(f"score_{det}" for det in cfg.detectors)


def _score_stages(d: _Demo) -> list[Stage]:
    """One scoring stage per detector, reading its fit: a changed preset rescores that detector only."""
    maps = "every test split" if d.graded is None else "clear and the middle severities"
    return [Stage(f"score_{det}", partial(_score, d, det), reads=_fit_stage_name(det),
                  options={"detector": det, "seed": d.cfg.seed, "maps": maps})
            for det in d.cfg.detectors]


def _with_baselines(seconds: dict[str, float], cfg: DemoConfig) -> dict[str, float]:
    """``seconds`` rounded, with the baselines' sum as ``baselines`` and the scoring stages' as
    ``score`` (both just before the first ``score_<detector>``)."""
    fits = sum(seconds[f"baseline_{n}"] for n in cfg.detectors if n != "i2i")
    scores = sum(seconds[name] for name in _score_names(cfg))
    out = {}
    for name, s in seconds.items():
        if name == _score_names(cfg)[0]:
            out["baselines"], out["score"] = round(fits, 1), round(scores, 1)
        out[name] = round(s, 1)
    return out


def _preset_record(size: str) -> dict:
    """``OUT/preset.json``: the size's world, data and MDE numbers, then each detector's preset."""
    presets = {name: detector_presets(name) for name in DETECTORS}
    return {"size": size, **PRESETS[size], **{n: p[size] for n, p in presets.items() if size in p}}


def _drop_unlisted(d: _Demo) -> None:
    """Before a rerun with fewer detectors: the scores, maps and scoring markers of the detectors
    no longer asked for go, so the tables hold only those asked for (their fitted models stay)."""
    from dsdtool.scoring.maps import drop_maps
    from dsdtool.scoring.scores_file import drop_scores, scored_detectors

    stages = d.out / "stages"
    (stages / "score.json").unlink(missing_ok=True)  # an older run's one scoring stage for all detectors
    marked = {p.stem.removeprefix("score_") for p in stages.glob("score_*.json")} if stages.is_dir() else set()
    for det in sorted((marked | scored_detectors(d.scores)) - set(d.cfg.detectors)):
        drop_scores(d.scores, detector=det)
        drop_maps(d.out / "maps", det)
        (stages / f"score_{det}.json").unlink(missing_ok=True)


def run_demo(cfg: DemoConfig, *, quiet: bool = False) -> dict:
    """Run the demo into ``cfg.out``; returns a summary with the table paths and Markdown."""
    stages = demo_stages(cfg, quiet=quiet)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    import torch  # noqa: F401 - every stage needs it; loaded first, config.json's provenance names its threads and kernels

    write_config(cfg, out)
    atomic_write_text(out / "preset.json", json.dumps(_preset_record(cfg.size), indent=2, default=list) + "\n")
    _drop_unlisted(_Demo(cfg, quiet))
    from dsdtool.benchmark.reference import reference_speed

    ref_before = reference_speed()
    run = run_stages(stages, out)
    ref_after = reference_speed()
    id_ref, _, main_ood = _refs(_Demo(cfg, quiet), run.results)
    report = run.results["report"]
    summary = {
        "out": str(out), "world": cfg.world, "size": cfg.size, "id": f"{id_ref[0]}:{id_ref[1]}",
        "ood": [f"{d}:{s}" for d, s in main_ood], "tables": report["tables"], "plots": report["plots"],
        "stage_seconds": _with_baselines(run.seconds, cfg),
        "stage_seconds_when_run": _with_baselines(run.seconds_when_run, cfg),
        # the machine's speed before and after the stages (bare ResNet-18 at 320x96, images/s)
        "reference_images_per_s": [round(ref_before, 1), round(ref_after, 1)],
        "monitor": run.results.get("monitor"),
    }
    summary["notice"] = size_notice(cfg, run.results)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def size_notice(cfg: DemoConfig, done: dict) -> str:
    """What the numbers of this size are good for, with its sizes and steps (printed after the tables)."""
    p = PRESETS[cfg.size]
    epochs = p.get("mde_by_arch", {}).get(cfg.mde_arch, {}).get("mde_epochs", p["mde_epochs"])
    n_ood = len([s for s in done["extract"] if s.startswith("test_") and s != "test_clear"])
    sizes = (f"{p['frames']} training frames, {p['test_frames']} ID and {p['test_frames']} images per OOD split "
             f"({n_ood} OOD splits), MDE ({cfg.mde_arch}) {epochs} epochs")
    if cfg.size in ("bench", "paper"):
        return (f"size {cfg.size}: {sizes}; intervals are bootstrap 95 % over the test images of this one run, "
                "and another seed moves a cell by more than that: compare detectors on `make reproduction` "
                "(three seeds; its run intervals hold both).")
    return (f"note: size {cfg.size} is a smoke run ({sizes}; detectors train a few dozen steps): its numbers "
            "check that every stage works and do not rank detectors. For rankings run "
            "`dsdtool demo --size bench` (300 + 300 images per split, graded shifts; ~50 min per seed on 2 cores) "
            "or `make reproduction` (three seeds).")
