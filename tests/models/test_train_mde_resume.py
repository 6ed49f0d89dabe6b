"""train-mde's resume state on any device: read on the CPU whatever --device (the RNG states must
be CPU tensors; the weights and optimiser moments go to the parameters' device), the CUDA RNG
state kept, and a rerun of a finished run trains nothing."""

from __future__ import annotations

import pytest
import torch

from dsdtool.models import train_mde
from dsdtool.models.train_mde import STATE_FILE, fit_mde
from tests._helpers.mde_training import StereoWorld, cfg_for


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished 1-epoch run (its config and folder) and the files it wrote with their mtimes."""
    tmp = tmp_path_factory.mktemp("mde_resume")
    cfg = cfg_for(tmp, out=tmp / "mde", schedule="constant")
    torch.manual_seed(0)
    fit_mde(StereoWorld(4), None, cfg, quiet=True)
    return cfg, {p.name: p.stat().st_mtime_ns for p in cfg.out.iterdir() if p.suffix == ".pth"}


def _fresh(cfg):
    net = train_mde._build_net(cfg, 10.0)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    return net, opt


def test_state_is_read_on_the_cpu_whatever_the_device(finished, monkeypatch):
    """The state of a GPU run resumed on a GPU: ``map_location=cuda`` would put the RNG state off the
    CPU (torch.set_rng_state refuses it). Here a device this machine lacks stands for the GPU: any
    map_location but the CPU puts every tensor on the meta device, where no resume can work."""
    cfg, _ = finished
    real_load = torch.load

    def load(path, map_location=None, **kw):
        on_cpu = map_location is not None and torch.device(map_location).type == "cpu"
        return real_load(path, map_location="cpu" if on_cpu else "meta", **kw)

    monkeypatch.setattr(torch, "load", load)
    saved = real_load(cfg.out / STATE_FILE, map_location="cpu", weights_only=True)
    net, opt = _fresh(cfg)
    rng_before = torch.get_rng_state()
    torch.manual_seed(123)  # the resume must bring back the run's own RNG state
    epoch, history = train_mde._resume(cfg.out / STATE_FILE, cfg, net, opt, None, "cuda:0")
    assert (epoch, len(history)) == (1, 1)
    assert torch.equal(torch.get_rng_state(), saved["torch_rng"])
    for k, v in net.state_dict().items():
        torch.testing.assert_close(v, saved["model"][k], msg=k)
    for st in opt.state.values():
        assert st["exp_avg"].device.type == "cpu" and st["step"].device.type == "cpu"
    torch.set_rng_state(rng_before)


def test_rerun_of_a_finished_run_trains_nothing(finished, caplog):
    cfg, mtimes = finished
    with caplog.at_level("INFO", logger="dsdtool.models.train_mde"):
        summary = fit_mde(StereoWorld(4), None, cfg, quiet=True)
    assert "nothing to do" in caplog.text
    assert [h["epoch"] for h in summary["history"]] == [1]
    assert {p.name: p.stat().st_mtime_ns for p in cfg.out.iterdir() if p.suffix == ".pth"} == mtimes


@pytest.mark.skipif(not torch.cuda.is_available(), reason="the CUDA RNG state and CUDA resume need a GPU; none here")
def test_cuda_run_resumes_and_reruns(tmp_path):
    cfg = cfg_for(tmp_path, out=tmp_path / "mde", schedule="constant", device="cuda")
    torch.manual_seed(0)
    fit_mde(StereoWorld(4), None, cfg, quiet=True)
    state = torch.load(cfg.out / STATE_FILE, map_location="cpu", weights_only=True)
    assert state["cuda_rng"] is not None and state["cuda_rng"].dtype == torch.uint8
    fit_mde(StereoWorld(4), None, cfg, quiet=True)  # a rerun: no crash, nothing trained
    import dataclasses

    summary = fit_mde(StereoWorld(4), None, dataclasses.replace(cfg, epochs=2), quiet=True)  # resumes on CUDA
    assert [h["epoch"] for h in summary["history"]] == [1, 2]
