"""`dsdtool demo`: the whole seed-000 evaluation on the built-in synthetic data, one command.

Stages (each resumable; a rerun with the same options reuses what is finished):

1. ``data``      render the synthetic world in a real format (driving: KITTI raw; drone: Mid-Air)
                 with an ID training/validation set and paired test splits per condition;
2. ``mde``       train the Monodepth2-architecture depth network on the ID training split;
3. ``extract``   cache X0..X4 and the disparity of every split to HDF5;
4. ``depth``     depth metrics of every test split (the MDE degrades under the shifts);
5. ``i2i``       one pix2pix I2I per layer (the seed method);
6. ``baseline_<name>`` fit each baseline (vae, lr, ssd, ts, and any other detector asked for);
7. ``score``     score every test split with every detector into ``scores.csv``;
8. ``report``    tables (Table S1 per layer, Table S2 per method, depth) and plots.

Everything lands under ``cfg.out``. The world, data and MDE numbers of each size are in
:data:`PRESETS`; each detector's options per size are its class's ``presets``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from dsdtool.configio import write_config
from dsdtool.data.base import DatasetRef
from dsdtool.detectors.base import DETECTORS, SEED_DETECTORS, get_detector
from dsdtool.errors import ConfigError
from dsdtool.features import LAYER_NAMES

DEMO_WORLDS = ("driving", "drone")
DEMO_SIZES = ("tiny", "small", "paper")


@dataclass(frozen=True)
class DemoConfig:
    """`dsdtool demo`: the whole DSD evaluation on the built-in synthetic data.

    size: ``small`` (default; 320x96 driving / 128x128 drone, CPU budget <= 10 min on 2 cores),
    ``paper`` (640x192 and the seed's epochs, for a machine with a GPU), ``tiny`` (seconds; the
    test suite's smoke run). The per-size numbers live in ``dsdtool.demo.PRESETS`` and in
    each detector class's ``presets``.
    detectors: which detectors to run; the default is the seed's comparison (i2i and the four
    baselines of Table S2), ``imgdec``, ``post``, ``drop`` and ``log`` can be added (each costs
    minutes of CPU at size small). layers: the I2I inputs.
    """

    out: Path = Path("demo_out")
    world: str = "driving"
    size: str = "small"
    detectors: tuple[str, ...] = SEED_DETECTORS
    layers: tuple[str, ...] = ("X0", "X1", "X2", "X3", "X4")
    table_layer: int = 3
    device: str = "cpu"
    seed: int = 0
    workers: int = 2

    def __post_init__(self):
        if self.world not in DEMO_WORLDS:
            raise ConfigError(f"--world: expected one of {', '.join(DEMO_WORLDS)}, got {self.world!r}")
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



log = logging.getLogger(__name__)

# Per size and world: how much data, what resolution, how long the MDE trains. How long each
# detector trains is its class's ``presets`` (e.g. ``VAEDetector.presets``; :func:`detector_preset`).
# ``small`` is sized for <= 10 minutes on a 2-core CPU; ``paper`` uses 640x192 and the seed's
# epochs (pix2pix: 100 + 100) for a machine with a GPU; ``tiny`` is the test suite's smoke run.
PRESETS: dict[str, dict] = {
    "tiny": {
        "frames": 24, "val_frames": 8, "test_frames": 8, "seq_frames": 8,
        "driving_hw": (64, 96), "drone_hw": (64, 64),
        "mde_epochs": 1, "mde_batch": 8, "mde_lr": 3e-4,
        "fog_betas": (0.02, 0.08),
    },
    "small": {
        # measured on a quiet 2-core CPU (docs/demo.md): ~8 minutes in all
        "frames": 320, "val_frames": 32, "test_frames": 40, "seq_frames": 40,
        "driving_hw": (96, 320), "drone_hw": (128, 128),
        "mde_epochs": 2, "mde_batch": 8, "mde_lr": 1e-3, "mde_crop_width": 160,
        "fog_betas": (0.01, 0.04, 0.16),
    },
    "paper": {
        "frames": 4000, "val_frames": 400, "test_frames": 500, "seq_frames": 100,
        "driving_hw": (192, 640), "drone_hw": (384, 384),
        "mde_epochs": 20, "mde_batch": 12, "mde_lr": 1e-4,
        "fog_betas": (0.01, 0.02, 0.04, 0.08, 0.16),
    },
}

CONDITIONS = {
    # The synthetic analogues of the seed's shifts (DDAD / Cityscapes: other cameras, other
    # places; plus weather and light).
    "driving": ("clear", "fog", "night", "rain", "domain"),
    # Mid-Air's climates: sunny (ID) vs foggy and sunset; plus an other-camera domain.
    "drone": ("clear", "fog", "dusk", "domain"),
}
FORMAT = {"driving": "kitti", "drone": "midair"}


def _fingerprint(payload: dict) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


class _Stages:
    """Markers under ``out/stages/`` so a rerun skips finished stages.

    A stage's fingerprint covers the options it uses and the fingerprints of the stages it
    reads, so changing one detector's preset refits that detector only, and a retrained MDE
    re-extracts every cache. A stage whose marker holds another fingerprint is stale: its
    outputs and marker are removed before it runs again (a stage killed midway has no marker,
    and keeps its partial outputs, which its own resume picks up).
    """

    def __init__(self, out: Path):
        self.dir = out / "stages"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.timings: dict[str, float] = {}  # this run (0 for a reused stage)
        self.recorded: dict[str, float] = {}  # when each stage ran
        self.fps: dict[str, str] = {}

    def run(self, name: str, fn, *, index: int, total: int, key: dict, outputs=()):
        fp = _fingerprint({"stage": name, **key})
        self.fps[name] = fp
        marker = self.dir / f"{name}.json"
        if marker.is_file():
            rec = json.loads(marker.read_text())
            if rec.get("fingerprint") == fp:
                log.info("demo stage %d/%d %s: done before, reused", index, total, name)
                self.timings[name] = 0.0
                self.recorded[name] = float(rec.get("seconds", 0.0))
                return rec.get("result")
            log.info("demo stage %d/%d %s: options changed since the last run; removing its outputs", index, total, name)
            for path in map(Path, outputs):
                if path.is_dir():
                    shutil.rmtree(path)
                elif path.exists():
                    path.unlink()
            marker.unlink()
        log.info("demo stage %d/%d %s ...", index, total, name)
        t0 = time.perf_counter()
        result = fn()
        dt = time.perf_counter() - t0
        self.timings[name] = self.recorded[name] = dt
        tmp = marker.with_suffix(".tmp")
        tmp.write_text(json.dumps({"fingerprint": fp, "seconds": round(dt, 2), "result": result},
                                  indent=2, default=str) + "\n")
        tmp.replace(marker)
        log.info("demo stage %d/%d %s: %.1f s", index, total, name, dt)
        return result


def detector_preset(name: str, size: str) -> dict:
    """The options detector ``name`` trains with at demo size ``size`` (its class's ``presets``)."""
    return get_detector(name).presets.get(size, {})


def _detector_config(name: str, overrides: dict):
    """The detector's config dataclass with the preset's overrides applied."""
    base = get_detector(name)().cfg
    fields = {f.name for f in dataclasses.fields(base)}
    unknown = sorted(set(overrides) - fields)
    if unknown:  # a typo in a preset must not be dropped silently
        raise ConfigError(f"demo preset for {name}: unknown option(s) {', '.join(unknown)}")
    return dataclasses.replace(base, **overrides)


def _preset_record(size: str) -> dict:
    """``OUT/preset.json``: the size's world, data and MDE numbers, then each detector's preset."""
    presets = {name: get_detector(name).presets for name in DETECTORS}
    return {"size": size, **PRESETS[size], **{n: p[size] for n, p in presets.items() if size in p}}


def run_demo(cfg: DemoConfig, *, quiet: bool = False) -> dict:
    """Run the demo into ``cfg.out``; returns a summary with the table paths and Markdown."""
    from dsdtool.cache import FeatureCache
    from dsdtool.data.synth.build import SynthConfig, synthesize
    from dsdtool.detectors.fitting import BaselineFitConfig, TrainI2IConfig, fit_baseline, train_i2i
    from dsdtool.evaluate import EvalDepthConfig, eval_depth
    from dsdtool.extract import ExtractConfig, extract
    from dsdtool.models.train_mde import TrainMDEConfig, train_mde
    from dsdtool.report.plots import ReportPlotsConfig, write_plots
    from dsdtool.report.tables import ReportTablesConfig, write_tables
    from dsdtool.scoring import ScoreConfig, run_score

    p = PRESETS[cfg.size]
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    write_config(cfg, out)
    (out / "preset.json").write_text(json.dumps(_preset_record(cfg.size), indent=2, default=list) + "\n")
    stages = _Stages(out)
    total = 8
    fmt = FORMAT[cfg.world]
    height, width = p[f"{cfg.world}_hw"]
    data_root = out / "data" / f"{cfg.world}_{fmt}"
    conditions = CONDITIONS[cfg.world]

    def stage_data():
        m = synthesize(SynthConfig(
            out=data_root, world=cfg.world, fmt=fmt, frames=p["frames"], val_frames=p["val_frames"],
            test_frames=p["test_frames"], seq_frames=p["seq_frames"], height=height, width=width,
            conditions=conditions, fog_betas=tuple(p["fog_betas"]), stereo=False, seed=cfg.seed,
            workers=cfg.workers, quiet=quiet))
        return {"root": str(m["root"]), "splits": {k: str(v) for k, v in m["splits"].items()},
                "frames": m.get("frames", {})}

    data_keys = ("frames", "val_frames", "test_frames", "seq_frames", f"{cfg.world}_hw", "fog_betas")
    data = stages.run("data", stage_data, index=1, total=total, outputs=[data_root],
                      key={"world": cfg.world, "seed": cfg.seed, **{k: p[k] for k in data_keys}})
    splits = data["splits"]
    test_splits = [s for s in splits if s.startswith("test_")]

    mde_dir = out / "mde"

    crop = p.get("mde_crop_width")  # driving only: the drone frames are narrower than the crop

    def stage_mde():
        res = train_mde(TrainMDEConfig(
            data=DatasetRef(fmt, data_root, splits["train"]), out=mde_dir, val_split=splits["val"],
            epochs=p["mde_epochs"], lr=p["mde_lr"], height=height, width=width, batch_size=p["mde_batch"],
            crop_width=crop if crop and crop < width else None,
            device=cfg.device, seed=cfg.seed, workers=0), quiet=quiet)
        return json.loads(json.dumps(res, default=str))

    stages.run("mde", stage_mde, index=2, total=total, outputs=[mde_dir],
               key={"up": stages.fps["data"], **{k: p.get(k) for k in ("mde_epochs", "mde_batch", "mde_lr", "mde_crop_width")}})

    cache_dir = out / "cache"
    caches: dict[str, Path] = {}

    def stage_extract():
        done = {}
        for name in ("train", "val", *test_splits):
            path = extract(ExtractConfig(
                data=DatasetRef(fmt, data_root, splits[name]), out=cache_dir, mde=mde_dir,
                layers=tuple(cfg.layers), batch_size=16, device=cfg.device), quiet=quiet)
            done[name] = str(path)
        return done

    caches = {k: Path(v) for k, v in stages.run("extract", stage_extract, index=3, total=total, outputs=[cache_dir],
                                                  key={"up": stages.fps["mde"], "layers": list(cfg.layers)}).items()}
    ds_name = str(FeatureCache.open(caches["train"]).attrs.get("dataset", fmt))

    def stage_depth():
        written = []
        depth_dir = out / "depth"
        for name in test_splits:
            path = depth_dir / f"{name}.csv"
            eval_depth(EvalDepthConfig(cache=caches[name], out=path, scaling="none"))
            written.append(str(path))
        return written

    depth_csvs = [Path(x) for x in stages.run("depth", stage_depth, index=4, total=total, outputs=[out / "depth"],
                                              key={"up": stages.fps["extract"]})]

    models = out / "models"
    detectors = [d for d in cfg.detectors]
    if "i2i" in detectors:
        i2i_preset = detector_preset("i2i", cfg.size)

        def stage_i2i():
            i2i_cfg = _detector_config("i2i", i2i_preset)
            res = train_i2i(TrainI2IConfig(
                cache=caches["train"], out=models / "i2i", layers=tuple(cfg.layers), i2i=i2i_cfg,
                val_cache=caches["val"], device=cfg.device, seed=cfg.seed), quiet=quiet)
            return json.loads(json.dumps(res, default=str))

        stages.run("i2i", stage_i2i, index=5, total=total, outputs=[models / "i2i"],
                   key={"up": stages.fps["extract"], "i2i": i2i_preset, "layers": list(cfg.layers)})

    baselines = [d for d in detectors if d != "i2i"]

    baseline_seconds = 0.0
    for name in baselines:
        def stage_baseline(name=name):
            det_cfg = _detector_config(name, detector_preset(name, cfg.size))
            res = fit_baseline(BaselineFitConfig(
                name=name, cache=caches["train"], out=models / name, detector=det_cfg,
                val_cache=caches["val"], device=cfg.device, seed=cfg.seed), quiet=quiet)
            return json.loads(json.dumps(res, default=str))

        stages.run(f"baseline_{name}", stage_baseline, index=6, total=total, outputs=[models / name],
                   key={"up": stages.fps["extract"], "detector": name, "preset": detector_preset(name, cfg.size)})
        baseline_seconds += stages.timings[f"baseline_{name}"]
    stages.timings["baselines"] = baseline_seconds
    stages.recorded["baselines"] = sum(stages.recorded[f"baseline_{n}"] for n in baselines)

    scores = out / "scores.csv"

    def stage_score():
        timing = {}
        for det in detectors:
            for name in ("val", *test_splits):
                maps = out / "maps" / name if det == "i2i" and name in ("test_clear", "test_fog") else None
                res = run_score(ScoreConfig(
                    cache=caches[name], detector=det, model=models / det, out=scores, maps=maps,
                    device=cfg.device, seed=cfg.seed), quiet=quiet)
                timing[f"{det}/{name}"] = res.get("images_per_s")
        return timing

    stages.run("score", stage_score, index=7, total=total,
               outputs=[scores, scores.with_name(scores.name + ".runs.jsonl"), out / "maps"],
               key={"up": [stages.fps["i2i" if d == "i2i" else f"baseline_{d}"] for d in detectors],
                    "detectors": detectors})

    id_ref = (ds_name, "test_clear")
    ood_refs = tuple((ds_name, s) for s in test_splits if s != "test_clear")
    main_ood = tuple(r for r in ood_refs if not r[1].startswith("test_fog_b"))

    def stage_report():
        tables = write_tables(ReportTablesConfig(
            out=out / "tables", scores=scores, id_ref=id_ref, ood_refs=main_ood,
            layer=cfg.table_layer, depth=tuple(depth_csvs)), quiet=quiet)
        plots = write_plots(ReportPlotsConfig(
            out=out / "plots", scores=scores, id_ref=id_ref, ood_refs=ood_refs, layer=cfg.table_layer,
            examples=out / "maps" if "i2i" in detectors else None), quiet=quiet)
        return {"tables": {k: str(v) for k, v in tables.items()}, "plots": [str(x) for x in plots]}

    report = stages.run("report", stage_report, index=8, total=total, outputs=[out / "tables", out / "plots"],
                        key={"up": [stages.fps["score"], stages.fps["depth"]], "layer": cfg.table_layer})
    summary = {
        "out": str(out), "world": cfg.world, "size": cfg.size, "id": f"{id_ref[0]}:{id_ref[1]}",
        "ood": [f"{d}:{s}" for d, s in main_ood], "tables": report["tables"], "plots": report["plots"],
        "stage_seconds": {k: round(v, 1) for k, v in stages.timings.items()},
        "stage_seconds_when_run": {k: round(v, 1) for k, v in stages.recorded.items()},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
