"""`dsdtool doctor`: the environment it prints, `--run` end to end on the CPU at a short size (every
check ok, images/s beside the bare forward, exit 0), a failing check's FAIL line with its fix
(exit 1), and --device cuda without CUDA (exit 2)."""

from __future__ import annotations

import re

import pytest
import torch
from typer.testing import CliRunner

from dsdtool.benchmark import doctor
from dsdtool.cli import app


def test_environment_names_what_a_bug_report_needs():
    labels = dict(doctor.environment())
    for label in ("dsdtool", "torch", "CUDA", "cuDNN", "NCCL", "torch.distributed", "CPU", "threads", "h5py / HDF5",
                  "extras"):
        assert label in labels, label
    assert torch.__version__ in labels["torch"] and "gloo" in labels["torch.distributed"]


@pytest.mark.slow
def test_doctor_run_passes_on_cpu_and_prints_its_figures(tmp_path):
    res = CliRunner().invoke(app, ["doctor", "--run", "--device", "cpu", "--frames", "8", "--detectors", "i2i,vae",
                                   "--work-dir", str(tmp_path)])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    checks = [ln for ln in lines if ln.startswith(("ok ", "FAIL "))]
    names = ["synthetic world", "train-mde (1 epoch)", "train-mde again", "bare MDE forward", "extract (--amp off)",
             "fit i2i (--amp off)", "score i2i (--amp off)", "fit vae (--amp off)", "score vae (--amp off)",
             "extract (--amp bf16)", "fit i2i (--amp bf16)", "score vae (--amp bf16)"]
    for name in names:
        assert any(name in c for c in checks), name
    assert all(c.startswith("ok ") for c in checks) and len(checks) == 14
    assert re.search(r"score vae \(--amp off\).* images/s \(\d+\.\d\dx the bare forward\)", res.output)
    assert f"{len(checks)} of {len(checks)} checks passed" in lines[-1]


def test_a_failing_check_prints_its_fix_and_exits_1(tmp_path, monkeypatch):
    def broken(*a, **k):
        raise RuntimeError("CUDA error: an illegal memory access was encountered")

    monkeypatch.setattr(doctor, "_world", broken)
    res = CliRunner().invoke(app, ["doctor", "--run", "--device", "cpu", "--frames", "8", "--detectors", "vae",
                                   "--amp", "off", "--work-dir", str(tmp_path)])
    assert res.exit_code == 1, res.output
    first = next(ln for ln in res.output.splitlines() if ln.startswith("FAIL "))
    assert "synthetic world: RuntimeError: CUDA error" in first and "fix: rerun with CUDA_LAUNCH_BLOCKING=1" in first
    assert "first failure: synthetic world" in res.output.splitlines()[-1]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message of a machine without CUDA")
def test_doctor_on_cuda_without_cuda_exits_2():
    res = CliRunner().invoke(app, ["doctor", "--run", "--device", "cuda"])
    assert res.exit_code == 2 and "CUDA is not available" in res.output
