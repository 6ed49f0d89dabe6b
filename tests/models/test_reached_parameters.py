"""Every trainable parameter of the networks dsdtool trains gets a gradient from its outputs
(DistributedDataParallel fails at the 2nd step otherwise): what the forward never reaches is
frozen, and stays in the state dict (released weights and fitted detectors keep loading)."""

from __future__ import annotations

import pytest
import torch


def _unreached(net, outputs) -> list[str]:
    sum(v.float().mean() for v in outputs).backward()
    return [n for n, p in net.named_parameters() if p.requires_grad and p.grad is None]


def test_monodepth2_and_ts_student_reach_every_trainable_parameter():
    from dsdtool.models.monodepth2 import Monodepth2

    for net in (Monodepth2(18, scales=range(4)), Monodepth2(18, scales=(0, 1), uncertainty=True)):
        assert _unreached(net, net(torch.rand(2, 3, 64, 64)).values()) == []
        assert "encoder.encoder.fc.weight" in net.state_dict()


def test_ssd_encoders_reach_every_trainable_parameter():
    from dsdtool.models.contrastive import build_encoder

    for backbone in ("resnet18", "convnet"):
        enc = build_encoder(backbone, width=8)
        assert _unreached(enc, [enc(torch.rand(4, 1, 32, 32))]) == [], backbone


def test_vit_dpt_reaches_every_trainable_parameter():
    pytest.importorskip("transformers")
    from dsdtool.models.vit_dpt import build_vit_dpt

    torch.manual_seed(0)
    net = build_vit_dpt(height=32, width=32, patch=8, max_depth=80.0)
    assert _unreached(net, net(torch.rand(2, 3, 32, 32)).values()) == []
