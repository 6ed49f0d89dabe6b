"""SimCLR pieces for the SSD baseline: encoders of 1-channel maps, projection head, NT-Xent.

Encoders map (B, 1, H, W) disparity maps to (B, D) features (the "encoder output before the
projection head" SSD scores with):
- ``resnet18``: the torchvision-layout ResNet-18 of :mod:`dsdtool.models.resnet` (the map is
  repeated to its 3 input channels), global-average-pooled layer4, D = 512;
- ``convnet``: 4 stages of two 3x3 conv-BN-ReLU (the first with stride 2), widths
  ``width * (1, 2, 4, 8)``, global-average-pooled, D = 8 * width (cheap, for small maps).

Augmentations (:func:`augment`, batched on the device, per-sample random): random resized
crop (area 35-100 %, aspect 3/4-4/3 of the map's), horizontal flip, a random gain (0.8-1.2)
and Gaussian noise (sigma 0.02): SimCLR's geometric set plus photometric ones that make
sense for disparity (no colour jitter on a 1-channel map).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from dsdtool.models.resnet import ResNet


class ConvNetEncoder(nn.Module):
    """(B, in_ch, H, W) -> (B, 8 * width)."""

    def __init__(self, in_ch: int = 1, width: int = 32):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_ch
        for m in (1, 2, 4, 8):
            out = width * m
            layers += [nn.Conv2d(c, out, 3, 2, 1, bias=False), nn.BatchNorm2d(out), nn.ReLU(inplace=True),
                       nn.Conv2d(out, out, 3, 1, 1, bias=False), nn.BatchNorm2d(out), nn.ReLU(inplace=True)]
            c = out
        self.body = nn.Sequential(*layers)
        self.dim = c

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x).mean(dim=(2, 3))


class ResNet18Encoder(nn.Module):
    """(B, 1, H, W) -> (B, 512): ResNet-18 stages, the map repeated to 3 channels."""

    def __init__(self):
        super().__init__()
        self.net = ResNet(18).freeze_classifier()  # the forward reads the stages only
        self.dim = 512

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.stages(x.expand(-1, 3, -1, -1))[-1].mean(dim=(2, 3))


def build_encoder(backbone: str, width: int = 32) -> nn.Module:
    """The SSD feature encoder by name (``resnet18`` or ``convnet``)."""
    if backbone == "resnet18":
        return ResNet18Encoder()
    if backbone == "convnet":
        return ConvNetEncoder(1, width)
    raise ValueError(f"unknown backbone {backbone!r}")


class ProjectionHead(nn.Module):
    """SimCLR's MLP head: Linear(D, D) ReLU Linear(D, proj_dim)."""

    def __init__(self, dim: int, proj_dim: int = 128):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, proj_dim))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h)


def nt_xent(z1: torch.Tensor, z2: torch.Tensor, temperature: float = 0.5) -> torch.Tensor:
    """SimCLR's NT-Xent loss of two views (B, P) each: mean over the 2B anchors.

    In float32 whatever autocast is on around it: bf16's 8-bit mantissa would round the cosine
    logits in [-1/t, 1/t] to steps of about 0.01."""
    b = z1.shape[0]
    with torch.autocast(device_type=z1.device.type, enabled=False):
        z = F.normalize(torch.cat([z1, z2], 0).float(), dim=1)
        sim = z @ z.t() / temperature
        sim.fill_diagonal_(float("-inf"))
        target = torch.cat([torch.arange(b, 2 * b, device=z.device), torch.arange(0, b, device=z.device)])
        return F.cross_entropy(sim, target)


def augment(x: torch.Tensor, *, scale=(0.35, 1.0), ratio=(3 / 4, 4 / 3), gain=(0.8, 1.2),
            noise: float = 0.02) -> torch.Tensor:
    """One random view of each map in x (B, 1, H, W); uses the global torch RNG (seeded per epoch)."""
    b, _, h, w = x.shape
    dev = x.device
    area = torch.empty(b, device=dev).uniform_(*scale)
    logr = torch.empty(b, device=dev).uniform_(math.log(ratio[0]), math.log(ratio[1]))
    r = torch.exp(logr)
    sx = torch.sqrt(area * r).clamp(max=1.0)  # crop width / map width
    sy = torch.sqrt(area / r).clamp(max=1.0)
    tx = (torch.rand(b, device=dev) * 2 - 1) * (1 - sx)
    ty = (torch.rand(b, device=dev) * 2 - 1) * (1 - sy)
    flip = torch.where(torch.rand(b, device=dev) < 0.5, -1.0, 1.0)
    theta = torch.zeros(b, 2, 3, device=dev)
    theta[:, 0, 0] = sx * flip
    theta[:, 0, 2] = tx
    theta[:, 1, 1] = sy
    theta[:, 1, 2] = ty
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
    g = torch.empty(b, 1, 1, 1, device=dev).uniform_(*gain)
    return out * g + noise * torch.randn_like(out)
