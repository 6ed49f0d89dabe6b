"""`dsdtool demo --size bench` at toy numbers: calibration, graded splits, a world shared by two seeds.

The bench size's own numbers take half an hour per seed; here its stages run on the tiny
size's numbers (monkeypatched), so that what the bench does — calibrate the severities, render
the graded test splits at them, corrupt the clear split at the chosen levels, take each
family's middle severity into the tables, share one world between detector seeds — is tested.
"""

from __future__ import annotations

import json

import pandas as pd
import pytest

from dsdtool.benchmark import demo as demo_mod
from dsdtool.benchmark.demo import DemoConfig, run_demo
from dsdtool.benchmark.presets import DETECTOR_PRESETS
from dsdtool.benchmark.severities import (
    TARGET_RISES,
    choose_levels,
    choose_synth,
    corrupt_levels,
    mismatch,
    pick_corrupt,
    split_conditions,
)
from dsdtool.data.synth.shifts import parse_condition

DETECTORS = ("i2i", "vae")


def test_choose_synth_interpolates_the_monotone_curve_from_clear():
    grid = (0.2, 0.5, 1.0)
    # rises +0.1, +0.6 (then a dip to +0.4, made monotone), target +0.25 between 0.2 and 0.5
    chosen, reached = choose_synth(grid, [0.1, 0.6, 0.4], (0.05, 0.25, 1.0))
    assert chosen == [0.1, 0.29, 1.0]  # 0.05 on the (0, 0)-(0.2, 0.1) segment; +1.0 never reached
    assert reached == [True, True, False]


def test_choose_levels_takes_the_nearest_level_and_says_when_a_target_is_out_of_reach():
    chosen, reached = choose_levels((1, 2, 3), [0.2, 0.45, 0.7], TARGET_RISES)
    assert chosen == [1, 2, 3] and reached == [False, False, False] or reached[:2] == [True, True]
    chosen, reached = choose_levels((1, 2, 3), [0.3, 0.55, 1.2], TARGET_RISES)
    assert chosen == [1, 2, 3] and reached == [True, True, True]


def test_pick_corrupt_takes_the_nearest_families_from_different_groups():
    fams = {
        "motion_blur": {"kind": "corrupt", "mismatch": 0.1, "chosen": [1, 2, 3]},
        "defocus_blur": {"kind": "corrupt", "mismatch": 0.05, "chosen": [1, 3, 5]},  # same group as motion_blur
        "gaussian_noise": {"kind": "corrupt", "mismatch": 0.3, "chosen": [1, 2, 4]},
        "shot_noise": {"kind": "corrupt", "mismatch": 0.01, "chosen": [1, 1, 2]},  # nearer, but two levels only
        "fog": {"kind": "synth"},
    }
    assert pick_corrupt(fams, 2) == ["defocus_blur", "gaussian_noise"]
    assert mismatch(TARGET_RISES) == 0.0


@pytest.fixture(scope="module")
def bench_runs(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    tiny = dict(demo_mod.PRESETS["tiny"])
    mp.setitem(demo_mod.PRESETS, "bench", {
        **tiny, "fog_betas": (), "graded": {"calib_frames": 8, "calib_seq_frames": 8, "calib_seed_offset": 1000,
                                            "grid": (0.3, 1.0),
                                            "corrupt_families": ("contrast", "defocus_blur", "gaussian_noise")}})
    for presets in DETECTOR_PRESETS.values():
        mp.setitem(presets, "bench", presets["tiny"])
    root = tmp_path_factory.mktemp("bench")
    world = root / "world"
    runs = {}
    try:
        for seed in (0, 1):
            cfg = DemoConfig(out=root / f"seed{seed}", size="bench", detectors=DETECTORS, seed=seed, world_seed=0,
                             world_dir=world, workers=1, plots=False)
            runs[seed] = run_demo(cfg, quiet=True)
    finally:
        mp.undo()
    return root, world, runs


@pytest.mark.slow  # two bench-size demo runs at toy numbers
def test_bench_calibrates_and_renders_the_graded_splits(bench_runs):
    root, world, runs = bench_runs
    sev = json.loads((world / "calibration" / "severities.json").read_text())
    assert set(sev["families"]) >= {"fog", "rain", "night", "domain"} and len(sev["corrupt_picked"]) == 2
    for rec in sev["families"].values():
        assert len(rec["chosen"]) == 3 and len(rec["abs_rel"]) == len(rec["levels"])
    scores = pd.read_csv(root / "seed0" / "scores.csv")
    splits = set(scores["split"])
    want = {f"test_{parse_condition(c).name}" for c in split_conditions(sev)}
    assert want <= splits, want - splits
    for fam, levels in corrupt_levels(sev).items():
        assert {f"test_clear_{fam}_s{k}" for k in levels} <= splits
    # the world is shared: seed 1 reused every world stage and wrote none of its own
    assert runs[1]["stage_seconds"]["data"] == 0 and runs[1]["stage_seconds"]["extract"] == 0
    assert not (root / "seed1" / "cache").exists() and (world / "cache").is_dir()
    # the tables hold each family's middle severity: 4 synth + 2 corrupt pairs
    assert len(runs[0]["ood"]) == 6
    assert "do not rank detectors" not in runs[0]["notice"]


@pytest.mark.slow  # two bench-size demo runs at toy numbers
def test_bench_seeds_differ_in_the_detectors_only(bench_runs):
    root, _, _ = bench_runs
    a = pd.read_csv(root / "seed0" / "scores.csv")
    b = pd.read_csv(root / "seed1" / "scores.csv")
    assert list(a["key"]) == list(b["key"])  # the same images
    assert not a["score"].equals(b["score"])  # other detector seeds
