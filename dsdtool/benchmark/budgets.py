"""Budget curves: each detector's AUROC against its training budget, on a validation shift.

``python -m dsdtool.benchmark.budgets --world-dir repro_out/world --size bench --out budgets_out``
(``make budgets``) reuses a finished world (its MDE, caches and calibration, as ``make
reproduction`` leaves them) and fits every detector of the paper's table (``i2i`` per layer,
``vae``, ``lr``, ``ssd``, ``ts``) at several training budgets: the length of the size's preset
(epochs, with the I2I's decay epochs and ``ts``'s step epochs scaled alike) times each of
``--lengths`` and, for the I2I, the generator width ``ngf`` at each of ``--ngf`` (at length x1:
the capacity curve; the product of the two would cost the ngf-32 fit ten times over). Each fit is
scored on a **validation shift** that no table uses: ``--val-images`` frames rendered from the
calibration world (its seed, never the test world's) as ID, and the same frames under a ``datasets
corrupt`` family that the tables do not show (:func:`validation_shift`: by default
``gaussian_noise``, at the level the calibration measured nearest +50 % Abs Rel) as OOD. Its
caches are built once through the project's extract path, as resumable stages.

Per (detector, budget, seed) cell: the fit (``dsdtool fit``'s library side; the world's ``val``
split gives the thresholds, as in the demo), the scores of ID-val and OOD-val, the AUROC with
its 95 % bootstrap interval over the images (:mod:`dsdtool.report.bootstrap`), the fit and
score seconds and the training steps. A cell is written atomically (``cells/<det>/<budget>/
seed<S>/cell.json``) when it is complete, so a killed run resumes: done cells are skipped and a
fit killed midway resumes from its epoch checkpoint. Then ``curves.csv``, ``verdict.json``, the
figure and the Markdown block (:mod:`dsdtool.benchmark.budget_curves`), which also goes between
the budgets markers of ``--doc``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import shutil
import time
import zlib
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from dsdtool.benchmark import budget_curves as bc
from dsdtool.benchmark.presets import PRESETS, detector_preset
from dsdtool.benchmark.stages import Stage, recorded_seconds, run_stages
from dsdtool.core.errors import ConfigError, DsdError
from dsdtool.core.outputs import atomic_write_bytes, atomic_write_csv, atomic_write_text

log = logging.getLogger(__name__)

PAPER_TABLE = ("i2i", "vae", "lr", "ssd", "ts")
# The config fields that make a detector's training length; the first is the epochs, the
# others are schedule points scaled with it (the I2I's linear decay, ts's LR step).
LENGTH_FIELDS = {"i2i": ("epochs", "decay_epochs"), "ts": ("epochs", "step_epochs")}
# The validation family, in order of preference: the first the tables do not use, from a
# RoboDepth group the tables do not use where there is one.
VAL_FAMILIES = ("gaussian_noise", "motion_blur", "zoom_blur", "pixelate", "jpeg_compression", "shot_noise")
VAL_LEVEL_DEFAULT = 3  # the middle level, where the world has no calibration (sizes tiny, small)
FULL_LENGTHS = (1.0, 3.0, 10.0)  # the full plan: each preset's length at x1 / x3 / x10 ...
FULL_NGF = (8, 16, 32)  # ... and the I2I's width at ngf 8 / 16 / 32
# The preset a detector's curves were run around, per size, where the preset has since moved
# along one of them (the move its curve justified; docs/reproduction.md, "Budget curves"): the
# curves keep that base and their cells, and the moved preset is marked where it lies on them.
CURVE_BASES: dict[str, dict[str, dict]] = {"bench": {"i2i": {"ngf": 8}, "ts": {"epochs": 2, "step_epochs": 2}}}
CALIB_SEED_OFFSET = 1000  # the calibration world's seed: the world seed + this (severities.py)
N_BOOT = 1000
CI = 0.95


@dataclass(frozen=True)
class BudgetsConfig:
    """The budget curves (:func:`run_budgets`): which world, which budgets, which validation shift.

    world_dir: a finished demo world (its ``stages/`` markers: data, mde, extract; calibrate at
    the bench size). lengths: multipliers of the preset's training length. ngf: I2I widths,
    each at length x1. val_images: frames of the validation world (None: the size's test
    frames). val_family / val_level: the OOD-val corruption (None: :func:`validation_shift`
    chooses). doc: the page whose budgets markers get the block (None: none). report_only: fit
    nothing; the curves, verdict and block of the cells done so far (a part run still going).
    """

    world_dir: Path
    out: Path = Path("budgets_out")
    size: str = "bench"
    seeds: tuple[int, ...] = (0,)
    detectors: tuple[str, ...] = PAPER_TABLE
    lengths: tuple[float, ...] = FULL_LENGTHS
    ngf: tuple[int, ...] = FULL_NGF
    val_images: int | None = None
    val_family: str | None = None
    val_level: int | None = None
    doc: Path | None = None
    device: str = "cpu"
    workers: int = 2
    report_only: bool = False

    def __post_init__(self):
        from dsdtool.detectors.registry import DETECTORS

        if self.size not in PRESETS:
            raise ConfigError(f"--size: expected one of {', '.join(PRESETS)}, got {self.size!r}")
        unknown = [d for d in self.detectors if d not in DETECTORS]
        if not self.detectors or unknown:
            raise ConfigError(f"--detectors: expected some of {', '.join(DETECTORS)}, got {','.join(self.detectors)}")
        if not self.lengths or any(x <= 0 for x in self.lengths) or len(set(self.lengths)) != len(self.lengths):
            raise ConfigError(f"--lengths: expected distinct multipliers > 0 such as 1,3,10, got {list(self.lengths)}")
        if any(g < 1 for g in self.ngf) or len(set(self.ngf)) != len(self.ngf):
            raise ConfigError(f"--ngf: expected distinct widths >= 1 such as 8,16,32, got {list(self.ngf)}")
        if self.val_images is not None and self.val_images < 2:
            raise ConfigError(f"--val-images: expected >= 2, got {self.val_images}")
        if not self.seeds:
            raise ConfigError("--seeds: give at least one seed")


# --- the world and the validation shift --------------------------------------------------------


def _marker(world: Path, stage: str) -> dict | None:
    path = world / "stages" / f"{stage}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def read_world(world: Path, size: str) -> dict:
    """What the budgets reuse of a finished world: its caches, MDE, severities and seeds.

    DsdError naming the folder and the command that makes it when a stage is missing.
    """
    world = Path(world)
    missing = [s for s in ("data", "mde", "extract") if _marker(world, s) is None]
    if missing:
        raise DsdError(f"--world-dir {world}: no finished {', '.join(missing)} stage (stages/*.json); make the world "
                       f"with `python -m dsdtool.benchmark.reproduction --out repro_out --seeds 0 --size {size} --run-only` "
                       "(its world and seed 0; or `make reproduction`), or pass a `dsdtool demo --out` folder")
    data, extract = _marker(world, "data")["result"], _marker(world, "extract")["result"]
    want = PRESETS[size]["frames"]
    if int(data.get("frames", {}).get("train", want)) != want:
        raise DsdError(f"--world-dir {world}: a world of {data['frames']['train']} training frames, not size {size}'s "
                       f"{want}; pass the --size it was made at")
    if not (world / "mde").is_dir() or not {"train", "val"} <= set(extract):
        raise DsdError(f"--world-dir {world}: no mde/ or no train/val caches; rerun its demo (it resumes)")
    severities = None
    if _marker(world, "calibrate") is not None:
        from dsdtool.benchmark.severities import SEVERITIES_FILE, read_severities

        severities = read_severities(world / "calibration" / SEVERITIES_FILE)
    cfg = json.loads((world / "config.json").read_text()) if (world / "config.json").is_file() else {}
    world_seed = cfg.get("world_seed") if cfg.get("world_seed") is not None else cfg.get("seed", 0)
    val_seed = int(severities["seed"]) if severities else int(world_seed) + CALIB_SEED_OFFSET
    return {"dir": world, "train": Path(extract["train"]), "val": Path(extract["val"]), "mde": world / "mde",
            "severities": severities, "val_seed": val_seed, "mde_fingerprint": _marker(world, "mde")["fingerprint"]}


def validation_shift(severities: dict | None, family: str | None = None, level: int | None = None) -> dict:
    """The OOD-val corruption: family, level and why (the calibration's measured Abs Rel rise, where known).

    ``severities``: the world's ``severities.json`` (None: no calibration, level 3). A family the
    tables show (the calibration's ``corrupt_picked``) is refused.
    """
    from dsdtool.data.corruption.families import GROUPS

    tables = tuple(severities["corrupt_picked"]) if severities else ()
    group = {c: g for g, members in GROUPS.items() for c in members}
    if family is None:
        free = [f for f in VAL_FAMILIES if f not in tables]
        other_group = [f for f in free if group.get(f) not in {group.get(t) for t in tables}]
        family = (other_group or free)[0]
    if family not in group:
        raise ConfigError(f"--val-family: {family!r} is not a `datasets corrupt` family; choose one of "
                          f"{', '.join(c for m in GROUPS.values() for c in m)}")
    if family in tables:
        raise ConfigError(f"--val-family {family}: the tables show it (the calibration picked {', '.join(tables)}); "
                          "choose a family they do not use, e.g. gaussian_noise")
    rec = (severities or {}).get("families", {}).get(family)
    how = "a fixed level: this world has no calibration"
    if level is None and rec:
        level = int(rec["chosen"][len(rec["chosen"]) // 2])
        how = "the calibration's level nearest +50 % Abs Rel"
    elif level is not None:
        how = "--val-level"
    level = VAL_LEVEL_DEFAULT if level is None else int(level)
    if not 1 <= level <= 5:
        raise ConfigError(f"--val-level: expected 1..5, got {level}")
    rise = None
    if rec and level in rec["levels"]:
        rise = float(rec["rise"][list(rec["levels"]).index(level)])
    return {"family": family, "level": level, "how": how, "calibrated_rise": rise, "table_families": list(tables)}


def _val_data(cfg: BudgetsConfig, world: dict, n: int, done: dict) -> dict:
    from dsdtool.data.synth.build import SynthConfig, synthesize

    p = PRESETS[cfg.size]
    height, width = p["driving_hw"]
    seq = (p.get("graded") or {}).get("calib_seq_frames", p["seq_frames"])
    m = synthesize(SynthConfig(
        out=cfg.out / "validation" / "data", world="driving", fmt="kitti", frames=0, val_frames=0, test_frames=n,
        seq_frames=seq, height=height, width=width, conditions=("clear",), stereo=False, seed=world["val_seed"],
        workers=cfg.workers, quiet=True))
    return {"root": str(m["root"]), "split": str(m["splits"]["test_clear"])}


def _val_corrupt(cfg: BudgetsConfig, world: dict, shift: dict, done: dict) -> dict:
    from dsdtool.data.base import DatasetRef
    from dsdtool.data.corruption.copies import DatasetsCorruptConfig, corrupt_dataset

    res = corrupt_dataset(DatasetsCorruptConfig(
        data=DatasetRef("kitti", Path(done["val_data"]["root"]), done["val_data"]["split"]),
        out=cfg.out / "validation" / "corrupt", corruptions=(shift["family"],), severities=(shift["level"],),
        seed=world["val_seed"], workers=0), quiet=True)
    t = res.targets[0]
    return {"root": str(t.root), "split": str(t.split_file)}


def _val_extract(cfg: BudgetsConfig, world: dict, layers: tuple[str, ...], done: dict) -> dict:
    from dsdtool.cache.extract import ExtractConfig, extract
    from dsdtool.data.base import DatasetRef

    out = {}
    for name, rec in (("id", done["val_data"]), ("ood", done["val_corrupt"])):
        out[name] = str(extract(ExtractConfig(
            data=DatasetRef("kitti", Path(rec["root"]), rec["split"]), out=cfg.out / "validation" / "cache",
            mde=world["mde"], layers=layers, batch_size=16, device=cfg.device), quiet=True))
    return out


def validation_stages(cfg: BudgetsConfig, world: dict, shift: dict, layers: tuple[str, ...], n: int) -> list[Stage]:
    """Render the validation frames, corrupt them, cache both: resumable stages under ``out/stages``."""
    v = cfg.out / "validation"
    return [
        Stage("val_data", partial(_val_data, cfg, world, n), outputs=(v / "data",),
              options={"n": n, "seed": world["val_seed"], "size": cfg.size}),
        Stage("val_corrupt", partial(_val_corrupt, cfg, world, shift), reads="val_data", outputs=(v / "corrupt",),
              options={"family": shift["family"], "level": shift["level"]}),
        Stage("val_extract", partial(_val_extract, cfg, world, layers), reads="val_corrupt", outputs=(v / "cache",),
              options={"layers": list(layers), "mde": world["mde_fingerprint"]}),
    ]


# --- the cells ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cell:
    """One fit: a detector at one budget. ``points``: the (knob, value) rows of the curves it gives
    (the I2I at length x1 is also the capacity curve's preset-width point)."""

    detector: str
    tag: str
    options: dict
    points: tuple[tuple[str, float], ...]
    length: float = 1.0
    width: float = 1.0


def _scaled(value: int, mult: float, *, allow_zero: bool) -> int:
    return max(0 if allow_zero else 1, int(round(value * mult)))


def curve_base(detector: str, size: str) -> dict:
    """The config fields the detector's curves run around at ``size``: its preset, or where the
    preset stood before its curve moved it (:data:`CURVE_BASES`)."""
    return {**detector_preset(detector, size), **CURVE_BASES.get(size, {}).get(detector, {})}


def plan_cells(detectors, size: str, lengths, ngfs) -> list[Cell]:
    """The fits to run: per detector its curve base at each length and, for the I2I, at each width."""
    from dsdtool.detectors.flags import detector_config

    cells = []
    for det in detectors:
        preset = curve_base(det, size)
        base = detector_config(det, preset)
        fields = LENGTH_FIELDS.get(det, ("epochs",))
        if not all(hasattr(base, f) for f in fields):
            raise ConfigError(f"--detectors {det}: its config has no {fields[0]} to scale; leave it out of the budgets")
        preset_ngf = int(getattr(base, "ngf", 0)) if det == "i2i" else None
        for mult in lengths:
            opts = {**preset, **{f: _scaled(getattr(base, f), mult, allow_zero=f != "epochs") for f in fields}}
            points = [("length", float(mult))]
            if det == "i2i" and mult == 1 and preset_ngf in ngfs:
                points.append(("ngf", float(preset_ngf)))
            cells.append(Cell(det, f"length{mult:g}", opts, tuple(points), length=float(mult)))
        if det == "i2i":
            for g in ngfs:
                if g == preset_ngf and 1 in lengths:
                    continue  # the length-x1 fit is this point
                cells.append(Cell(det, f"ngf{g}", {**preset, "ngf": int(g)}, (("ngf", float(g)),),
                                  width=g / preset_ngf))
    return cells


def preset_points(detectors, size: str) -> dict[tuple[str, str], float | None]:
    """(detector, knob) -> where the size's preset lies on that curve: its length multiplier of
    the curve base (1 when the curves run around the preset) and the I2I's ngf; None on a curve
    that does not pass through it (the length curve of a base the preset has left along the ngf
    curve)."""
    from dsdtool.detectors.flags import detector_config

    out: dict[tuple[str, str], float | None] = {}
    for d in detectors:
        preset, base = detector_preset(d, size), curve_base(d, size)
        fields = LENGTH_FIELDS.get(d, ("epochs",))
        b, p = detector_config(d, base), detector_config(d, preset)
        mult = getattr(p, fields[0]) / getattr(b, fields[0])
        scaled = {f: _scaled(getattr(b, f), mult, allow_zero=f != "epochs") for f in fields}
        out[(d, "length")] = float(mult) if preset == {**base, **scaled} or preset == base else None
        if d == "i2i":
            ngf = float(p.ngf)
            out[(d, "ngf")] = ngf if preset == {**base, "ngf": int(ngf)} else None
    return out


def auroc_interval(id_scores, ood_scores, *, seed: int) -> tuple[float, float, float]:
    """AUROC and its 95 % percentile bootstrap interval (ID and OOD images resampled apart)."""
    from dsdtool.metrics.ood import OOD_KEYS, ood_metrics
    from dsdtool.report.bootstrap import bootstrap_ood_metrics

    point = ood_metrics(id_scores, ood_scores)["AUROC"]
    boot = bootstrap_ood_metrics(id_scores, ood_scores, n_boot=N_BOOT, seed=seed)[:, OOD_KEYS.index("AUROC")]
    lo, hi = np.percentile(boot, [50 * (1 - CI), 50 * (1 + CI)])
    return float(point), float(lo), float(hi)


def _steps(folder: Path) -> float:
    """The optimiser steps of a fitted model folder (its train_log.csv's last step), NaN if it logs none."""
    import pandas as pd

    log_csv = folder / "train_log.csv"
    if not log_csv.is_file():
        return float("nan")
    df = pd.read_csv(log_csv)
    return float(df["step"].max()) if "step" in df and len(df) else float("nan")


def _fingerprint(payload: dict) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _fit(cell: Cell, seed: int, world: dict, folder: Path, device: str) -> list[dict]:
    from dsdtool.core.errors import StaleFitError
    from dsdtool.detectors.fitting import fit_config, run_fit

    values = {"cache": world["train"], "val_cache": world["val"], "out": folder, "seed": seed, "device": device}
    if cell.detector == "i2i":
        from dsdtool.cache.reader import FeatureCache
        from dsdtool.models.layers import LAYER_NAMES

        with FeatureCache.open(world["train"]) as c:
            values["layers"] = tuple(x for x in LAYER_NAMES if x in c)
    cfg = fit_config(cell.detector, options=dict(cell.options), **values)
    try:
        return run_fit(cfg, quiet=True)
    except StaleFitError:  # a finished fit of other options left by an older plan: this cell owns the folder
        log.warning("%s: a fit with other options; refitting it", folder)
        return run_fit(dataclasses.replace(cfg, restart=True), quiet=True)


def context_fingerprint(world: dict, shift: dict, val: dict) -> str:
    """What every cell of one run shares: the world's caches and MDE, the validation shift and its caches."""
    return _fingerprint({"train": world["train"], "val": world["val"], "mde": world["mde_fingerprint"],
                         "shift": [shift["family"], shift["level"]], "caches": val})


def run_cell(cell: Cell, seed: int, world: dict, val: dict, context: str, size: str, out: Path, device: str) -> dict:
    """Fit, score and evaluate one cell (or read it back when done); its record with one row per variant and point.

    The record keeps ``context`` (:func:`context_fingerprint`) and the size's preset of the
    detector, by which :func:`gather` tells the cells of this shift and these presets.
    """
    from dsdtool.cache.reader import FeatureCache
    from dsdtool.scoring.run import load_detectors
    from dsdtool.scoring.scores_file import score_frame

    folder = out / "cells" / cell.detector / cell.tag / f"seed{seed}"
    marker = folder / "cell.json"
    fp = _fingerprint({"detector": cell.detector, "options": cell.options, "seed": seed, "context": context})
    if marker.is_file():
        rec = json.loads(marker.read_text())
        if rec.get("fingerprint") == fp:
            log.info("budgets: %s %s seed %d done before, skipped", cell.detector, cell.tag, seed)
            return {**rec, "skipped": True}
        log.info("budgets: %s %s seed %d: options changed; refitting", cell.detector, cell.tag, seed)
        shutil.rmtree(folder)
    log.info("budgets: %s %s seed %d: fitting %s", cell.detector, cell.tag, seed,
             ", ".join(f"{k}={v}" for k, v in cell.options.items() if k in (*LENGTH_FIELDS.get(cell.detector, ("epochs",)), "ngf")))
    t0 = time.perf_counter()
    summaries = _fit(cell, seed, world, folder / "model", device)
    fit_wall = time.perf_counter() - t0
    fit_s = {s.get("layer", ""): s.get("fit_seconds") for s in summaries}
    rows, frames, score_total = [], [], 0.0
    with FeatureCache.open(val["id"]) as c_id, FeatureCache.open(val["ood"]) as c_ood:
        for det in load_detectors(folder / "model", cell.detector):
            layer = getattr(det.cfg, "layer", "") if cell.detector == "i2i" else ""
            t1 = time.perf_counter()
            s_id = det.score(c_id, device=device, quiet=True, seed=seed)
            s_ood = det.score(c_ood, device=device, quiet=True, seed=seed)
            score_s = time.perf_counter() - t1
            score_total += score_s
            frames += [score_frame(c_id, cell.detector, s_id), score_frame(c_ood, cell.detector, s_ood)]
            steps = _steps(folder / "model" / layer if layer else folder / "model")
            fit_one = fit_s.get(layer) or (fit_wall / max(1, len(summaries)))
            for var in s_id:
                tag = zlib.crc32(f"{cell.detector}|{var}|{cell.tag}".encode())
                auroc, lo, hi = auroc_interval(s_id[var], s_ood[var], seed=int(np.random.SeedSequence([seed, tag]).generate_state(1)[0]))
                for knob, value in cell.points:
                    rows.append({"detector": cell.detector, "variant": var, "knob": knob, "value": value, "seed": seed,
                                 "auroc": auroc, "lo": lo, "hi": hi, "fit_s": round(float(fit_one), 3),
                                 "score_s": round(score_s, 3), "steps": steps})
    import pandas as pd

    atomic_write_csv(folder / "scores.csv", pd.concat(frames, ignore_index=True), float_format="%.9g")
    rec = {"fingerprint": fp, "context": context, "preset": curve_base(cell.detector, size),
           "detector": cell.detector, "tag": cell.tag, "seed": seed, "options": cell.options, "points": cell.points,
           "fit_s": round(fit_wall, 2), "score_s": round(score_total, 3),
           "steps": max((r["steps"] for r in rows if np.isfinite(r["steps"])), default=None), "rows": rows}
    atomic_write_text(marker, json.dumps(rec, indent=1, default=str) + "\n")
    return {**rec, "skipped": False}


def gather(out: Path, context: str, size: str) -> list[dict]:
    """Every done cell under ``out/cells`` of this validation shift and of the size's curve bases
    (:func:`curve_base`), whichever run made it (a part run with fewer ``--detectors`` or
    ``--lengths`` adds to the curves)."""
    found = []
    for marker in sorted((Path(out) / "cells").glob("*/*/seed*/cell.json")):
        rec = json.loads(marker.read_text())
        if rec.get("context") == context and rec.get("preset") == curve_base(rec["detector"], size):
            found.append(rec)
    order = {d: i for i, d in enumerate(PAPER_TABLE)}
    return sorted(found, key=lambda r: (order.get(r["detector"], len(order)), r["detector"], r["seed"],
                                        r["points"][0][0] != "length", r["points"][0][1]))


# --- the run -------------------------------------------------------------------------------------


def estimate(cfg: BudgetsConfig, cells: list[Cell], n: int) -> dict:
    """The run's cost estimate (:func:`dsdtool.benchmark.budget_curves.estimate_seconds`), with its source."""
    fit, score, source = bc.reference_costs(cfg.world_dir)
    done = (cfg.out / "stages" / "val_extract.json").is_file()
    todo = [{"detector": c.detector, "length": c.length, "width": c.width} for s in cfg.seeds for c in cells
            if not _done_before(cfg.out, c, s)]
    est = bc.estimate_seconds(todo, val_images=n, seeds=1, fit_x1=fit, score_per_image=score, data_done=done)
    return {**est, "source": source, "cells_left": len(todo)}


def _done_before(out: Path, cell: Cell, seed: int) -> bool:
    """Whether the cell has a record of its options (the estimate leaves it out; :func:`run_cell` checks it fully)."""
    marker = out / "cells" / cell.detector / cell.tag / f"seed{seed}" / "cell.json"
    return marker.is_file() and json.loads(marker.read_text()).get("options") == json.loads(json.dumps(cell.options))


def estimate_line(est: dict) -> str:
    """The estimate as the run logs it at its start."""
    parts = ", ".join(f"{d} {bc.duration(s)}" for d, s in est["per_detector"].items()) or "no fit left"
    return (f"estimated cost {bc.duration(est['total'])} ({parts}; validation data {bc.duration(est['data'])}), "
            f"scaled from {est['source']}; the I2I's wider fits at the ngf ratio")


def run_budgets(cfg: BudgetsConfig) -> dict:
    """Run every cell (resuming), then write curves.csv, verdict.json, the figure and the block; returns the summary."""
    import pandas as pd

    from dsdtool.cache.reader import FeatureCache
    from dsdtool.core.config import write_config
    from dsdtool.models.layers import LAYER_NAMES

    if cfg.doc is not None:  # a page without the markers fails now, not after the fits
        bc.check_doc(Path(cfg.doc))
    world = read_world(cfg.world_dir, cfg.size)
    shift = validation_shift(world["severities"], cfg.val_family, cfg.val_level)
    n = cfg.val_images or PRESETS[cfg.size]["test_frames"]
    cells = plan_cells(cfg.detectors, cfg.size, cfg.lengths, cfg.ngf)
    est = estimate(cfg, cells, n)
    log.info("budgets: %d fits x %d seed(s), %d to run; %s", len(cells), len(cfg.seeds), est["cells_left"],
             estimate_line(est))
    if cfg.report_only and not any((cfg.out / "cells").glob("*/*/seed*/cell.json")):
        raise DsdError(f"--out {cfg.out}: no done cell to report; run the fits first (drop --report-only)")
    cfg.out.mkdir(parents=True, exist_ok=True)
    write_config(cfg, cfg.out)
    with FeatureCache.open(world["train"]) as c:
        layers = tuple(x for x in LAYER_NAMES if x in c)
    val = run_stages(validation_stages(cfg, world, shift, layers, n), cfg.out, label="budgets").results["val_extract"]
    context = context_fingerprint(world, shift, val)
    ran = [] if cfg.report_only else [run_cell(cell, s, world, val, context, cfg.size, cfg.out, cfg.device)
                                      for s in cfg.seeds for cell in cells]
    records = gather(cfg.out, context, cfg.size)
    if not records:
        raise DsdError(f"--out {cfg.out}: no done cell of this validation shift and these presets to report; "
                       "run the fits first (drop --report-only)")
    df = pd.DataFrame([r for rec in records for r in rec["rows"]], columns=list(bc.CSV_COLUMNS))
    atomic_write_csv(cfg.out / "curves.csv", df, float_format="%.6g")
    presets = preset_points(tuple(dict.fromkeys(df["detector"])), cfg.size)
    verdict = bc.verdicts(df, presets, cfg.size)
    not_run = not_run_yet(records, cfg.size)
    data_s = sum(v for k, v in recorded_seconds(cfg.out).items() if k.startswith("val_"))
    summary = {"shift": shift, "val_images": n, "val_seed": world["val_seed"], "seeds": list(cfg.seeds), "estimate": est,
               "cells": len(ran), "skipped": sum(bool(r["skipped"]) for r in ran), "cells_read": len(records),
               "verdicts": verdict, "data_seconds": data_s, "not_run": not_run}
    atomic_write_text(cfg.out / "verdict.json", json.dumps(summary, indent=1, default=str) + "\n")
    figure = bc.plot_curves(cfg.out / bc.FIGURE_NAME, df, presets)
    block = bc.render_block(cfg, summary, records, figure_link=bc.FIGURE_NAME)
    atomic_write_text(cfg.out / "budgets.md", block + "\n")
    if cfg.doc is not None:
        docs_fig = Path(cfg.doc).parent / "figures" / bc.FIGURE_NAME
        docs_fig.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(docs_fig, figure.read_bytes())
        bc.write_doc_block(Path(cfg.doc), bc.render_block(cfg, summary, records, figure_link=f"figures/{bc.FIGURE_NAME}"))
        bc.write_measurements(Path(cfg.doc).with_name("measurements.md"), cfg, records, data_s)
    return summary


def not_run_yet(records: list[dict], size: str) -> list[str]:
    """The cells of the full plan (the paper's table at the default lengths and widths) that no
    record covers, as ``"ts x10"`` / ``"i2i ngf 32"``: what the curves still lack."""
    have = {(r["detector"], r["tag"]) for r in records}
    return [f"{c.detector} {bc.budget_label(*c.points[0])}" for c in plan_cells(PAPER_TABLE, size, FULL_LENGTHS, FULL_NGF)
            if (c.detector, c.tag) not in have]


def _csv(text: str, kind, flag: str) -> tuple:
    try:
        return tuple(kind(x.strip()) for x in text.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"{flag}: expected a comma list of numbers, got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dsdtool.benchmark.budgets", description=__doc__.split("\n\n")[0])
    p.add_argument("--world-dir", type=Path, default=Path("repro_out/world"),
                   help="a finished world (make reproduction's repro_out/world, or a demo's --out at size tiny/small)")
    p.add_argument("--size", default="bench", help="the size the world was made at (its presets are the x1 budgets)")
    p.add_argument("--out", type=Path, default=Path("budgets_out"), help="folder of the cells, curves and figure")
    p.add_argument("--seeds", default="0", help="comma list of detector seeds")
    p.add_argument("--detectors", default=",".join(PAPER_TABLE), help="comma list (default: the paper's table)")
    p.add_argument("--lengths", default="1,3,10", help="multipliers of each preset's training length")
    p.add_argument("--ngf", default="8,16,32", help="I2I generator widths, each at length x1 ('' for none)")
    p.add_argument("--val-images", type=int, default=None, help="validation frames (default: the size's test frames)")
    p.add_argument("--val-family", default=None, help="the OOD-val corruption (default: gaussian_noise, or the "
                                                      "first of motion_blur, zoom_blur, ... the tables do not use)")
    p.add_argument("--val-level", type=int, default=None, help="its level 1..5 (default: the calibration's +50 %% one)")
    p.add_argument("--doc", type=Path, default=Path("docs/reproduction.md"), help="page whose budgets markers get the block")
    p.add_argument("--no-doc", action="store_true", help="write the block to OUT/budgets.md only")
    p.add_argument("--estimate-only", action="store_true", help="log the cost estimate and stop")
    p.add_argument("--report-only", action="store_true",
                   help="fit nothing: write the curves, verdict, figure and block of the cells done so far "
                        "(while a part run goes on, or after one)")
    p.add_argument("--device", default="cpu")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = BudgetsConfig(
            world_dir=a.world_dir, out=a.out, size=a.size, seeds=_csv(a.seeds, int, "--seeds"),
            detectors=tuple(d.strip() for d in a.detectors.split(",") if d.strip()),
            lengths=_csv(a.lengths, float, "--lengths"), ngf=_csv(a.ngf, int, "--ngf"), val_images=a.val_images,
            val_family=a.val_family, val_level=a.val_level, doc=None if a.no_doc else a.doc, device=a.device,
            report_only=a.report_only)
        if a.estimate_only:
            cells = plan_cells(cfg.detectors, cfg.size, cfg.lengths, cfg.ngf)
            est = estimate(cfg, cells, cfg.val_images or PRESETS[cfg.size]["test_frames"])
            log.info("budgets: %d fits x %d seed(s), %d to run; %s", len(cells), len(cfg.seeds), est["cells_left"],
                     estimate_line(est))
            return 0
        summary = run_budgets(cfg)
    except (DsdError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    for v in summary["verdicts"]:
        log.info("%s", v["sentence"])
    log.info("wrote %s (%d cells, %d done before)", cfg.out / "curves.csv", summary["cells"], summary["skipped"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
