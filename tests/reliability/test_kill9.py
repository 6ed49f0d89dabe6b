"""Kill -9 anywhere, rerun, same result: every long command, killed at random points, then run
again to the end, gives what an uninterrupted run gives (byte for byte where the command is
deterministic: files, tensors, score rows).

Each command is a child process forked from the module's CLI server (tests/_helpers/forked_cli.py):
the process a fresh ``dsdtool`` is, without its two seconds of imports, so the clean run's time,
which places the kills, is the command's own work."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests._helpers import datasets as mem_dataset
from tests._helpers.forked_cli import PIDFILE_ENV, forked_cli
from tests._helpers.processes import ENV

pytestmark = pytest.mark.slow  # seconds each: deselected by `make test-quick`

_CLIENT: list[Path] = []


@pytest.fixture(scope="module", autouse=True)
def _cli_server():
    """The module's CLI server (tests/_helpers/forked_cli.py): each command a child forked from it."""
    with forked_cli(ENV) as client:
        _CLIENT[:] = [client]
        yield
        _CLIENT.clear()


def cli(*args) -> list[str]:
    """`dsdtool --quiet ARGS` in a child process (memtest registered), forked from the module's server."""
    return [str(_CLIENT[0]), "--quiet", *map(str, args)]


def run(cmd, timeout=300) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, env=ENV, check=True, timeout=timeout, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def killed_then_finished(cmd, seconds: float, seed: int, kills: int = 1) -> int:
    """Start ``cmd`` and SIGKILL it after a random part (20-70 %) of its clean run time, ``kills``
    times, then let it finish; returns how many runs were really killed (a run may finish first)."""
    rng = np.random.default_rng(seed)
    done = 0
    for _ in range(kills):
        fd, pidfile = tempfile.mkstemp(suffix=".pid")
        os.close(fd)
        proc = subprocess.Popen(cmd, env={**ENV, PIDFILE_ENV: pidfile}, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        time.sleep(float(rng.uniform(0.2, 0.7)) * seconds)
        if proc.poll() is None:
            os.kill(_child_pid(pidfile), signal.SIGKILL)  # the command's process; its client then exits
            done += 1
        proc.wait(timeout=60)
        os.unlink(pidfile)
    run(cmd)
    return done


def _child_pid(pidfile: str) -> int:
    """The pid the forked command wrote (at once after the fork; waited for briefly)."""
    deadline = time.monotonic() + 10
    while not (text := Path(pidfile).read_text().strip()) and time.monotonic() < deadline:
        time.sleep(0.01)
    return int(text)


def files(root: Path, skip=("config.json",)) -> dict[str, bytes]:
    """Every file under ``root``, the root's own path written as <root> (manifests record it) and
    the times the JSON manifests record (which differ between any two runs) blanked."""
    here = str(root).encode()

    def norm(p: Path) -> bytes:
        data = p.read_bytes().replace(here, b"<root>")
        return re.sub(rb'"(seconds|elapsed_s|started|finished)": [^,}\n]+', rb'"\1": _', data) if p.suffix == ".json" else data

    return {str(p.relative_to(root)): norm(p) for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in skip and ".lock" not in p.name}


def tensors(path: Path) -> dict:
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)


def assert_same_tensors(a: Path, b: Path):
    import torch

    ta, tb = tensors(a), tensors(b)

    def flat(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flat(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}", v

    fa, fb = dict(flat(ta)), dict(flat(tb))
    assert fa.keys() == fb.keys()
    for k in fa:
        same = torch.equal(fa[k], fb[k]) if torch.is_tensor(fa[k]) else fa[k] == fb[k]
        assert same, f"{a}: {k} differs after kill and resume"


def score_rows(path: Path) -> pd.DataFrame:
    df = pd.read_csv(path, dtype={"key": str})
    return df.sort_values(["detector", "variant", "key"]).reset_index(drop=True)


def in_process(*args) -> None:
    """`dsdtool --quiet ARGS` in this process (memtest registered): the inputs the killed commands
    read, made once, without a child's start-up."""
    from typer.testing import CliRunner

    from dsdtool.cli import app

    mem_dataset.register()
    res = CliRunner().invoke(app, ["--quiet", *map(str, args)])
    assert res.exit_code == 0, res.output


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A tiny memtest root, an MDE trained on it, and its cache (made once, uninterrupted)."""
    tmp = tmp_path_factory.mktemp("kill9")
    root = mem_dataset.make_root(tmp / "data", 16, seed=5, hw=(64, 96))
    mde = tmp / "mde"
    in_process("train-mde", "--dataset", "memtest", "--root", root, "--height", 64, "--width", 96,
               "--epochs", 1, "--batch-size", 4, "--out", mde)
    in_process("extract", "--dataset", "memtest", "--root", root, "--mde", mde, "--layers", "0,3",
               "--batch-size", 4, "--out", tmp / "cache")
    return {"tmp": tmp, "root": root, "mde": mde, "cache": tmp / "cache" / "memtest" / "all.h5"}


def test_train_mde(world, tmp_path):
    root = mem_dataset.make_root(tmp_path / "data", 8, seed=6, hw=(64, 64))
    args = ("train-mde", "--dataset", "memtest", "--root", root, "--height", 64, "--width", 64,
            "--epochs", 3, "--batch-size", 4, "--seed", 3)
    t = run(cli(*args, "--out", tmp_path / "clean"))
    assert killed_then_finished(cli(*args, "--out", tmp_path / "k"), t, seed=1) >= 1
    for name in ("encoder.pth", "depth.pth"):
        assert_same_tensors(tmp_path / "clean" / name, tmp_path / "k" / name)


def test_train_i2i_and_score(world, tmp_path):
    args = ("train-i2i", "--cache", world["cache"], "--layer", 3, "--epochs", 3, "--batch-size", 4,
            "--opt", "ngf=8", "--opt", "ndf=8", "--opt", "adapter_channels=8")
    t = run(cli(*args, "--out", tmp_path / "clean"))
    assert killed_then_finished(cli(*args, "--out", tmp_path / "k"), t, seed=2) >= 1
    assert_same_tensors(tmp_path / "clean" / "X3" / "weights.pt", tmp_path / "k" / "X3" / "weights.pt")
    score = ("score", "--cache", world["cache"], "--detector", "i2i", "--model", tmp_path / "clean")
    t = run(cli(*score, "--out", tmp_path / "clean.csv"))
    killed_then_finished(cli(*score, "--out", tmp_path / "k.csv"), t, seed=3)
    pd.testing.assert_frame_equal(score_rows(tmp_path / "clean.csv"), score_rows(tmp_path / "k.csv"))


@pytest.mark.parametrize("name, extra", [("vae", ("--epochs", 6, "--image-size", "16x32"))])
def test_baselines_fit_and_score(world, tmp_path, name, extra):
    args = ("baselines", "fit", name, "--cache", world["cache"], "--batch-size", 4, *extra)
    t = run(cli(*args, "--out", tmp_path / "clean"))
    assert killed_then_finished(cli(*args, "--out", tmp_path / "k"), t, seed=4) >= 1
    assert_same_tensors(tmp_path / "clean" / "weights.pt", tmp_path / "k" / "weights.pt")
    score = ("baselines", "score", name, "--model", tmp_path / "clean", "--cache", world["cache"],
             *(("--steps", 3) if name == "lr" else ()))
    t = run(cli(*score, "--out", tmp_path / "clean.csv"))
    killed_then_finished(cli(*score, "--out", tmp_path / "k.csv"), t, seed=5)
    got = score_rows(tmp_path / "k.csv")
    assert not got.duplicated(["detector", "variant", "key"]).any()  # each key exactly once
    pd.testing.assert_frame_equal(score_rows(tmp_path / "clean.csv"), got)


def test_datasets_synth_and_corrupt(tmp_path):
    synth = ("datasets", "synth", "--frames", 6, "--val-frames", 3, "--test-frames", 4, "--seq-frames", 3,
             "--height", 64, "--width", 96, "--conditions", "clear,fog", "--seed", 2)
    t = run(cli(*synth, "--out", tmp_path / "clean"))
    killed_then_finished(cli(*synth, "--out", tmp_path / "k"), t, seed=6)
    assert files(tmp_path / "clean") == files(tmp_path / "k")
    corrupt = ("datasets", "corrupt", "kitti", tmp_path / "clean", "--corruption", "gaussian_noise,fog",
               "--severity", "1,3")
    t = run(cli(*corrupt, "--out", tmp_path / "c_clean"))
    killed_then_finished(cli(*corrupt, "--out", tmp_path / "c_k"), t, seed=7)
    assert files(tmp_path / "c_clean") == files(tmp_path / "c_k")


def test_demo(tmp_path):
    args = ("demo", "--size", "tiny", "--detectors", "vae", "--no-plots")  # the figures are tested in test_demo.py
    t = run(cli(*args, "--out", tmp_path / "clean"), timeout=600)
    assert killed_then_finished(cli(*args, "--out", tmp_path / "k"), t, seed=8, kills=1) == 1
    pd.testing.assert_frame_equal(score_rows(tmp_path / "clean" / "scores.csv"), score_rows(tmp_path / "k" / "scores.csv"))
    tables = [(tmp_path / run / "tables" / "tables.md").read_text().replace(str(tmp_path / run), "<out>")
              for run in ("clean", "k")]  # the footnotes name the model folders
    assert tables[0] == tables[1]
