"""`extract`, `score` and `baselines score` under torchrun (2 CPU processes, gloo): rank 0's
merged outputs equal one process's exactly (HDF5 datasets array by array, scores.csv byte by
byte, the map folders file by file), and a failure on one rank ends both with a message."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dsdtool.cli import app
from tests._helpers.processes import ENV, torchrun_cmd

pytestmark = pytest.mark.slow  # each torchrun start costs a few seconds of the 2 cores

N_IMAGES = 10  # batch 3 -> 4 batches: rank 0 takes rows 0..5, rank 1 rows 6..9


def torchrun(*args: str, entry: tuple[str, ...] = ("-m", "dsdtool"), timeout: float = 300) -> subprocess.CompletedProcess:
    """``torchrun --nproc-per-node 2`` of the dsdtool CLI on a free port, this checkout first on the path."""
    return subprocess.run(torchrun_cmd(*args, entry=entry), env=ENV, capture_output=True, text=True, timeout=timeout)


def cli(*args: str) -> str:
    res = CliRunner().invoke(app, ["--quiet", *map(str, args)])
    assert res.exit_code == 0, res.output
    return res.output


def assert_same_cache(a: Path, b: Path) -> None:
    import h5py

    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        assert sorted(fa) == sorted(fb)
        for k in fa:
            x, y = fa[k][()], fb[k][()]
            assert x.dtype == y.dtype and x.shape == y.shape, k
            assert list(x) == list(y) if x.dtype == object else x.tobytes() == y.tobytes(), k
        assert {k: str(v) for k, v in fa.attrs.items()} == {k: str(v) for k, v in fb.attrs.items()}


def assert_same_tree(a: Path, b: Path) -> None:
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


@pytest.fixture(scope="module")
def job(tmp_path_factory) -> dict:
    """Images, an untrained MDE, the one-process cache, an i2i (X4) and a ts detector fitted on it."""
    import cv2
    import torch

    from dsdtool.models import Monodepth2, save_monodepth2

    root = tmp_path_factory.mktemp("torchrun")
    (root / "folder").mkdir()
    for i in range(N_IMAGES):
        img = np.random.default_rng(i).integers(0, 255, (40, 60, 3), dtype=np.uint8)
        cv2.imwrite(str(root / "folder" / f"{i:03d}.png"), img)
    torch.manual_seed(0)
    save_monodepth2(Monodepth2(18), root / "weights", height=64, width=96, use_stereo=False)
    extract = ["extract", "--dataset", "folder", "--root", str(root / "folder"), "-o", "fov_deg=60",
               "--mde", str(root / "weights"), "--layers", "0,4", "--batch-size", "3"]
    cli(*extract, "--out", root / "one")
    cache = root / "one" / "folder" / "all.h5"
    cli("train-i2i", "--cache", cache, "--layer", "4", "--opt", "epochs=1", "--opt", "decay_epochs=0", "--out", root / "i2i")
    cli("baselines", "fit", "ts", "--cache", cache, "--opt", "epochs=1", "--out", root / "ts")
    return {"root": root, "extract": extract, "cache": cache}


def score_argvs(job) -> dict[str, list[str]]:
    return {"i2i": ["score", "--cache", str(job["cache"]), "--model", str(job["root"] / "i2i"), "--batch-size", "3",
                    "--maps-png", "5"],
            "ts": ["baselines", "score", "ts", "--cache", str(job["cache"]), "--model", str(job["root"] / "ts"),
                   "--batch-size", "4"]}


@pytest.fixture(scope="module")
def two_ranks(job) -> list[dict]:
    """Both extracts and both scorings under ONE torchrun launch (tests/distributed/run_commands.py):
    each command's exit code and output per rank; one process scores the same into ``root/one``."""
    import json

    root = job["root"]
    one, two = root / "score-one", root / "score-two"
    commands = [["--quiet", *job["extract"], "--out", str(root / f"two-{comp}"), "--compression", comp]
                for comp in ("none", "gzip:1")]
    for argv in score_argvs(job).values():
        cli(*argv, "--out", one / "scores.csv", "--maps", one / "maps")
        commands.append(["--quiet", *argv, "--out", str(two / "scores.csv"), "--maps", str(two / "maps")])
    (root / "job.json").write_text(json.dumps({"commands": commands, "results": str(root / "results.json")}))
    cmd = torchrun_cmd(root / "job.json", quiet=False, entry=(str(Path(__file__).with_name("run_commands.py")),))
    res = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=600)
    done = json.loads((root / "results.json").read_text()) if (root / "results.json").is_file() else []
    assert res.returncode == 0 and len(done) == len(commands), (done[-1:] or res.stderr[-3000:])
    return done


def test_extract_two_ranks_equal_one_process(job, two_ranks):
    root = job["root"]
    for comp, run in zip(("none", "gzip:1"), two_ranks[:2], strict=True):
        merged = root / f"two-{comp}" / "folder" / "all.h5"
        assert [r["exit_code"] for r in run["ranks"]] == [0, 0]
        assert run["ranks"][0]["output"].split() == [str(merged)] and run["ranks"][1]["output"] == ""  # rank 0 prints
        assert sorted(p.name for p in merged.parent.iterdir()) == ["all.h5"]  # shards merged and removed
        if comp == "none":
            assert_same_cache(job["cache"], merged)
        else:
            import h5py

            with h5py.File(job["cache"], "r") as a, h5py.File(merged, "r") as b:
                assert b.attrs["compression"] == "gzip:1" and b["X4"].compression == "gzip"
                assert all(a[k][()].tobytes() == b[k][()].tobytes() for k in a if k != "keys")


def test_score_and_baselines_score_two_ranks_equal_one_process(job, two_ranks):
    one, two = job["root"] / "score-one", job["root"] / "score-two"
    for run in two_ranks[2:]:
        assert [r["exit_code"] for r in run["ranks"]] == [0, 0]
        out = [r["output"].strip() for r in run["ranks"]]
        assert len(out[0].splitlines()) == 1 and out[1] == "", out  # rank 0's summary only
    assert (one / "scores.csv").read_bytes() == (two / "scores.csv").read_bytes()
    assert_same_tree(one / "maps", two / "maps")  # .npy maps, index.csv, PNGs, colour scale


def test_a_failing_rank_fails_the_job_without_hanging(job, tmp_path):
    # rank 1's shard file is blocked by a folder: rank 1 fails, rank 0 hears of it and stops too
    (tmp_path / "folder" / "all.shard-2-of-2.h5").mkdir(parents=True)
    console = Path(sys.executable).with_name("dsdtool")
    entry = ("--no-python", str(console)) if console.exists() else ("-m", "dsdtool")
    res = torchrun(*job["extract"], "--out", str(tmp_path), entry=entry, timeout=180)
    assert res.returncode != 0
    assert "all.shard-2-of-2.h5" in res.stderr
    assert "extract: rank 1 failed" in res.stderr or "exitcode" in res.stderr
    assert not (tmp_path / "folder" / "all.h5").exists()
