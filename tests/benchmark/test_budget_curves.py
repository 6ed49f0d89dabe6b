"""The budget curves' verdict rule, plan, validation shift and cost model on hand-made inputs (no fits)."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from dsdtool.benchmark.budget_curves import (
    curve_verdict,
    curves_table,
    estimate_seconds,
    shown,
    verdict_sentence,
    verdicts,
)
from dsdtool.benchmark.budgets import curve_base, plan_cells, preset_points, validation_shift
from dsdtool.benchmark.presets import detector_preset
from dsdtool.core.errors import ConfigError


def test_verdict_picks_the_smallest_budget_inside_the_plateaus_interval():
    v = curve_verdict([1, 3, 10], [0.70, 0.88, 0.90], [0.60, 0.80, 0.86], [0.80, 0.95, 0.94], preset=1)
    assert (v.plateau, v.lo, v.hi, v.largest) == (0.90, 0.86, 0.94, 10.0)
    assert v.justified == 3.0 and v.status == "below"
    assert not v.rising and not v.falls


def test_verdict_flat_curve_justifies_the_preset():
    v = curve_verdict([1, 3, 10], [0.90, 0.91, 0.90], [0.8, 0.8, 0.85], [0.95, 0.95, 0.95], preset=1)
    assert v.justified == 1.0 and v.status == "at"


def test_verdict_interval_is_closed_and_input_order_free():
    # x3 sits exactly on the lower bound: inside; the points come unsorted
    v = curve_verdict([10, 1, 3], [0.90, 0.50, 0.86], [0.86, 0.4, 0.8], [0.94, 0.6, 0.9], preset=1)
    assert v.justified == 3.0 and v.largest == 10.0


def test_verdict_still_rising_and_falling_curves_are_flagged():
    rising = curve_verdict([1, 3, 10], [0.6, 0.7, 0.9], [0.5, 0.6, 0.85], [0.7, 0.8, 0.95], preset=1)
    assert rising.justified == 10.0 and rising.rising and not rising.falls
    falling = curve_verdict([1, 3, 10], [0.99, 0.80, 0.80], [0.97, 0.75, 0.75], [1.0, 0.85, 0.85], preset=1)
    assert falling.falls and not falling.rising and falling.justified == 3.0


def test_verdict_preset_above_and_off_the_curve():
    assert curve_verdict([8, 16, 32], [0.9, 0.9, 0.9], [0.8] * 3, [1.0] * 3, preset=32).status == "above"
    assert curve_verdict([8, 16, 32], [0.9, 0.9, 0.9], [0.8] * 3, [1.0] * 3, preset=4).status == "off"


@pytest.mark.parametrize("values, aurocs", [([], []), ([1, 1], [0.5, 0.6]), ([1, 3], [0.5, float("nan")])])
def test_verdict_refuses_bad_curves(values, aurocs):
    with pytest.raises(ValueError):
        curve_verdict(values, aurocs, [0.0] * len(values), [1.0] * len(values), preset=1)


def test_shown_variants_are_the_tables_rows():
    assert shown("i2i", "X3-mean") and not shown("i2i", "X3-p95")
    assert shown("lr", "regret") and not shown("lr", "nll")
    assert shown("ssd", "contrastive") and not shown("ssd", "pooled")
    assert shown("ts", "sigma-mean") and shown("vae", "l2")


def test_plan_scales_the_length_fields_and_widens_the_i2i_at_x1():
    cells = {(c.detector, c.tag): c for c in plan_cells(("i2i", "ts", "vae"), "bench", (1.0, 3.0), (8, 16))}
    assert set(cells) == {("i2i", "length1"), ("i2i", "length3"), ("i2i", "ngf16"), ("ts", "length1"),
                          ("ts", "length3"), ("vae", "length1"), ("vae", "length3")}
    # bench i2i: 3 epochs, 1 decaying; ts: 2 epochs, LR step at 2; vae: 8 epochs
    assert (cells["i2i", "length3"].options["epochs"], cells["i2i", "length3"].options["decay_epochs"]) == (9, 3)
    assert cells["i2i", "length1"].points == (("length", 1.0), ("ngf", 8.0))
    assert cells["i2i", "ngf16"].options["ngf"] == 16 and cells["i2i", "ngf16"].options["epochs"] == 3
    assert cells["i2i", "ngf16"].width == 2.0
    assert (cells["ts", "length3"].options["epochs"], cells["ts", "length3"].options["step_epochs"]) == (6, 6)
    assert cells["vae", "length3"].options["epochs"] == 24
    # the bench I2I moved to ngf 32 along its curve: the curves keep their base (ngf 8), the
    # preset lies on the ngf curve and not on the length curve at ngf 8
    assert curve_base("i2i", "bench") == {**detector_preset("i2i", "bench"), "ngf": 8}
    assert preset_points(("i2i", "vae"), "bench") == {("i2i", "length"): None, ("vae", "length"): 1.0, ("i2i", "ngf"): 32.0}
    assert cells["i2i", "length1"].options == curve_base("i2i", "bench")


def test_a_curve_that_misses_the_preset_says_so():
    v = curve_verdict([1, 3], [0.6, 0.7], [0.55, 0.65], [0.65, 0.75], preset=None)
    assert v.status == "off" and v.justified == 3.0
    assert "the bench preset is not on this curve" in verdict_sentence("i2i", "X0-mean", "length", v)
    df = pd.DataFrame({"detector": "i2i", "variant": "X0-mean", "knob": "length", "value": [1.0, 3.0], "seed": 0,
                       "auroc": [0.6, 0.7], "lo": [0.55, 0.65], "hi": [0.65, 0.75], "fit_s": 1.0, "score_s": 0.1, "steps": [10, 30]})
    rec = verdicts(df, {("i2i", "length"): None})[0]
    assert rec["preset"] is None and "not on it" in curves_table([rec])
    json.dumps(rec, allow_nan=False)  # verdict.json stays strict JSON


def _severities(picked):
    fams = {f: {"kind": "corrupt", "levels": [1, 2, 3, 4, 5], "rise": [0.1, 0.3, 0.5, 0.9, 1.4], "chosen": [2, 3, 4]}
            for f in ("contrast", "defocus_blur", "gaussian_noise", "motion_blur")}
    return {"families": fams, "corrupt_picked": list(picked), "seed": 1000}


def test_validation_shift_avoids_the_tables_families_and_groups():
    s = validation_shift(_severities(["contrast", "defocus_blur"]))
    assert (s["family"], s["level"], s["calibrated_rise"]) == ("gaussian_noise", 3, 0.5)
    # with contrast and gaussian_noise in the tables, the first family of a group they leave alone
    # (sensor & movement) is taken
    assert validation_shift(_severities(["contrast", "gaussian_noise"]))["family"] == "motion_blur"
    assert validation_shift(None)["level"] == 3
    with pytest.raises(ConfigError, match="the tables show it"):
        validation_shift(_severities(["contrast", "defocus_blur"]), family="contrast")
    with pytest.raises(ConfigError, match="not a `datasets corrupt` family"):
        validation_shift(None, family="fog_typo")


def test_estimate_scales_fits_by_length_and_the_width():
    cells = [{"detector": "i2i", "length": 1.0, "width": 1.0}, {"detector": "i2i", "length": 3.0, "width": 1.0},
             {"detector": "i2i", "length": 1.0, "width": 2.0}, {"detector": "vae", "length": 10.0, "width": 1.0}]
    est = estimate_seconds(cells, val_images=10, seeds=2, fit_x1={"i2i": 100.0, "vae": 5.0},
                           score_per_image={"i2i": 0.5, "vae": 0.0}, data_done=True)
    # i2i: fits 100 + 300 + 200, scoring 20 images x 0.5 s at widths 1, 1, 2 -> 10 + 10 + 20; x 2 seeds
    assert est["per_detector"] == {"i2i": 2 * 640.0, "vae": 2 * 50.0}
    assert est["data"] == 0.0 and est["total"] == 1380.0


def test_a_preset_moved_along_its_length_curve_lies_at_its_multiplier(monkeypatch):
    from dsdtool.benchmark import budgets, presets

    base = presets.DETECTOR_PRESETS["ts"]["bench"]
    monkeypatch.setitem(presets.DETECTOR_PRESETS["ts"], "bench", {**base, "epochs": 3 * base["epochs"],
                                                                  "step_epochs": 3 * base["step_epochs"]})
    monkeypatch.setitem(budgets.CURVE_BASES, "bench", {**budgets.CURVE_BASES["bench"],
                                                       "ts": {"epochs": base["epochs"], "step_epochs": base["step_epochs"]}})
    assert curve_base("ts", "bench") == base
    assert preset_points(("ts",), "bench") == {("ts", "length"): 3.0}
    monkeypatch.setitem(presets.DETECTOR_PRESETS["ts"], "bench", {**base, "epochs": 3 * base["epochs"]})
    assert preset_points(("ts",), "bench") == {("ts", "length"): None}  # the LR step left behind: off the curve
