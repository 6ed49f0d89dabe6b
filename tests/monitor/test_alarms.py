"""The alarm rules, the threshold rule and the stream / safety figures on hand-made sequences."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dsdtool.core.errors import ConfigError
from dsdtool.monitor import safety
from dsdtool.monitor.alarms import Cusum, KOfN, make_alarm, parse_alarm, replay
from dsdtool.monitor.model import operating_point


def test_k_of_n_raises_on_the_kth_frame_above_and_clears_by_the_same_rule():
    spec = parse_alarm("k-of-n:3/5")
    s = [0, 0, 1, 1, 0, 1, 1, 1, 0, 0, 0, 1, 0, 0, 0]  # threshold 0.5
    got = replay(spec, s, threshold=0.5)
    # window of the last 5: above-counts 0 0 1 2 2 3 3 4 3 3 2 2 1 1 1
    assert got == [False, False, False, False, False, True, True, True, True, True, False, False, False, False, False]


def test_k_of_n_counts_only_the_frames_seen_so_far_and_skips_unscored_frames():
    rule = KOfN(parse_alarm("k-of-n:2/3"), threshold=0.0)
    assert [rule.update(x) for x in (1.0, None, 1.0)] == [False, False, True]  # None: no frame, state kept
    assert rule.statistic == 2.0
    assert replay(parse_alarm("k-of-n:1/1"), [0.2, 0.7, 0.5], threshold=0.5) == [False, True, False]  # score == thr is ID


def test_cusum_follows_its_recursion_by_hand():
    spec = parse_alarm("cusum:2,0.5")
    rule = Cusum(spec, mean=1.0, std=2.0)
    scores = [1.0, 5.0, 5.0, 1.0, -3.0, -3.0, 7.0]
    z = [(x - 1.0) / 2.0 for x in scores]  # 0 2 2 0 -2 -2 3
    s, want_s, want_on = 0.0, [], []
    for zt in z:
        s = max(0.0, s + zt - 0.5)
        want_s.append(s)
        want_on.append(s > 2.0)
    got_on, got_s = [], []
    for x in scores:
        got_on.append(rule.update(x))
        got_s.append(rule.statistic)
    assert got_s == pytest.approx(want_s)  # 0 1.5 3 2.5 0 0 2.5
    assert got_on == want_on == [False, False, True, True, False, False, True]


def test_a_capped_cusum_raises_as_the_plain_one_and_clears_sooner():
    scores = [0.0] * 3 + [20.0] * 5 + [0.0] * 40
    plain = replay(parse_alarm("cusum:5,0.5"), scores, threshold=1.0, mean=0.0, std=1.0)
    capped = replay(parse_alarm("cusum:5,0.5,10"), scores, threshold=1.0, mean=0.0, std=1.0)
    assert plain.index(True) == capped.index(True) == 3
    # plain: S reaches 5 * 19.5 = 97.5 and falls 0.5 a frame; capped at 10, S is back at H = 5
    # (10 - 5) / 0.5 = 10 frames after the last shifted frame (7): off from frame 17
    assert capped[8:17] == [True] * 9 and not any(capped[17:])
    assert all(plain[8:48])
    assert parse_alarm("cusum:5,0.5,10").text() == "cusum:5,0.5,10"


def test_bad_alarm_specs_name_the_option():
    for text in ("k-of-n:4/3", "k-of-n:0/5", "k-of-n:3", "cusum:", "cusum:-1", "cusum:5,-1", "ewma:3", "cusum:x", "cusum:5,0.5,4", "cusum:5,0.5,9,1"):
        with pytest.raises(ConfigError, match="--alarm"):
            parse_alarm(text)
    assert parse_alarm(None).text() == "k-of-n:3/5"
    assert parse_alarm("cusum:5").text() == "cusum:5,0.5"
    with pytest.raises(ConfigError, match="--val-cache"):
        make_alarm(parse_alarm("cusum:5"), threshold=1.0, mean=None, std=None)
    with pytest.raises(ConfigError, match="standard deviation"):
        make_alarm(parse_alarm("cusum:5"), threshold=1.0, mean=1.0, std=0.0)


def _val(folder, scores, detector="i2i", variant="X3-mean"):
    folder.mkdir(parents=True, exist_ok=True)
    pd.DataFrame({"dataset": "kitti", "split": "val", "key": [f"k{i}" for i in range(len(scores))],
                  "detector": detector, "variant": variant, "score": scores}).to_csv(folder / "val_scores.csv", index=False)
    return folder


def test_the_threshold_is_the_id_validation_score_at_the_tpr(tmp_path):
    scores = np.arange(1, 101, dtype=float)  # 1..100: 95 % of them are <= 95
    folder = _val(tmp_path / "m", scores)
    op = operating_point(folder, "i2i", "X3-mean", threshold=None, threshold_from=None, tpr=95.0)
    assert op.threshold == 95.0 and op.achieved_tpr == pytest.approx(0.95) and op.origin.endswith("val_scores.csv")
    assert op.val_mean == pytest.approx(50.5) and op.val_std == pytest.approx(np.std(scores, ddof=1))
    assert operating_point(folder, "i2i", "X3-mean", threshold=None, threshold_from="val", tpr=90.0).threshold == 90.0
    fixed = operating_point(folder, "i2i", "X3-mean", threshold=3.5, threshold_from=None, tpr=95.0)
    assert fixed.threshold == 3.5 and fixed.origin == "value" and fixed.val_mean == pytest.approx(50.5)
    other = _val(tmp_path / "other", scores * 2)
    assert operating_point(folder, "i2i", "X3-mean", threshold=None, threshold_from=str(other / "val_scores.csv"),
                           tpr=95.0).threshold == 190.0


def test_a_model_without_validation_scores_needs_a_threshold(tmp_path):
    (tmp_path / "bare").mkdir()
    with pytest.raises(ConfigError, match="--threshold VALUE.*--val-cache"):
        operating_point(tmp_path / "bare", "i2i", "X3-mean", threshold=None, threshold_from=None, tpr=95.0)
    assert operating_point(tmp_path / "bare", "i2i", "X3-mean", threshold=2.0, threshold_from=None, tpr=95.0).val_mean is None
    folder = _val(tmp_path / "m", [1.0, 2.0])
    with pytest.raises(ConfigError, match="--variant X9-mean"):
        operating_point(folder, "i2i", "X9-mean", threshold=None, threshold_from=None, tpr=95.0)
    with pytest.raises(ConfigError, match="--tpr"):
        operating_point(folder, "i2i", "X3-mean", threshold=None, threshold_from=None, tpr=0.0)


def test_stream_figures_by_hand():
    #        0  1  2  3  4  5  6  7  8  9 10 11
    alarm = [0, 1, 0, 0, 0, 0, 1, 1, 1, 1, 0, 0]
    above = [0, 1, 0, 1, 0, 1, 1, 1, 1, 0, 0, 0]
    fig = safety.stream_figures(np.array(above), np.array(alarm), safety.parse_onsets("4:8"), tpr=0.95)
    sh = fig["shifts"][0]
    assert sh["detection_delay"] == 2 and sh["detected"] and sh["frames_in_alarm"] == 0.5
    assert sh["clearing_delay"] == 2  # frames 8, 9 still on; off at 10
    assert fig["id_frames"] == 8 and fig["false_alarms"] == 1  # raised at frame 1 (ID); frame 6 is in the shift
    assert fig["false_alarms_per_1000_id_frames"] == 125.0
    assert fig["id_fraction_above"] == 3 / 8  # frames 1, 3 and 8 and fig["id_fraction_above_promised"] == 0.05
    missed = safety.stream_figures(np.zeros(6, bool), np.zeros(6, bool), safety.parse_onsets("2"), tpr=None)
    assert missed["shifts"][0]["detection_delay"] is None and missed["id_frames"] == 2


def test_safety_gain_residual_hazard_and_availability_cost_by_hand():
    hazardous = np.array([1, 1, 1, 0, 0, 0, 0, 0, 1, 0], bool)
    stopped = np.array([1, 1, 0, 1, 0, 0, 0, 0, 0, 0], bool)
    f = safety.safety_figures(hazardous, stopped)
    assert (f["stopped_hazardous"], f["accepted_hazardous"], f["stopped_safe"]) == (2, 2, 1)
    assert f["safety_gain"] == 0.2 and f["residual_hazard"] == 0.2 and f["availability_cost"] == 0.1
    assert f["hazards_stopped"] == 0.5
    h = safety.parse_hazard("a1<0.8")
    assert h({"a1": 0.7}) and not h({"a1": 0.9}) and safety.parse_hazard(None).text() == "abs_rel>0.25"


def test_bad_onsets_and_hazards_name_the_option():
    for text in ("x", "5:3", "1:4,3:6", "-1"):
        with pytest.raises(ConfigError, match="--onsets"):
            safety.parse_onsets(text)
    for text in ("abs_rel", "depth>1", "abs_rel>>1", "abs_rel>x"):
        with pytest.raises(ConfigError, match="--hazard"):
            safety.parse_hazard(text)
