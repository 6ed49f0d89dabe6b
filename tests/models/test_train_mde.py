"""train-mde: losses, one training loop (depth and stereo), Monodepth2-format checkpoints, resume."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from dsdtool.cli import app
from dsdtool.core.errors import ConfigError, DatasetError
from dsdtool.data.augment import color_jitter
from dsdtool.data.base import Sample
from dsdtool.models import load_mde
from dsdtool.models.losses import (
    SSIM,
    berhu_loss,
    l1_log_loss,
    photometric_error,
    silog_loss,
    warp_from_right,
)
from dsdtool.models.train_mde import fit_mde
from tests._helpers.mde_training import StereoWorld, cfg_for, straight_and_resumed

pytestmark = pytest.mark.slow  # seconds each: deselected by `make test-quick`


def test_ssim_and_photometric_error():
    x = torch.rand(1, 3, 16, 16)
    ssim = SSIM()
    assert float(ssim(x, x).max()) < 1e-6
    assert float(photometric_error(x, x, ssim).abs().max()) < 1e-6
    assert float(photometric_error(x, torch.rand_like(x), ssim).mean()) > 0.1


def test_warp_shifts_by_the_disparity():
    right = torch.arange(20, dtype=torch.float32).view(1, 1, 1, 20).expand(1, 3, 4, 20).contiguous()
    warped = warp_from_right(right, torch.full((1, 1, 4, 20), 3.0))
    # left(x) = right(x - d), clamped at the border
    torch.testing.assert_close(warped[0, 0, 0, 3:], right[0, 0, 0, :17])
    assert float(warped[0, 0, 0, 0]) == 0.0


def test_depth_losses():
    gt = torch.rand(2, 1, 8, 8) * 50 + 1
    valid = gt > 10
    assert float(silog_loss(gt, gt, valid)) < 2e-3  # sqrt clamped at 1e-8 for its gradient
    assert float(silog_loss(gt * 2, gt, valid, lam=1.0)) < 2e-3  # lam = 1: fully scale-invariant
    assert float(silog_loss(gt * 2, gt, valid)) > 1.0
    assert float(l1_log_loss(gt * np.e, gt, valid)) == pytest.approx(1.0, rel=1e-5)
    assert float(berhu_loss(gt, gt, valid)) == 0.0
    # the invalid pixels do not count
    noisy = gt.clone()
    noisy[~valid] = 1000.0
    assert float(l1_log_loss(noisy, gt, valid)) == 0.0


def test_color_jitter_identity_and_range():
    x = torch.rand(3, 8, 8)
    torch.testing.assert_close(color_jitter(x, (1.0, 1.0, 1.0, 0.0)), x)
    torch.testing.assert_close(color_jitter(x, (1.0, 1.0, 1.0, 1.0)), x, atol=1e-5, rtol=0)  # a full hue turn
    y = color_jitter(x, (1.2, 0.8, 1.2, 0.1))
    assert y.shape == x.shape and float(y.min()) >= 0 and float(y.max()) <= 1


@pytest.mark.parametrize("supervision", ["depth", "stereo"])
def test_train_save_load_round_trip(tmp_path, supervision):
    torch.manual_seed(0)
    cfg = cfg_for(tmp_path, supervision=supervision, crop_width=64 if supervision == "depth" else None)
    summary = fit_mde(StereoWorld(4), StereoWorld(2, seed=1), cfg, quiet=True)
    assert summary["epochs_done"] == 1 and "abs_rel" in summary["history"][0]["val"]
    files = {p.name for p in cfg.out.iterdir()}
    assert {"encoder.pth", "depth.pth", "mde_config.json", "config.json", "train_state.pt"} <= files
    enc = torch.load(cfg.out / "encoder.pth", weights_only=True)
    assert (enc["height"], enc["width"], enc["use_stereo"]) == (64, 96, supervision == "stereo")
    assert "encoder.fc.weight" in enc and "encoder.layer1.0.bn1.num_batches_tracked" in enc
    mde = load_mde(cfg.out)
    assert (mde.height, mde.width) == (64, 96) and mde.config["supervision"] == supervision
    x = torch.rand(1, 3, 64, 96)
    state = torch.load(cfg.out / "train_state.pt", weights_only=False)["model"]
    from dsdtool.models import Monodepth2

    ref = Monodepth2(18).eval()
    ref.load_state_dict(state)
    with torch.no_grad():
        torch.testing.assert_close(mde.predict_disp(x), ref(x)[("disp", 0)])


def test_crop_width_trains_on_crops_and_keeps_full_width_checkpoint(tmp_path, monkeypatch):
    from dsdtool.models import Monodepth2

    widths = []
    forward = Monodepth2.forward

    def spy(self, x):
        if self.training:
            widths.append(x.shape[-1])
        return forward(self, x)

    monkeypatch.setattr(Monodepth2, "forward", spy)
    torch.manual_seed(0)
    cfg = cfg_for(tmp_path, crop_width=64, warmup=0.5)
    fit_mde(StereoWorld(4), None, cfg, quiet=True)
    assert widths and set(widths) == {64}
    enc = torch.load(cfg.out / "encoder.pth", weights_only=True)
    assert enc["width"] == 96
    with pytest.raises(ConfigError, match="--crop-width"):
        cfg_for(tmp_path, crop_width=80)


def test_resume_continues_from_the_last_epoch(tmp_path):
    ds = StereoWorld(4)
    # the same run, asked for 2 epochs, resumes after epoch 1
    summary = straight_and_resumed(ds, lambda **kw: cfg_for(tmp_path, schedule="constant", **kw), tmp_path)
    assert [h["epoch"] for h in summary["history"]] == [1, 2]
    a = torch.load(tmp_path / "a" / "depth.pth", weights_only=True)
    b = torch.load(tmp_path / "b" / "depth.pth", weights_only=True)
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    with pytest.raises(ConfigError, match="other settings"):
        fit_mde(ds, None, cfg_for(tmp_path, out=tmp_path / "b", epochs=2, lr=5e-4, schedule="constant"), quiet=True)
    with pytest.raises(ConfigError, match="other settings"):  # a schedule laid out over another epoch count
        fit_mde(ds, None, cfg_for(tmp_path, out=tmp_path / "b", epochs=3), quiet=True)


def test_supervision_needs_its_data(tmp_path):
    ds = StereoWorld(2)
    no_right = [Sample(key=s.key, image=s.image, K=s.K, depth_m=s.depth_m) for s in ds.items]
    ds.items = no_right
    with pytest.raises(DatasetError, match="no right image"):
        fit_mde(ds, None, cfg_for(tmp_path, supervision="stereo"), quiet=True)
    with pytest.raises(ConfigError, match="multiples of 32"):
        cfg_for(tmp_path, height=100)


def test_cli_train_mde(tmp_path):
    from tests._helpers import datasets as mem_dataset

    mem_dataset.register()
    root = mem_dataset.make_root(tmp_path / "data", 4, hw=(64, 96))
    args = ["--quiet", "train-mde", "--dataset", "memtest", "--root", str(root), "--height", "64", "--width", "64",
            "--epochs", "1", "--batch-size", "2", "--out", str(tmp_path / "m")]
    res = CliRunner().invoke(app, [*args, "--val-split", "all"])
    assert res.exit_code == 0, res.output
    assert "1 epochs, val abs_rel" in res.output
    meta = json.loads((tmp_path / "m" / "mde_config.json").read_text())
    assert meta["epochs_done"] == 1 and meta["config"]["data"]["name"] == "memtest"
    res = CliRunner().invoke(app, [*args, "--supervision", "stereo", "--out", str(tmp_path / "s")])
    assert res.exit_code == 2 and "no right image" in res.output
    res = CliRunner().invoke(app, [*args, "--height", "70"])
    assert res.exit_code == 2 and "--height/--width" in res.output


def test_depth_prior_initialisation():
    from dsdtool.models import Monodepth2, disp_to_depth
    from dsdtool.models.train_mde import init_depth_prior

    net = Monodepth2(18).eval()
    init_depth_prior(net, 12.0, 0.1, 100.0)
    with torch.no_grad():
        net.depth.conv("dispconv", 0).conv.weight.zero_()
        depth = disp_to_depth(net(torch.rand(1, 3, 64, 64))[("disp", 0)])[1]
    torch.testing.assert_close(depth, torch.full_like(depth, 12.0), rtol=1e-4, atol=0)


def test_persistent_workers_load_the_main_process_batches_epoch_by_epoch(tmp_path):
    # augmented: a worker that missed the epoch would draw epoch 0's flips and jitter again
    from dsdtool.models.train_mde import _loader, _TrainRows

    ds = StereoWorld(4)
    epochs = {}
    for workers in (0, 1):
        cfg = cfg_for(tmp_path, workers=workers)
        loader = _loader(_TrainRows(ds, range(4), cfg, augment=True), cfg, None)
        assert loader.persistent_workers == (workers > 0)
        epochs[workers] = []
        for epoch in (0, 1, 2):
            loader.batch_sampler.epoch = epoch
            epochs[workers].append([(b["index"].tolist(), b["color_aug"]) for b in loader])
    for e0, e1 in zip(epochs[0], epochs[1], strict=True):
        assert [i for i, _ in e0] == [i for i, _ in e1]
        assert all(torch.equal(a, b) for (_, a), (_, b) in zip(e0, e1, strict=True))
    first = {i: x for e in epochs[0][:1] for idx, xs in e for i, x in zip(idx, xs, strict=True)}
    later = {i: x for e in epochs[0][1:2] for idx, xs in e for i, x in zip(idx, xs, strict=True)}
    assert any(not torch.equal(first[i], later[i]) for i in first)  # each epoch augments anew


def test_validation_reads_at_most_val_images_evenly_spread(tmp_path):
    from dsdtool.models.train_mde import validation_loader

    val = StereoWorld(10, seed=1)
    assert validation_loader(val, cfg_for(tmp_path, val_images=3, workers=0)).dataset.indices == [0, 4, 9]
    assert validation_loader(val, cfg_for(tmp_path, val_images=0, workers=0)).dataset.indices == list(range(10))
    assert validation_loader(val, cfg_for(tmp_path, val_images=50, workers=0)).dataset.indices == list(range(10))
    with pytest.raises(ConfigError, match="--val-images"):
        cfg_for(tmp_path, val_images=-1)
