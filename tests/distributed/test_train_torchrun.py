"""Training under torchrun (gloo, 2 CPU processes): the same schedule as one process at the same
global batch, rank 0 writes once, a killed run resumes, whole layers per rank equal sequential
layers; --batch-size that does not divide, --amp and --device checks exit 2 up front."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from tests._helpers import datasets as mem_dataset
from tests._helpers.caches import write_test_cache
from tests._helpers.processes import ENV, cli_cmd, torchrun_cmd

TINY_I2I = ("--opt", "ngf=8", "--opt", "ndf=8", "--opt", "adapter_channels=8", "--opt", "dropout=off")
LOSS_TOL = dict(rtol=1e-4, atol=1e-6)  # float summation order differs between 1 and 2 ranks, nothing else
one = cli_cmd  # one process
two = torchrun_cmd  # torchrun, 2 processes


def run(cmd, env=None, check=True, timeout=900) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, env=env or ENV, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return proc


def log_rows(path: Path) -> list[dict]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def assert_same_losses(a: Path, b: Path, keys) -> None:
    ra, rb = log_rows(a), log_rows(b)
    assert len(ra) == len(rb) and len(ra) >= 4
    for x, y in zip(ra, rb, strict=True):
        assert (x["epoch"], x["step"]) == (y["epoch"], y["step"])
        got, want = [float(y[k]) for k in keys], [float(x[k]) for k in keys]
        np.testing.assert_allclose(got, want, **LOSS_TOL, err_msg=f"step {x['step']} of {b}")


def weights(path: Path) -> dict:
    def flat(d, prefix=""):
        for k, v in d.items():
            yield from flat(v, f"{prefix}{k}.") if isinstance(v, dict) else [(f"{prefix}{k}", v)]

    return dict(flat(torch.load(path, map_location="cpu", weights_only=True)))


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (from /proc): torchrun starts each worker in its own session."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def kill_job(proc: subprocess.Popen) -> None:
    """SIGKILL torchrun and its workers at once, as a scheduler ending the job does (scancel)."""
    for pid in [proc.pid, *descendants(proc.pid)]:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait(timeout=60)


def files_under(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    rng = np.random.default_rng(0)
    n = 16
    layers = {"X0": rng.random((n, 3, 32, 64), dtype=np.float32),
              "X2": rng.standard_normal((n, 8, 4, 8)).astype(np.float32),
              "X3": rng.standard_normal((n, 16, 2, 4)).astype(np.float32)}
    disp = rng.random((n, 1, 32, 64), dtype=np.float32) * 0.3
    return write_test_cache(tmp_path_factory.mktemp("ddp") / "train.h5", layers, disp)


# --- the same schedule as one process (slow: torchrun starts 2 interpreters) ------------------

I2I = ("train-i2i", "--layer", 3, "--epochs", 2, "--decay-epochs", 1, "--batch-size", 8, *TINY_I2I)
VAE = ("baselines", "fit", "vae", "--epochs", 2, "--batch-size", 8, "--image-size", "16x32")
KILLED_VAE = ("baselines", "fit", "vae", "--epochs", 24, "--batch-size", 8, "--image-size", "16x32")
SPLIT = ("train-i2i", "--layer", "2,3", "--epochs", 1, "--decay-epochs", 0, "--batch-size", 8,
         *TINY_I2I[:-2])  # with dropout: each layer runs in one process, exactly as in a sequential run


def mde_args(root: Path, arch: str) -> tuple:
    return ("train-mde", "--arch", arch, "--dataset", "memtest", "--root", root, "--height", 64, "--width", 64,
            "--epochs", 2, "--batch-size", 4, "--seed", 3)


@pytest.fixture(scope="module")
def jobs(cache, tmp_path_factory) -> tuple[Path, dict[str, dict]]:
    """Every two-rank training of the tests below in ONE torchrun launch (one start of the 2 ranks,
    tests/distributed/run_commands.py): name -> per rank its exit code and output, under ``root/two``."""
    root = tmp_path_factory.mktemp("ddp_jobs")
    data = mem_dataset.make_root(root / "data", 8, seed=6, hw=(64, 64))
    archs = ["resnet"] + (["vit-dpt"] if _has_transformers() else [])
    commands = {"i2i": (*I2I, "--cache", cache), "vae": (*VAE, "--cache", cache),
                "killed_clean": (*KILLED_VAE, "--cache", cache),
                "split": (*SPLIT, "--cache", cache, "--split-layers"),
                **{f"mde-{a}": mde_args(data, a) for a in archs}}
    argv = [["--quiet", *map(str, args), "--out", str(root / "two" / name)] for name, args in commands.items()]
    (root / "job.json").write_text(json.dumps({"commands": argv, "results": str(root / "results.json")}))
    proc = subprocess.run(two(root / "job.json", quiet=False, entry=(str(Path(__file__).with_name("run_commands.py")),)),
                          env=ENV, capture_output=True, text=True, timeout=900)
    done = json.loads((root / "results.json").read_text()) if (root / "results.json").is_file() else []
    assert proc.returncode == 0 and len(done) == len(argv), (done[-1:] or proc.stderr[-3000:])
    return root, {name: {"ranks": r["ranks"], "out": root / "two" / name} for name, r in zip(commands, done, strict=True)}


def _has_transformers() -> bool:
    import importlib.util

    return importlib.util.find_spec("transformers") is not None


def stdout(job: dict) -> str:
    """What the two ranks printed, together (each command: one summary, from rank 0)."""
    assert [r["exit_code"] for r in job["ranks"]] == [0, 0], job["ranks"]
    return "".join(r["output"] for r in job["ranks"])


@pytest.mark.slow
def test_train_i2i_two_ranks_match_one_process(cache, jobs, tmp_path):
    two_out = jobs[1]["i2i"]["out"]
    stdout(jobs[1]["i2i"])
    run(one(*I2I, "--cache", cache, "--out", tmp_path / "one"))
    assert_same_losses(tmp_path / "one" / "X3" / "train_log.csv", two_out / "X3" / "train_log.csv",
                       ("G_GAN", "L1_disp", "D"))
    assert files_under(two_out) == files_under(tmp_path / "one")  # rank 0 wrote, once; no leftovers
    meta = json.loads((two_out / "X3" / "detector.json").read_text())
    assert meta["fit"]["world_size"] == 2
    wa, wb = weights(tmp_path / "one" / "X3" / "weights.pt"), weights(two_out / "X3" / "weights.pt")
    for k in wa:
        torch.testing.assert_close(wb[k], wa[k], rtol=1e-3, atol=1e-5, msg=f"X3 weights {k}")
    run(one("score", "--cache", cache, "--detector", "i2i", "--model", two_out, "--out", tmp_path / "s.csv"))
    assert len(log_rows(tmp_path / "s.csv")) == 16 * 3  # 16 keys x mean/median/p95


@pytest.mark.slow
def test_vae_two_ranks_match_one_process(cache, jobs, tmp_path):
    """vae samples z: each sample gets the noise one process gives it (global draw, sliced per rank)."""
    two_out = jobs[1]["vae"]["out"]
    stdout(jobs[1]["vae"])
    run(one(*VAE, "--cache", cache, "--out", tmp_path / "one"))
    assert_same_losses(tmp_path / "one" / "train_log.csv", two_out / "train_log.csv", ("mse", "kl"))
    assert files_under(two_out) == files_under(tmp_path / "one")
    run(one("score", "--cache", cache, "--detector", "vae", "--model", two_out, "--out", tmp_path / "s.csv"))
    assert len(log_rows(tmp_path / "s.csv")) == 16


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["resnet", "vit-dpt"])
def test_train_mde_under_torchrun_writes_once(jobs, tmp_path, arch):
    if arch == "vit-dpt":
        pytest.importorskip("transformers")
    root, job = jobs[0], jobs[1][f"mde-{arch}"]
    run(one(*mde_args(root / "data", arch), "--out", tmp_path / "one"))
    assert stdout(job).count("2 epochs") == 1  # the summary line comes from rank 0 only
    assert files_under(job["out"]) == files_under(tmp_path / "one")
    hist = [json.loads((d / "mde_config.json").read_text())["history"] for d in (tmp_path / "one", job["out"])]
    np.testing.assert_allclose([e["loss"] for e in hist[1]], [e["loss"] for e in hist[0]], **LOSS_TOL)


@pytest.mark.slow
def test_killed_torchrun_fit_resumes(cache, jobs, tmp_path):
    args = (*KILLED_VAE, "--cache", cache)
    clean = jobs[1]["killed_clean"]["out"]  # the same fit, never killed
    stdout(jobs[1]["killed_clean"])
    ckpt = tmp_path / "k" / "checkpoint.pt"
    proc = subprocess.Popen(two(*args, "--out", tmp_path / "k"), env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600  # a loaded 2-core box can take minutes to start 2 ranks
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    killed = proc.poll() is None
    kill_job(proc)
    time.sleep(0.5)
    assert killed and ckpt.exists() and not (tmp_path / "k" / "weights.pt").exists()
    rerun = run(two(*args, "--out", tmp_path / "k", quiet=False))  # not quiet: the log says where it resumed
    assert "resuming at epoch" in rerun.stderr
    assert not ckpt.exists()
    wa, wb = weights(clean / "weights.pt"), weights(tmp_path / "k" / "weights.pt")
    for k in wa:
        torch.testing.assert_close(wb[k], wa[k], rtol=1e-4, atol=1e-6, msg=f"vae weights {k} after kill and resume")


@pytest.mark.slow
def test_split_layers_equal_sequential_layers(cache, jobs, tmp_path):
    split = jobs[1]["split"]
    out = stdout(split)
    run(one(*SPLIT, "--cache", cache, "--out", tmp_path / "seq"))
    assert out.count("X2:") == 1 and out.count("X3:") == 1
    assert files_under(split["out"]) == files_under(tmp_path / "seq")
    for layer in ("X2", "X3"):
        wa, wb = weights(tmp_path / "seq" / layer / "weights.pt"), weights(split["out"] / layer / "weights.pt")
        assert all(torch.equal(wa[k], wb[k]) for k in wa), f"{layer}: --split-layers differs from a sequential run"


# --- up-front checks (fast: no process group is ever joined) ----------------------------------


def _as_rank0_of_2() -> dict:
    return {**ENV, "WORLD_SIZE": "2", "RANK": "0", "LOCAL_RANK": "0"}


@pytest.mark.parametrize("command", ["train-i2i", pytest.param("vae", marks=pytest.mark.slow),  # a fresh interpreter each
                                     pytest.param("train-mde", marks=pytest.mark.slow)])
def test_batch_size_not_divisible_by_world_exits_2(cache, tmp_path, command):
    out = tmp_path / "out"
    args = {"train-i2i": ("train-i2i", "--cache", cache, "--batch-size", 5),
            "vae": ("baselines", "fit", "vae", "--cache", cache, "--batch-size", 5),
            "train-mde": ("train-mde", "--dataset", "memtest", "--root", mem_dataset.make_root(tmp_path / "d", 4),
                          "--height", 64, "--width", 64, "--batch-size", 5)}[command]
    proc = run(one(*args, "--out", out), env=_as_rank0_of_2(), check=False)
    assert proc.returncode == 2, proc.stderr
    assert "--batch-size 5" in proc.stderr and "global batch" in proc.stderr and "multiple of 2" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not out.exists()


@pytest.mark.slow  # a fresh interpreter per case; tests/reliability/test_device_flags.py checks the flags in-process
@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message of a machine without CUDA")
@pytest.mark.parametrize("args", [("train-i2i",), ("baselines", "fit", "vae")], ids=["train-i2i", "baselines-fit"])
@pytest.mark.parametrize("flags", [("--device", "cuda"), ("--amp", "fp16")], ids=["cuda", "fp16"])
def test_cuda_and_fp16_without_cuda_exit_2_before_any_work(cache, tmp_path, args, flags):
    proc = run(one(*args, "--cache", cache, *flags, "--out", tmp_path / "out"), check=False)
    assert proc.returncode == 2, proc.stderr
    assert flags[0] in proc.stderr and "cpu" in proc.stderr
    assert not (tmp_path / "out").exists()


# --- mixed precision ------------------------------------------------------------------------


def test_amp_bf16_trains_on_cpu(cache, tmp_path):
    from dsdtool.detectors.fitting import TrainI2IConfig, train_i2i
    from dsdtool.detectors.i2i import I2IConfig

    i2i = I2IConfig(epochs=2, decay_epochs=1, ngf=8, ndf=8, adapter_channels=8, batch_size=8)
    r = train_i2i(TrainI2IConfig(cache=cache, out=tmp_path / "bf16", layers=("X3",), i2i=i2i, amp="bf16"), quiet=True)
    rows = log_rows(tmp_path / "bf16" / "X3" / "train_log.csv")
    assert len(rows) == 4 and all(np.isfinite(float(x["L1_disp"])) for x in rows)
    assert all(v.dtype in (torch.float32, torch.int64) for v in weights(tmp_path / "bf16" / "X3" / "weights.pt").values())
    meta = json.loads((tmp_path / "bf16" / "X3" / "detector.json").read_text())
    assert meta["fit"]["amp"] == "bf16" and r[0]["layer"] == "X3"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="fp16 autocast with a GradScaler needs a CUDA device; none here")
def test_amp_fp16_trains_on_cuda(cache, tmp_path):
    from dsdtool.detectors.fitting import BaselineFitConfig, fit_baseline
    from dsdtool.detectors.vae import VAEConfig

    cfg = BaselineFitConfig(name="vae", cache=cache, out=tmp_path / "fp16", device="cuda", amp="fp16",
                            detector=VAEConfig(epochs=2, batch_size=8, image_height=16, image_width=32))
    fit_baseline(cfg, quiet=True)
    rows = log_rows(tmp_path / "fp16" / "train_log.csv")
    assert rows and all(np.isfinite(float(x["mse"])) for x in rows)
    assert all(v.dtype == torch.float32 for v in weights(tmp_path / "fp16" / "weights.pt").values())
