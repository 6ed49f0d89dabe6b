"""`dsdtool demo`: the whole evaluation end to end on the tiny preset, its resume, its refusals, its
stage list and presets (the demo run itself: tests/benchmark/conftest.py; the stage runner:
test_stages.py; the reproduction page from finished runs: test_reproduction.py)."""

from __future__ import annotations

import dataclasses
import json
import re

import pandas as pd
import pytest
from typer.testing import CliRunner

from dsdtool.benchmark.demo import CONDITIONS, PRESETS, DemoConfig
from dsdtool.benchmark.presets import DETECTOR_PRESETS
from dsdtool.cli import app
from dsdtool.core.errors import ConfigError
from dsdtool.data.base import DatasetRef
from dsdtool.detectors.base import Detector
from dsdtool.detectors.registry import DETECTORS

runner = CliRunner()


@pytest.mark.slow  # a demo run: seconds to minutes
def test_demo_writes_every_output(demo_run):
    out, first, _, _ = demo_run
    for rel in ("config.json", "summary.json", "scores.csv", "mde/encoder.pth", "mde/depth.pth",
                "tables/tables.md", "tables/depth.csv", "models/i2i/X3/weights.pt"):
        assert (out / rel).is_file(), rel
    pngs = list((out / "plots").rglob("*.png"))
    assert pngs and all(p.stat().st_size > 1000 for p in pngs)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["size"] == "tiny" and cfg["detectors"] == ["i2i", "vae", "lr", "ssd", "ts"]
    # split names say what they hold; every detector scored every test split
    scores = pd.read_csv(out / "scores.csv")
    want = {f"test_{c}" for c in CONDITIONS["driving"]} | {f"test_fog_b{b:g}" for b in PRESETS["tiny"]["fog_betas"]}
    assert want <= set(scores["split"])
    assert set(scores["detector"]) == {"i2i", "vae", "lr", "ssd", "ts"}
    per = scores.groupby(["detector", "variant", "split"]).size()
    assert (per == PRESETS["tiny"]["test_frames"]).loc[:, :, "test_clear"].all()


@pytest.mark.slow  # reads the session demo run
def test_demo_monitors_a_clear_fog_clear_stream(demo_run):
    """The monitor stage: the stream, its rows and figures, the alarm rules replayed on it."""
    out, first, _, _ = demo_run
    mon = json.loads((out / "summary.json").read_text())["monitor"]
    k = PRESETS["tiny"]["test_frames"] // 2
    assert (mon["onset"], mon["end"], mon["frames"]) == (k, 2 * k, 3 * k)
    assert len(list((out / "monitor" / "stream").glob("*.png"))) == 3 * k
    s = json.loads((out / "monitor" / "summary.json").read_text())
    assert s["threshold_origin"].endswith("models/i2i/X3/val_scores.csv") and s["stream"]["id_frames"] == 2 * k
    assert mon["false_alarms"] == s["stream"]["false_alarms"] and "monitor (i2i X3" in first[1]
    rules = pd.read_csv(out / "monitor" / "rules.csv")
    assert "k-of-n:3/5" in set(rules["rule"]) and (out / "monitor" / "rules.png").stat().st_size > 1000
    # the replayed default rule is what the run itself decided
    row = rules[rules["rule"] == "k-of-n:3/5"].iloc[0]
    assert row["false_alarms"] == s["stream"]["false_alarms"]


@pytest.mark.slow  # a demo run: seconds to minutes
def test_demo_evaluates_the_maps_at_pixel_level(demo_run):
    out, _, _, _ = demo_run
    pixel = pd.read_csv(out / "tables" / "pixel_level.csv")
    # the detectors of this run with maps: i2i (one per layer) and ts (sigma); every test split
    maps = pixel.groupby("detector")["variant"].agg(set).to_dict()
    assert maps == {"i2i": {f"X{i}" for i in range(5)}, "ts": {"sigma"}}
    assert {"test_clear", "test_fog", "test_domain"} <= set(pixel["split"])
    assert pixel[["AUSE_abs_rel", "AURG_abs_rel", "AUSE_rmse", "AUSE_a1"]].notna().all().all()
    assert "Pixel level: kitti:test_fog" in (out / "tables" / "tables.md").read_text()
    assert list((out / "plots").glob("sparsification__kitti-test_clear.png"))


@pytest.mark.slow  # reads the session demo run
def test_demo_writes_the_risk_tables_and_the_leaderboard(demo_run):
    """Beside Tables S1 / S2: risk-coverage per split, the OpenOOD layout and leaderboard.csv."""
    from dsdtool.report.openood import LEADERBOARD_COLUMNS

    tables = demo_run.out / "tables"
    risk = sorted(tables.glob("risk__*.csv"))
    assert [p.name.split("__")[-1] for p in risk] == [f"kitti-test_{c}.csv" for c in ("domain", "fog", "night", "rain")]
    for p in risk:
        t = pd.read_csv(p)
        assert {"AURC", "AUGRC", "spearman_abs_rel"} <= set(t.columns) and len(t) >= 5
        assert (t[["AURC", "AUGRC"]] > 0).all().all() and (t["AUGRC"] < t["AURC"]).all()
    groups = pd.read_csv(tables / "openood.csv")
    assert {"near mean", "covariate mean"} <= set(groups["dataset"]) and groups["ID_AbsRel"].notna().all()
    head = (tables / "leaderboard.csv").read_text().splitlines()[0]
    assert head.startswith("# ") and "OOD the positive class" in head
    board = pd.read_csv(tables / "leaderboard.csv", comment="#")
    assert tuple(board.columns) == LEADERBOARD_COLUMNS and len(board) >= 5
    assert board["Backbone"].eq("monodepth2-resnet18").all() and board["Far_AUROC"].isna().all()
    assert board["Near_AUROC"].between(0, 100).all() and board["Latency_ms"].gt(0).all()


@pytest.mark.slow  # a demo run: seconds to minutes
def test_demo_prints_table_s1_and_s2_analogues(demo_run):
    out, first, _, _ = demo_run
    text = first.output
    for ood in ("test_fog", "test_night", "test_rain", "test_domain"):
        assert f"OOD kitti:{ood}" in text
    assert re.search(r"\| X0( †)? \|", text) and re.search(r"\| X4( †)? \|", text)  # per-layer rows (Table S1)
    # per-method rows (Table S2); a model that missed its training criterion is marked †
    assert re.search(r"\| i2i( †)? \| X3-mean \|", text) and re.search(r"\| vae( †)? \| l2 \|", text)
    layers = pd.read_csv(out / "tables" / "ood_layers__kitti-test_clear__kitti-test_fog.csv")
    assert list(layers["variant"]) == [f"X{i}-mean" for i in range(5)]
    assert layers["AUROC"].between(0, 1).all() and layers["AUROC"].notna().all()


@pytest.mark.slow  # a demo run: seconds to minutes
def test_demo_rerun_reuses_every_stage(demo_run):
    out, _, second, scores_before = demo_run
    assert second.exit_code == 0, second.output
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["stage_seconds"]) >= {"data", "mde", "extract", "i2i", "baselines", "score", "report"}
    assert all(v == 0.0 for v in summary["stage_seconds"].values())
    assert summary["stage_seconds_when_run"]["mde"] > 0 and "stage seconds when they ran" in second.output
    assert (out / "scores.csv").read_bytes() == scores_before


@pytest.mark.slow  # a demo run: seconds to minutes
def test_demo_tiny_repeats_byte_for_byte(demo_run, tmp_path):
    """A second from-scratch run (one machine, one thread count) gives the same bytes."""
    a = demo_run[0]
    b = tmp_path / "b"
    # the figures are not compared (the session run draws them): tables only, sooner
    res = runner.invoke(app, ["--quiet", "demo", "--out", str(b), "--size", "tiny", "--workers", "1", "--no-plots"])
    assert res.exit_code == 0, res.output
    assert not (b / "plots").exists() and (a / "plots").is_dir()
    assert (a / "scores.csv").read_bytes() == (b / "scores.csv").read_bytes()
    tables = sorted(p.relative_to(a) for p in (a / "tables").rglob("*") if p.suffix in (".csv", ".md"))
    assert tables
    for rel in tables:
        ta, tb = (a / rel).read_text(), (b / rel).read_text()
        if rel.name == "leaderboard.csv":  # its Latency_ms is a timing: every other cell repeats
            ta, tb = (pd.read_csv(run / rel, comment="#").drop(columns="Latency_ms").to_csv() for run in (a, b))
        # model folders are named in the criterion footnotes: the runs differ only there
        assert ta.replace(str(a), "OUT") == tb.replace(str(b), "OUT"), rel


@pytest.mark.slow  # a demo run: seconds to minutes
def test_a_changed_preset_rescores_that_detector_only_and_a_dropped_one_goes(demo_run, tmp_path, monkeypatch):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(demo_run[0], out)
    before = pd.read_csv(out / "scores.csv")
    sigma = sorted((out / "maps").glob("*/sigma"))
    assert sigma and (out / "maps" / "test_fog" / "X3").is_dir()
    # one rerun: vae with another preset, ts no longer asked for
    monkeypatch.setitem(DETECTOR_PRESETS["vae"], "tiny", {**DETECTOR_PRESETS["vae"]["tiny"], "epochs": 2})
    r = runner.invoke(app, ["--quiet", "demo", "--out", str(out), "--size", "tiny", "--workers", "1",
                            "--detectors", "i2i,vae,lr,ssd"])
    assert r.exit_code == 0, r.output
    sec = json.loads((out / "summary.json").read_text())["stage_seconds"]
    assert sec["baseline_vae"] > 0 and sec["score_vae"] > 0 and sec["report"] > 0
    assert all(sec[s] == 0.0 for s in ("i2i", "baseline_lr", "baseline_ssd", "score_i2i", "score_lr", "score_ssd"))
    after = pd.read_csv(out / "scores.csv")
    assert set(after.detector) == {"i2i", "vae", "lr", "ssd"}
    rows = ["dataset", "split", "key", "detector", "variant"]
    kept = [b[b.detector.isin(["i2i", "lr", "ssd"])].sort_values(rows).reset_index(drop=True) for b in (before, after)]
    pd.testing.assert_frame_equal(*kept)  # the other detectors' rows are the ones scored before
    assert len(after[after.detector == "vae"]) == len(before[before.detector == "vae"])
    # the dropped detector's rows, maps and scoring marker went; its fitted model stays
    assert not (out / "stages" / "score_ts.json").exists() and (out / "models" / "ts").is_dir()
    assert not any(p.exists() for p in sigma) and (out / "maps" / "test_fog" / "X3").is_dir()
    assert "| ts" not in (out / "tables" / "tables.md").read_text()


@pytest.mark.parametrize("args, field", [
    (["--size", "huge"], "--size"),
    (["--detectors", "i2i,nope"], "--detectors"),
    (["--detectors", "i2i,i2i"], "--detectors"),
    (["--world", "moon"], "--world"),
    (["--layer", "7"], "--layer"),
])
def test_demo_bad_options_fail_before_any_work(tmp_path, args, field):
    r = runner.invoke(app, ["demo", "--out", str(tmp_path / "o"), *args])
    assert r.exit_code == 2, r.output
    assert field in r.output and "Traceback" not in r.output
    assert not (tmp_path / "o").exists()


def test_default_detectors_are_the_papers():
    assert DemoConfig().detectors == ("i2i", "vae", "lr", "ssd", "ts")
    with pytest.raises(ConfigError, match="layers"):
        DemoConfig(layers=("X9",))


def test_demo_stage_list():
    from dsdtool.benchmark.demo import demo_stages

    stages = demo_stages(DemoConfig(size="tiny", detectors=("vae", "i2i", "lr")))
    assert [s.name for s in stages] == ["data", "mde", "extract", "depth", "i2i", "baseline_vae", "baseline_lr",
                                        "score_vae", "score_i2i", "score_lr", "uncertainty", "report", "monitor"]
    by_name = {s.name: s for s in stages}
    assert by_name["monitor"].reads == ("score_i2i",)  # the monitor runs the I2I: a refit reruns it
    # each detector's scoring reads its own fit, so a changed preset rescores that detector only
    assert [by_name[f"score_{d}"].reads for d in ("vae", "i2i", "lr")] == ["baseline_vae", "i2i", "baseline_lr"]
    assert by_name["report"].reads[:3] == ("score_vae", "score_i2i", "score_lr")  # in the order asked
    assert by_name["baseline_lr"].options == {"detector": "lr", "preset": DETECTOR_PRESETS["lr"]["tiny"], "seed": 0}


@dataclasses.dataclass(frozen=True)
class ToyConfig:
    epochs: int = 10
    width: int = 64


class ToyDetector(Detector):
    """A detector registered by the test only: the demo must take its preset from the class."""

    name = "toy"
    config_cls = ToyConfig
    presets = {"tiny": {"epochs": 1, "width": 4}, "small": {"epochs": 3}}


def test_a_registered_detector_brings_its_own_preset(tmp_path, monkeypatch):
    import dsdtool.detectors.fitting as fitting
    from dsdtool.benchmark.demo import demo_stages

    monkeypatch.setitem(DETECTORS, "toy", f"{__name__}:ToyDetector")
    cfg = DemoConfig(out=tmp_path, size="tiny", detectors=("i2i", "toy"))
    stages = {s.name: s for s in demo_stages(cfg)}
    toy = stages["baseline_toy"]
    assert toy.options == {"detector": "toy", "preset": {"epochs": 1, "width": 4}, "seed": 0}
    assert toy.reads == "extract" and toy.outputs == (tmp_path / "models" / "toy",)
    assert stages["score_toy"].reads == "baseline_toy"
    # its stage fits it with those options
    fitted = []
    monkeypatch.setattr(fitting, "fit_baseline", lambda c, quiet: fitted.append(c) or {})
    toy.run({"extract": {"train": "train.h5", "val": "val.h5"}})
    assert fitted[0].name == "toy" and fitted[0].detector == ToyConfig(epochs=1, width=4)
    # a size without a preset: the config's defaults; a preset option the config lacks: an error
    paper = {s.name: s for s in demo_stages(dataclasses.replace(cfg, size="paper"))}
    assert paper["baseline_toy"].options["preset"] == {}
    monkeypatch.setattr(ToyDetector, "presets", {"tiny": {"epoch": 1}})
    with pytest.raises(ConfigError, match="demo preset for toy: unknown option"):
        demo_stages(cfg)


@pytest.mark.slow  # a demo run: seconds to minutes
def test_demo_drone_world_end_to_end(tmp_path):
    out = tmp_path / "drone"
    r = runner.invoke(app, ["--quiet", "demo", "--out", str(out), "--world", "drone", "--size", "tiny",
                            "--detectors", "i2i", "--workers", "1", "--no-plots"])
    assert r.exit_code == 0, r.output
    scores = pd.read_csv(out / "scores.csv")
    assert {"test_clear", "test_fog", "test_dusk", "test_domain"} <= set(scores["split"])
    for ood in ("test_fog", "test_dusk", "test_domain"):
        assert f"OOD midair:{ood}" in r.output
    assert (out / "data" / "drone_midair").is_dir()


@pytest.mark.parametrize("size", sorted(PRESETS))
@pytest.mark.parametrize("world", sorted(CONDITIONS))
def test_every_preset_builds_valid_configs(size, world):
    """A preset that only a GPU runs (paper) must not fail on a config error hours in."""
    from dsdtool.benchmark.demo import _detector_config
    from dsdtool.benchmark.presets import detector_preset
    from dsdtool.detectors.i2i import I2IConfig
    from dsdtool.models.train_mde import TrainMDEConfig

    p = PRESETS[size]
    height, width = p[f"{world}_hw"]
    crop = p.get("mde_crop_width")
    TrainMDEConfig(data=DatasetRef("kitti", "."), out=".", epochs=p["mde_epochs"], lr=p["mde_lr"], height=height,
                   width=width, batch_size=p["mde_batch"], crop_width=crop if crop and crop < width else None)
    dataclasses.replace(I2IConfig(), **detector_preset("i2i", size))
    for name in ("vae", "lr", "ssd", "ts", "imgdec", "post", "drop", "log"):
        _detector_config(name, detector_preset(name, size))


@pytest.mark.slow  # a demo run: seconds to minutes
def test_a_stale_fit_left_by_a_failed_run_is_refit(tmp_path):
    """A run that failed after a fit finished leaves no stage marker but a fit with its options;
    the next run (other options) refits it instead of refusing (measured: the bench seed 2)."""
    import json

    out = tmp_path / "run"
    stale = out / "models" / "vae"
    stale.mkdir(parents=True)
    (stale / "detector.json").write_text(json.dumps({"format": 1, "detector": "vae", "fit": {"fit_fingerprint": "old"}}))
    r = runner.invoke(app, ["--quiet", "demo", "--out", str(out), "--size", "tiny", "--detectors", "vae",
                            "--workers", "1", "--no-plots"])
    assert r.exit_code == 0, r.output
    meta = json.loads((stale / "detector.json").read_text())
    assert meta["fit"]["fit_fingerprint"] != "old" and (stale / "train_log.csv").is_file()
