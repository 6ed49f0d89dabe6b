"""--device under torchrun: a bare cuda is each rank's cuda:LOCAL_RANK; cuda:K (every rank on one
GPU, which NCCL refuses) exits 2 before any work in every command that takes --device, with the
fix; a LOCAL_RANK without a GPU of its own is a usage error too."""

from __future__ import annotations

import pytest
import torch
from typer.testing import CliRunner

from dsdtool.cli import app
from dsdtool.compute import distributed
from dsdtool.compute.devices import require_device
from dsdtool.core.errors import ConfigError
from tests._helpers.cli_walk import DEVICE_COMMANDS, argv_for

FIX = "a bare cuda gives each rank its cuda:LOCAL_RANK"


def _rank(monkeypatch, rank: int, world: int = 2) -> None:
    for k, v in {"RANK": rank, "WORLD_SIZE": world, "LOCAL_RANK": rank}.items():
        monkeypatch.setenv(k, str(v))


@pytest.mark.parametrize("path, cmd", DEVICE_COMMANDS, ids=[" ".join(p) for p, _ in DEVICE_COMMANDS])
def test_cuda_index_under_torchrun_exits_2_with_the_fix(path, cmd, tmp_path, monkeypatch):
    _rank(monkeypatch, 0)
    res = CliRunner().invoke(app, argv_for(path, cmd, tmp_path, "cuda:1"))
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--device cuda:1" in lines[0] and FIX in lines[0], res.output
    assert not distributed.is_initialized()


def test_bare_cuda_is_the_local_rank_and_needs_one_gpu_per_rank(monkeypatch):
    _rank(monkeypatch, 1)
    assert distributed.rank_device("cuda") == "cuda:1" and distributed.rank_device("cpu") == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ConfigError, match="LOCAL_RANK 1 has no GPU of its own.*--nproc-per-node"):
        require_device("cuda")
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert require_device("cuda").type == "cuda"


def test_help_says_what_cuda_means_under_torchrun():
    res = CliRunner().invoke(app, ["fit", "--help"], env={"COLUMNS": "200"})
    assert "cuda:LOCAL_RANK" in res.output and "cuda:K is refused" in res.output
