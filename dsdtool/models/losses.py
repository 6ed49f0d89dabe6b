"""Losses for training the depth network: Monodepth2's photometric terms and depth-supervised ones.

Photometric (Monodepth2 ``trainer.py`` / ``layers.py``): SSIM on 3x3 reflection-padded
windows, the 0.85 SSIM + 0.15 L1 reprojection error, per-pixel minimum with the identity
(unwarped) error as auto-masking, and the edge-aware smoothness of the mean-normalised
disparity. Supervised: Eigen's scale-invariant log loss (as BTS/AdaBins scale it), berHu and
L1 on log depth, each over the valid ground-truth pixels only. Each term runs over every
decoder scale of the ResNet, or over the one full-resolution depth of a metric-depth network
(vit-dpt; 1 / depth is its disparity).
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import nn


class SSIM(nn.Module):
    """(1 - SSIM) / 2 per pixel on 3x3 windows with reflection padding, clamped to [0, 1]."""

    def __init__(self):
        super().__init__()
        self.pool = nn.AvgPool2d(3, 1)
        self.pad = nn.ReflectionPad2d(1)
        self.c1, self.c2 = 0.01**2, 0.03**2

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        x, y = self.pad(x), self.pad(y)
        mu_x, mu_y = self.pool(x), self.pool(y)
        sigma_x = self.pool(x * x) - mu_x**2
        sigma_y = self.pool(y * y) - mu_y**2
        sigma_xy = self.pool(x * y) - mu_x * mu_y
        n = (2 * mu_x * mu_y + self.c1) * (2 * sigma_xy + self.c2)
        d = (mu_x**2 + mu_y**2 + self.c1) * (sigma_x + sigma_y + self.c2)
        return torch.clamp((1 - n / d) / 2, 0, 1)


def photometric_error(pred: torch.Tensor, target: torch.Tensor, ssim: SSIM, ssim_weight: float = 0.85) -> torch.Tensor:
    """(B, 3, H, W) images -> (B, 1, H, W) error: ssim_weight * SSIM term + (1 - ssim_weight) * L1."""
    l1 = (target - pred).abs().mean(1, keepdim=True)
    return ssim_weight * ssim(pred, target).mean(1, keepdim=True) + (1 - ssim_weight) * l1


def edge_aware_smoothness(disp: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
    """Mean |grad disp| weighted by exp(-|grad img|) (Monodepth2 ``get_smooth_loss``); scalar."""
    gx = (disp[:, :, :, :-1] - disp[:, :, :, 1:]).abs()
    gy = (disp[:, :, :-1, :] - disp[:, :, 1:, :]).abs()
    ix = (img[:, :, :, :-1] - img[:, :, :, 1:]).abs().mean(1, keepdim=True)
    iy = (img[:, :, :-1, :] - img[:, :, 1:, :]).abs().mean(1, keepdim=True)
    return (gx * torch.exp(-ix)).mean() + (gy * torch.exp(-iy)).mean()


def warp_from_right(right: torch.Tensor, disp_px: torch.Tensor) -> torch.Tensor:
    """Reconstruct the left view by sampling ``right`` at x - disp_px (rectified pair).

    right: (B, 3, H, W); disp_px: (B, 1, H, W) left-image disparity in pixels of this size.
    Bilinear, border padding, pixel-centre coordinates normalised with align_corners=True.
    """
    b, _, h, w = right.shape
    xs = torch.arange(w, device=right.device, dtype=right.dtype).view(1, 1, w).expand(b, h, w)
    ys = torch.arange(h, device=right.device, dtype=right.dtype).view(1, h, 1).expand(b, h, w)
    x_src = xs - disp_px[:, 0]
    grid = torch.stack((2 * x_src / max(w - 1, 1) - 1, 2 * ys / max(h - 1, 1) - 1), dim=-1)
    return F.grid_sample(right, grid, mode="bilinear", padding_mode="border", align_corners=True)


def _valid_log_diff(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor):
    """(d, w, n, has): d = log pred - log gt per pixel (B, N) where valid, 0 elsewhere; w the valid
    mask as weights; n its count per image; has = n > 0. Masked sums, not boolean indexing: no
    per-image host synchronisation on a GPU (an image without valid pixels has weight 0)."""
    w = valid.flatten(1).to(pred.dtype)
    safe = torch.where(valid, gt, torch.ones_like(gt))  # log(0) of an invalid pixel never enters
    d = torch.where(valid, torch.log(pred) - torch.log(safe), torch.zeros_like(pred)).flatten(1)
    n = w.sum(1)
    return d, w, n, n > 0


def _mean_over_images(terms: torch.Tensor, has: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
    """The mean of the per-image ``terms`` over the images with valid pixels (0 if none)."""
    k = has.sum()
    return torch.where(k > 0, (terms * has).sum() / k.clamp_min(1), pred.sum() * 0.0)


def silog_loss(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, lam: float = 0.85) -> torch.Tensor:
    """10 * sqrt(mean d^2 - lam * (mean d)^2), d = log pred - log gt over valid pixels, per image, averaged.

    Eigen et al. 2014's scale-invariant log error; lam = 0.85 and the factor 10 as in BTS.
    pred, gt: (B, 1, H, W) depth in metres; valid: (B, 1, H, W) bool.
    """
    d, w, n, has = _valid_log_diff(pred, gt, valid)
    nn = n.clamp_min(1)
    m = (d * w).sum(1) / nn
    # mean d^2 - lam (mean d)^2 written as var(d) + (1 - lam)(mean d)^2: no float32 cancellation
    value = (((d - m[:, None]) ** 2) * w).sum(1) / nn + (1 - lam) * m**2
    return _mean_over_images(torch.sqrt(torch.clamp(value, min=1e-8)) * 10.0, has, pred)


def l1_log_loss(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean |log pred - log gt| over the valid pixels of each image, averaged over images."""
    d, w, n, has = _valid_log_diff(pred, gt, valid)
    return _mean_over_images((d.abs() * w).sum(1) / n.clamp_min(1), has, pred)


def berhu_loss(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Reverse Huber on depth (Laina et al. 2016): |e| below c, (e^2 + c^2) / 2c above, c = 0.2 max|e|."""
    e = (pred - gt)[valid].abs()
    if e.numel() == 0:
        return pred.sum() * 0.0
    c = torch.clamp(0.2 * e.max().detach(), min=1e-6)
    return torch.where(e <= c, e, (e**2 + c**2) / (2 * c)).mean()


DEPTH_LOSSES = {"silog": silog_loss, "l1_log": l1_log_loss, "berhu": berhu_loss}


def scale_depths(outputs: dict, size, cfg) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """(disparity, depth at ``size``) per scale of a network's outputs; ``cfg`` a TrainMDEConfig.

    The ResNet's sigmoid disparity of each of ``cfg.scales`` scales (upsampled, then converted in
    ``cfg``'s depth range); a metric-depth network's one full-resolution ``"depth"`` (vit-dpt),
    floored at ``cfg.min_depth`` as the ResNet's range is, with 1 / depth as its disparity.
    """
    from dsdtool.models.monodepth2 import disp_to_depth

    if "depth" in outputs:
        depth = outputs["depth"].clamp(min=cfg.min_depth)
        yield 1.0 / depth, depth
        return
    for s in range(cfg.scales):
        disp = outputs[("disp", s)]
        up = F.interpolate(disp, size=size, mode="bilinear", align_corners=False)
        yield disp, disp_to_depth(up, cfg.min_depth, cfg.max_depth)[1]


def _n_scales(outputs: dict, cfg) -> int:
    return 1 if "depth" in outputs else cfg.scales


def depth_supervised_loss(outputs: dict, batch: dict, cfg) -> torch.Tensor:
    """The ``cfg.depth_loss`` of every scale's depth against ``batch["gt"]`` (metres, 0 = none),
    averaged over scales; ``cfg`` a :class:`~dsdtool.models.train_mde.TrainMDEConfig`."""
    gt = batch["gt"]
    valid = (gt > cfg.min_depth) & (gt < cfg.max_depth)
    fn = DEPTH_LOSSES[cfg.depth_loss]
    total = 0.0
    for _, depth in scale_depths(outputs, gt.shape[-2:], cfg):
        total = total + (fn(depth, gt, valid, cfg.silog_lambda) if cfg.depth_loss == "silog" else fn(depth, gt, valid))
    return total / _n_scales(outputs, cfg)


def stereo_photometric_loss(outputs: dict, batch: dict, cfg, ssim: SSIM) -> torch.Tensor:
    """Monodepth2's stereo loss: the right image warped into the left by each scale's depth,
    auto-masked reprojection error plus edge-aware smoothness of the scale's disparity, averaged
    over scales; ``cfg`` a :class:`~dsdtool.models.train_mde.TrainMDEConfig`."""
    left, right = batch["color"], batch["right"]
    fb = (batch["fx_px"] * batch["baseline_m"]).view(-1, 1, 1, 1).to(left)
    identity = photometric_error(right, left, ssim, cfg.ssim_weight)
    if cfg.automask:
        # Monodepth2 breaks ties between identical errors with tiny noise
        identity = identity + torch.randn_like(identity) * 1e-5
    total = 0.0
    for s, (disp, depth) in enumerate(scale_depths(outputs, left.shape[-2:], cfg)):
        warped = warp_from_right(right, fb / depth)
        reproj = photometric_error(warped, left, ssim, cfg.ssim_weight)
        per_pixel = torch.cat((identity, reproj), 1).min(1)[0] if cfg.automask else reproj
        loss = per_pixel.mean()
        color_s = F.interpolate(left, size=disp.shape[-2:], mode="area") if s else left
        norm = disp / (disp.mean((2, 3), keepdim=True) + 1e-7)
        loss = loss + cfg.smoothness * edge_aware_smoothness(norm, color_s) / (2**s)
        total = total + loss
    return total / _n_scales(outputs, cfg)
