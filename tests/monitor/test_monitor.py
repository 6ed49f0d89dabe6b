"""`dsdtool monitor` through the CLI: the stream's alarm, the outputs, the PyTorch path's scores
against `dsdtool score` of the same frames, resume, and every bad input (exit 2, one line)."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from dsdtool.cli import app

runner = CliRunner()


def base_args(w: dict, out: Path, *extra: str) -> list[str]:
    return ["--quiet", "monitor", "--source", str(w["stream"]), "--mde", str(w["mde"]), "--detector", "i2i",
            "--model", str(w["model"]), "--layer", "X3", "--out", str(out), *extra]


def rows(out: Path, name: str = "frames.csv") -> list[dict]:
    with open(out / name, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def straight(monitor_world, tmp_path_factory) -> Path:
    """One straight run over the whole stream, with the known shift and the overlay."""
    out = tmp_path_factory.mktemp("mon") / "run"
    w = monitor_world
    r = runner.invoke(app, base_args(w, out, "--onsets", f"{w['onset']}:{w['end']}", "--overlay"))
    assert r.exit_code == 0, r.output
    assert "alarm after" in r.output and "false alarms" in r.output
    return out


def test_the_alarm_rises_within_a_few_frames_of_the_shift_and_clears_after_it(straight, monitor_world):
    w = monitor_world
    s = json.loads((straight / "summary.json").read_text())
    sh = s["stream"]["shifts"][0]
    assert sh["detected"] and sh["detection_delay"] <= 4  # k-of-n 3/5: at best 2 frames after the onset
    assert sh["clearing_delay"] is not None and sh["clearing_delay"] <= 5
    assert s["frames"] == w["frames"] and s["errors"] == 0 and s["threshold_origin"].endswith("val_scores.csv")
    assert s["operating_point"]["tpr"] == 0.95 and s["variant"] == "X3-mean" and s["alarm"] == "k-of-n:3/5"
    assert s["stream"]["false_alarms"] == 0  # clear frames of the ID scenes: near the 5 % the threshold promises
    assert s["stream"]["id_fraction_above"] <= 0.25
    assert set(s["latency_ms"]) == {"p50", "p95", "p99", "mean"} and s["device"] == "cpu"
    ev = rows(straight, "events.csv")
    assert [e["event"] for e in ev] == ["on", "off"]
    assert w["onset"] <= int(ev[0]["frame"]) <= w["onset"] + 4 and int(ev[1]["frame"]) >= w["end"]
    assert len(list((straight / "overlay").glob("*.png"))) == w["frames"]
    strip = np.asarray(Image.open(straight / "overlay" / "000000.png"))
    assert strip.shape[1] == 3 * 64 and strip.shape[2] == 3


def test_frames_csv_has_every_frame_in_order_with_the_scores_of_dsdtool_score(straight, monitor_world, tmp_path):
    """Each frame scores what `dsdtool score` gives it in a cache of the same frames."""
    from dsdtool.cache.extract import ExtractConfig, extract
    from dsdtool.data.base import DatasetRef

    r = rows(straight)
    assert [int(x["frame"]) for x in r] == list(range(monitor_world["frames"]))
    assert list(r[0])[:8] == ["frame", "source", "score", "above", "alarm", "latency_ms", "mde_ms", "detector_ms"]
    cache = extract(ExtractConfig(data=DatasetRef("folder", monitor_world["stream"]), mde=monitor_world["mde"],
                                  out=tmp_path / "cache", layers=("X3",)), quiet=True)
    out = tmp_path / "scores.csv"
    res = runner.invoke(app, ["--quiet", "score", "i2i", "--cache", str(cache), "--model",
                              str(monitor_world["model"] / "X3"), "--out", str(out)])
    assert res.exit_code == 0, res.output
    import pandas as pd

    df = pd.read_csv(out)
    offline = df[df["variant"] == "X3-mean"]["score"].to_numpy()
    online = np.array([float(x["score"]) for x in r])
    # extract runs the network on batches of 8 frames, the monitor on one: the kernels round
    # differently for another batch size, and a float16 tap then flips by one unit in the last place
    np.testing.assert_allclose(online, offline, rtol=1e-4)
    thr = json.loads((straight / "summary.json").read_text())["threshold"]
    assert [x["above"] == "1" for x in r] == list(online > thr)


def test_a_rerun_continues_and_a_cut_last_line_is_dropped(straight, monitor_world, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(straight, out)
    full = (out / "frames.csv").read_text().splitlines(keepends=True)
    (out / "frames.csv").write_text("".join(full[:11]) + full[11][:9])  # 10 rows, then a row cut by a kill
    cfg = json.loads((out / "config.json").read_text())
    cfg["out"] = str(out)  # the copied folder's own path: what the rerun asks
    (out / "config.json").write_text(json.dumps(cfg))
    w = monitor_world
    r = runner.invoke(app, base_args(w, out, "--onsets", f"{w['onset']}:{w['end']}", "--overlay"))
    assert r.exit_code == 0, r.output
    assert (out / "frames.csv").read_text() .splitlines()[1:] != []
    a, b = rows(straight), rows(out)
    assert [x["frame"] for x in b] == [x["frame"] for x in a]
    assert [(x["score"], x["above"], x["alarm"], x["statistic"]) for x in b] == \
        [(x["score"], x["above"], x["alarm"], x["statistic"]) for x in a]  # the alarm state replayed
    other = runner.invoke(app, base_args(w, out, "--alarm", "cusum:4"))
    assert other.exit_code == 2 and "--alarm" in other.output and "--overwrite" in other.output


def test_cusum_and_a_fixed_threshold(monitor_world, tmp_path):
    w = monitor_world
    r = runner.invoke(app, base_args(w, tmp_path / "c", "--alarm", "cusum:5,0.5", "--onsets", f"{w['onset']}:{w['end']}"))
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "c" / "summary.json").read_text())
    assert s["alarm"] == "cusum:5,0.5" and s["stream"]["shifts"][0]["detected"]
    stat = [float(x["statistic"]) for x in rows(tmp_path / "c")]
    assert all(v >= 0 for v in stat) and max(stat) > 5
    r = runner.invoke(app, base_args(w, tmp_path / "f", "--threshold", "1e9", "--limit", "5"))
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "f" / "summary.json").read_text())
    assert s["frames"] == 5 and s["threshold"] == 1e9 and s["threshold_origin"] == "value" and s["alarms_raised"] == 0


def test_safety_figures_with_ground_truth(monitor_world, tmp_path):
    w = monitor_world
    gt = tmp_path / "gt"
    gt.mkdir()
    for i in range(w["frames"]):  # a flat 10 m world: every prediction of this random MDE is far off
        np.save(gt / f"{i:04d}.npy", np.full((64, 64), 10.0, np.float32))
    r = runner.invoke(app, base_args(w, tmp_path / "g", "--gt", str(gt), "--hazard", "abs_rel>0.0", "--limit", "6"))
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "g" / "summary.json").read_text())["safety"]
    assert s["frames_with_gt"] == 6 and s["hazardous"] == 6
    assert s["residual_hazard"] + s["safety_gain"] == pytest.approx(1.0) and s["availability_cost"] == 0.0
    assert all(x["abs_rel"] for x in rows(tmp_path / "g"))


def _frames(tmp_path: Path, name: str, images: list[np.ndarray]) -> Path:
    folder = tmp_path / name
    folder.mkdir()
    for i, im in enumerate(images):
        Image.fromarray(im).save(folder / f"{i:03d}.png")
    return folder


def one_line_exit_2(result, *needles: str) -> None:
    assert result.exit_code == 2, result.output
    lines = [x for x in result.output.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), result.output
    for n in needles:
        assert n in lines[0], lines[0]


def test_bad_sources_and_frames(monitor_world, tmp_path):
    w = monitor_world

    def run(source, *extra):
        a = base_args(w, tmp_path / f"o{len(list(tmp_path.iterdir()))}", *extra)
        a[a.index("--source") + 1] = str(source)
        return runner.invoke(app, a)

    one_line_exit_2(run(tmp_path / "nowhere"), "--source", "no such")
    (tmp_path / "empty").mkdir()
    one_line_exit_2(run(tmp_path / "empty"), "holds no images")
    (tmp_path / "clip.mp4").write_bytes(b"not a video at all")
    one_line_exit_2(run(tmp_path / "clip.mp4"), "OpenCV cannot open")
    one_line_exit_2(run(str(tmp_path / "*.nothing")), "glob matches no images")
    rgb = np.asarray(Image.open(w["stream"] / "0000.png"))
    grey = _frames(tmp_path, "grey", [rgb, rgb[..., 0]])
    one_line_exit_2(run(grey), "001.png", "single-channel", "RGB")
    wide = np.concatenate([rgb, rgb], axis=1)
    sizes = _frames(tmp_path, "sizes", [rgb, wide, rgb])
    one_line_exit_2(run(sizes, "--strict"), "001.png", "--strict")
    ok = run(sizes)
    assert ok.exit_code == 0, ok.output
    broken = _frames(tmp_path, "broken", [rgb, rgb, rgb])
    (broken / "001.png").write_bytes(b"\x89PNG\r\n\x1a\n damaged")
    r = run(broken)
    assert r.exit_code == 0, r.output
    out = tmp_path / f"o{len(list(tmp_path.iterdir())) - 1}"
    got = rows(out)
    assert [x["frame"] for x in got] == ["0", "1", "2"] and got[1]["score"] == "" and "cannot decode" in got[1]["error"]
    assert got[0]["score"] and got[2]["score"] and json.loads((out / "summary.json").read_text())["errors"] == 1


def test_bad_models_and_options(monitor_world, tmp_path):
    from dsdtool.models.monodepth2 import Monodepth2, save_monodepth2

    w = monitor_world
    import torch

    torch.manual_seed(5)
    other = save_monodepth2(Monodepth2(18), tmp_path / "other_mde", height=64, width=64, use_stereo=False)
    a = base_args(w, tmp_path / "a")
    a[a.index("--mde") + 1] = str(other)
    one_line_exit_2(runner.invoke(app, a), "--mde", "weights")
    bare = tmp_path / "bare"
    shutil.copytree(w["model"] / "X3", bare)
    (bare / "val_scores.csv").unlink()
    a = base_args(w, tmp_path / "b")
    a[a.index("--model") + 1] = str(bare)
    one_line_exit_2(runner.invoke(app, a), "--threshold VALUE")
    one_line_exit_2(runner.invoke(app, [*a, "--alarm", "cusum:5", "--threshold", "1.0"]), "CUSUM")
    a = base_args(w, tmp_path / "c")
    a.remove("--layer")
    a.remove("X3")
    a[a.index("--model") + 1] = str(w["root"])  # i2i/ is one level down: not a model folder
    assert runner.invoke(app, a).exit_code == 2
    for extra, needle in ((["--alarm", "k-of-n:9/3"], "--alarm"), (["--onsets", "5:2"], "--onsets"),
                          (["--hazard", "abs_rel"], "--hazard"), (["--variant", "X9-mean"], "--variant"),
                          (["--layer", "X1"], "--layer"), (["--detector", "vae"], "vae")):
        args = base_args(w, tmp_path / f"d{len(needle)}", *extra)
        if extra[0] == "--layer":
            args = [x for x in args]
            i = args.index("--layer")
            args[i + 1] = "X1"
            args = args[:len(args) - 2]
        if extra[0] == "--detector":
            args[args.index("--detector") + 1] = "vae"
            args = args[:len(args) - 2]
        one_line_exit_2(runner.invoke(app, args), needle)


def test_a_video_file_is_a_source(monitor_world, tmp_path):
    import cv2

    w = monitor_world
    clip = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 64))
    frames = sorted(w["stream"].iterdir())[:6]
    for p in frames:
        vw.write(cv2.imread(str(p)))
    vw.release()
    a = base_args(w, tmp_path / "v")
    a[a.index("--source") + 1] = str(clip)
    r = runner.invoke(app, a)
    assert r.exit_code == 0, r.output
    got = rows(tmp_path / "v")
    assert [x["source"] for x in got] == [f"clip.avi#{i}" for i in range(6)] and all(x["score"] for x in got)
    a[a.index("--source") + 1] = "7"  # a camera index this machine does not have
    a[a.index("--out") + 1] = str(tmp_path / "cam")
    one_line_exit_2(runner.invoke(app, a), "camera 7")
