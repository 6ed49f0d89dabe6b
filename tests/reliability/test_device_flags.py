"""``--device`` and ``--amp`` across the command line: every command that takes ``--device``
(found by walking the CLI, not from a hand list) refuses a CUDA device this machine lacks with
exit 2 and one line naming the fix; bf16 autocast runs on CPU, fp16 needs CUDA (skipped
without it), and what is stored keeps its dtype whatever the compute dtype."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dsdtool.cli import app
from tests._helpers.cli_walk import DEVICE_COMMANDS, argv_for, commands_with


def test_the_walk_finds_the_inference_and_training_commands():
    names = {" ".join(path) for path, _ in DEVICE_COMMANDS}
    assert {"extract", "score", "baselines score", "train-i2i", "train-mde", "baselines fit"} <= names


@pytest.mark.parametrize("path, cmd", DEVICE_COMMANDS, ids=[" ".join(p) for p, _ in DEVICE_COMMANDS])
def test_absent_cuda_device_is_a_usage_error(path, cmd, tmp_path):
    import torch

    device, pattern = "cuda", "--device cuda: CUDA is not available on this machine; use --device cpu"
    if torch.cuda.is_available():  # then the bad input is a device index this machine lacks
        device, pattern = "cuda:999", "--device cuda:999: this machine has"
    res = CliRunner().invoke(app, argv_for(path, cmd, tmp_path, device))
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and pattern in lines[0], res.output
    assert "internal error" not in res.output


@pytest.mark.parametrize("path, cmd", commands_with("--amp"), ids=[" ".join(p) for p, _ in commands_with("--amp")])
def test_fp16_on_cpu_is_a_usage_error(path, cmd, tmp_path):
    res = CliRunner().invoke(app, [*argv_for(path, cmd, tmp_path, "cpu"), "--amp", "fp16"])
    assert res.exit_code == 2, res.output
    assert "--amp fp16 needs a CUDA device" in res.output


def test_inference_commands_take_amp():
    names = {" ".join(path) for path, _ in commands_with("--amp")}
    assert {"extract", "score", "baselines score"} <= names
    assert {"extract", "score", "baselines score"} <= {" ".join(p) for p, _ in commands_with("--cudnn-benchmark")}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> dict:
    """Four images and an untrained 64x96 Monodepth2."""
    import cv2
    import torch

    from dsdtool.models import Monodepth2, save_monodepth2

    root = tmp_path_factory.mktemp("amp")
    (root / "folder").mkdir()
    for i in range(4):
        cv2.imwrite(str(root / "folder" / f"{i}.png"), np.random.default_rng(i).integers(0, 255, (40, 60, 3), dtype=np.uint8))
    torch.manual_seed(0)
    save_monodepth2(Monodepth2(18), root / "weights", height=64, width=96, use_stereo=False)
    return {"root": root, "folder": root / "folder", "weights": root / "weights"}


def _extract(tiny, out: Path, device: str = "cpu", amp: str = "off", **kw) -> Path:
    from dsdtool.cache.extract import ExtractConfig, extract
    from dsdtool.data.base import DatasetRef

    cfg = ExtractConfig(data=DatasetRef("folder", tiny["folder"], options=(("fov_deg", 60.0),)), mde=tiny["weights"],
                        out=out, layers=("X0", "X4"), batch_size=2, device=device, amp=amp, **kw)
    return extract(cfg, quiet=True)


def _read(path: Path) -> dict:
    from dsdtool.cache.reader import FeatureCache

    with FeatureCache.open(path) as c:
        return {n: c._dataset(n)[()] for n in c.names}


def test_bf16_on_cpu_runs_and_stores_the_cache_dtypes(tiny, tmp_path):
    ref, bf = _read(_extract(tiny, tmp_path / "off")), _read(_extract(tiny, tmp_path / "bf16", amp="bf16"))
    assert {k: v.dtype for k, v in bf.items()} == {k: v.dtype for k, v in ref.items()}
    assert bf["X4"].dtype == np.float16 and bf["disp"].dtype == np.float32
    assert np.abs(bf["disp"] - ref["disp"]).max() < 0.05  # bf16 keeps ~3 significant digits


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


@pytest.mark.skipif(not _cuda(), reason="needs a CUDA device (fp16 autocast, pinned memory, channels_last are CUDA-only)")
@pytest.mark.parametrize("amp", ["off", "fp16", "bf16"])
def test_cuda_extract_matches_cpu(tiny, tmp_path, amp):
    ref = _read(_extract(tiny, tmp_path / "cpu"))
    got = _read(_extract(tiny, tmp_path / amp, device="cuda", amp=amp, cudnn_benchmark=True))
    assert got["X4"].dtype == np.float16 and got["disp"].dtype == np.float32
    tol = 1e-3 if amp == "off" else 0.05
    assert np.abs(got["disp"] - ref["disp"]).max() < tol
