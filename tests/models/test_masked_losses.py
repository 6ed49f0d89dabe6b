"""train-mde's depth losses as masked sums: the per-image values of the boolean-indexed definition,
an image without valid pixels left out, and no Python branch on a tensor (a GPU would wait for
each: 2 x batch x scales times a step)."""

from __future__ import annotations

import pytest
import torch

from dsdtool.models.losses import l1_log_loss, silog_loss


def per_image(pred, gt, valid, term):
    ds = [torch.log(p[v]) - torch.log(g[v]) for p, g, v in zip(pred, gt, valid, strict=True) if v.any()]
    return torch.stack([term(d) for d in ds]).mean()


def silog_ref(d, lam=0.85):
    m = d.mean()
    return torch.sqrt(torch.clamp(((d - m) ** 2).mean() + (1 - lam) * m**2, min=1e-8)) * 10.0


@pytest.fixture
def batch():
    g = torch.Generator().manual_seed(0)
    pred, gt = torch.rand(4, 1, 16, 16, generator=g) * 50 + 1, torch.rand(4, 1, 16, 16, generator=g) * 50 + 1
    gt[:, :, :3] = 0.0  # no ground truth in the top rows
    valid = gt > 20
    valid[2] = False  # an image without ground truth
    return pred, gt, valid


def test_masked_losses_equal_the_per_image_definition(batch):
    pred, gt, valid = batch
    torch.testing.assert_close(silog_loss(pred, gt, valid), per_image(pred, gt, valid, silog_ref), rtol=1e-6, atol=0)
    torch.testing.assert_close(l1_log_loss(pred, gt, valid), per_image(pred, gt, valid, lambda d: d.abs().mean()),
                               rtol=1e-6, atol=0)
    none = torch.zeros_like(valid)
    assert float(silog_loss(pred, gt, none)) == 0.0 and float(l1_log_loss(pred, gt, none)) == 0.0


def test_masked_losses_branch_on_no_tensor(batch, monkeypatch):
    pred, gt, valid = batch
    p = pred.clone().requires_grad_(True)

    def no_branch(self):
        raise AssertionError("a Python branch on a tensor: a host sync on a GPU")

    monkeypatch.setattr(torch.Tensor, "__bool__", no_branch)
    loss = silog_loss(p, gt, valid) + l1_log_loss(p, gt, valid)
    monkeypatch.undo()
    loss.backward()
    assert torch.isfinite(p.grad).all() and float(p.grad[2].abs().sum()) == 0.0
