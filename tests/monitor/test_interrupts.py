"""`dsdtool monitor` stopped mid-stream: Ctrl-C (SIGINT) or SIGTERM ends with every file written; kill -9
leaves a valid frames.csv of the frames done, and a rerun finishes the stream with every
frame once and the scores and alarm states of a straight run."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests._helpers.processes import ENV, cli_cmd

pytestmark = pytest.mark.slow  # child processes stopped mid-stream: deselected by `make test-quick`

LONG = 120  # frames: the world's 34 over and over, so that the signal lands mid-stream


@pytest.fixture(scope="module")
def long_stream(monitor_world, tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("long")
    frames = sorted(monitor_world["stream"].iterdir())
    for i in range(LONG):
        (folder / f"{i:05d}.png").symlink_to(frames[i % len(frames)])
    return folder


def _args(w, source: Path, out: Path) -> list:
    return ["monitor", "--source", source, "--mde", w["mde"], "--detector", "i2i", "--model", w["model"],
            "--layer", "X3", "--out", out]


def _rows(out: Path) -> list[dict]:
    with open(out / "frames.csv", newline="") as f:
        return list(csv.DictReader(f))


def _default_signals() -> None:
    """In the child: SIGINT and SIGTERM at their defaults. A job started with `&` from a script
    (as a CI runner may start the suite) inherits SIGINT ignored, and Python then keeps it so."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _start_and_wait(args, out: Path, rows: int) -> subprocess.Popen:
    proc = subprocess.Popen(cli_cmd(*args), env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_signals)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        f = out / "frames.csv"
        if f.is_file() and f.read_text().count("\n") > rows:
            return proc
        if proc.poll() is not None:
            pytest.fail(f"monitor ended before the signal: {proc.communicate()}")
        time.sleep(0.02)
    proc.kill()
    pytest.fail("monitor wrote no frames in 120 s")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_a_stop_signal_ends_cleanly_with_everything_written(monitor_world, long_stream, tmp_path, sig):
    out = tmp_path / "run"
    proc = _start_and_wait(_args(monitor_world, long_stream, out), out, 5)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, err  # 130 for Ctrl-C, 143 for SIGTERM
    assert f"stopped by {sig.name}" in err and "interrupted" in err and "Traceback" not in err
    rows = _rows(out)
    assert 5 <= len(rows) < LONG and [int(r["frame"]) for r in rows] == list(range(len(rows)))
    assert all(r["score"] for r in rows)  # the frame in progress was finished, not cut
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True and s["stopped_by"] == sig.name and s["frames"] == len(rows)
    assert (out / "events.csv").is_file()


def test_stop_signals_first_asks_second_stops_and_an_ignored_signal_stays_ignored():
    from dsdtool.monitor.run import Interrupted, StopSignals

    before = {s: signal.signal(s, signal.SIG_DFL) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with StopSignals() as stop:
            signal.raise_signal(signal.SIGTERM)
            assert stop.requested == signal.SIGTERM
            with pytest.raises(Interrupted) as exc:
                signal.raise_signal(signal.SIGINT)
            assert exc.value.signum == signal.SIGINT
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handlers restored
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        with StopSignals() as stop:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            signal.raise_signal(signal.SIGINT)
            assert stop.requested is None
    finally:
        for s, h in before.items():
            signal.signal(s, h)


def test_kill_9_leaves_a_valid_frames_csv_and_a_rerun_finishes_the_stream(monitor_world, long_stream, tmp_path):
    w = monitor_world
    out = tmp_path / "run"
    proc = _start_and_wait(_args(w, long_stream, out), out, 5)
    proc.kill()
    proc.wait(timeout=30)
    text = (out / "frames.csv").read_text()
    whole = text[:text.rfind("\n") + 1].splitlines()
    assert len(whole) - 1 >= 5 and all(line.count(",") == whole[0].count(",") for line in whole)
    done = len(whole) - 1
    again = subprocess.run(cli_cmd(*_args(w, long_stream, out)), env=ENV, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    rows = _rows(out)
    assert [int(r["frame"]) for r in rows] == list(range(LONG)) and done < LONG
    # the stream repeats every 34 frames: a frame scores and alarms as its repeat does, resumed or not
    period = w["frames"]
    for r in rows[period * 2:period * 3]:
        twin = rows[int(r["frame"]) - period]
        assert abs(float(r["score"]) - float(twin["score"])) <= 1e-6 * abs(float(twin["score"]))
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == LONG
    from dsdtool.monitor.alarms import parse_alarm, replay

    straight = replay(parse_alarm(s["alarm"]), [float(r["score"]) for r in rows], threshold=s["threshold"])
    assert [r["alarm"] == "1" for r in rows] == straight  # the state carried over the kill
