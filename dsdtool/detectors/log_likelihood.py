"""Log-likelihood uncertainty ('Log' of Poggi et al., CVPR 2020; Kendall & Gal, NeurIPS 2017;
a baseline of Hornauer et al., ICCV 2023) on a Monodepth2 decoder over the frozen MDE encoder.

Model: Monodepth2's depth decoder with a second head per scale (``DepthDecoder(uncertainty=
True)``: mu = sigmoid disparity, and log b, raw), fed the cached [stem, X1..X4]. Loss: the
Laplacian negative log-likelihood |mu - t| / b + log b per pixel
(:func:`dsdtool.detectors.self_teaching.self_teaching_loss`) at each scale in ``scales`` (upsampled),
averaged. Target t (``target``): ``disp``, the cached MDE disparity X_N (the teacher signal
of self-teaching; default, every cache has it), or ``gt_depth``, the cache's ground truth as
sigmoid disparity (``depth_to_disp`` over Monodepth2's 0.1..100 m range, valid pixels only;
for metric MDEs). Adam 1e-4, batch 12, 20 epochs, step x0.1 after 15. ``init=mde`` starts
the decoder (not the b heads) from the MDE's depth.pth.

Score (mde_ood ``log_uct``): b = exp(log b) at scale 0 (disparity units), ``mean`` over the
image and ``minmax-mean`` (the reference min-max normalises each map).

Deviation: mono-uncertainty's Log is the whole MDE trained self-supervised with the
likelihood on the photometric error; here the decoder learns on the frozen encoder from the
target above. Unlike ``ts`` (a separate student network on the image), ``log`` reads the
MDE's own features, so it measures the MDE encoder's view of the input.

Any depth network (:mod:`dsdtool.detectors.image_decoder`): taps resampled to the decoder's
pyramid, no stem skip for a non-Monodepth2 network, ``init=mde`` refused there; with
``target=disp`` on a cache whose prediction is not a disparity, mu fits the prediction / s (s
its 99.9th percentile on the training cache, ``fit.target_scale``) and b is given back times s
(the prediction's units). ``target=gt_depth`` is the same sigmoid disparity for every family.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from dsdtool.core.errors import CacheError, ConfigError
from dsdtool.detectors.criteria import loss_fell
from dsdtool.detectors.flags import TRAINING_FLAGS
from dsdtool.detectors.image_decoder import (
    DECODER_INITS,
    WIDER_AGGREGATIONS,
    FeatureDecoderDetector,
    check_decoder_common,
    upsampled,
)
from dsdtool.detectors.self_teaching import self_teaching_loss

if TYPE_CHECKING:
    import torch

LOG_TARGETS = ("disp", "gt_depth")


@dataclass(frozen=True)
class LogConfig:
    """Log-likelihood uncertainty (Poggi et al. 2020 'Log', Kendall & Gal 2017).

    A Monodepth2 decoder over the frozen encoder features with two heads per scale, mu
    (sigmoid disparity) and log b; loss |mu - target| / b + log b (Laplacian NLL) at each scale
    in ``scales`` (upsampled). ``target``: ``disp`` (the cached MDE disparity, the self-teaching
    signal; default) or ``gt_depth`` (ground truth converted to sigmoid disparity with the MDE's
    depth range, valid pixels only). Score: b = exp(log b) at scale 0, ``mean`` and
    ``minmax-mean`` (the reference). ``init``: ``random`` or ``mde`` (the MDE's depth.pth; a
    Monodepth2 MDE only).
    """

    epochs: int = 20
    batch_size: int = 12
    lr: float = 1e-4
    step_epochs: int = 15
    gamma: float = 0.1
    scales: tuple[int, ...] = (0, 1, 2, 3)
    target: str = "disp"
    init: str = "random"
    stem: str = "auto"
    mde: str = ""
    aggregations: tuple[str, ...] = WIDER_AGGREGATIONS

    def __post_init__(self):
        check_decoder_common(self)
        if self.target not in LOG_TARGETS:
            raise ConfigError(f"target: expected one of {', '.join(LOG_TARGETS)}, got {self.target!r}")
        if self.init not in DECODER_INITS:
            raise ConfigError(f"init: expected one of {', '.join(DECODER_INITS)}, got {self.init!r}")




def gt_disparity(gt_depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(target, valid) from depth in metres (B, 1, H, W), 0 = invalid: sigmoid disparity in [0, 1]."""
    import torch

    from dsdtool.models.monodepth2 import MAX_DEPTH, MIN_DEPTH, depth_to_disp

    valid = gt_depth > 0
    t = depth_to_disp(gt_depth.clamp(MIN_DEPTH, MAX_DEPTH))
    return torch.where(valid, t, torch.zeros_like(t)), valid


def masked_laplace_nll(mu: torch.Tensor, log_b: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """|mu - t| / b + log b averaged over the ``valid`` pixels (all inputs (B, 1, H, W))."""
    import torch

    nll = (mu - target).abs() * torch.exp(-log_b) + log_b
    v = valid.to(nll.dtype)
    return (nll * v).sum() / v.sum().clamp_min(1.0)


class LogDetector(FeatureDecoderDetector):
    """Log-likelihood head: score = mean predicted Laplacian scale b over the image."""

    name = "log"
    cli_flags = TRAINING_FLAGS
    config_cls = LogConfig
    criterion = loss_fell("L1_mu", 0.5)  # its loss is a log-likelihood (may be < 0): the L1 must fall
    score_options = ("aggregations",)
    map_name = "b"


    def _targets(self) -> tuple[str, ...]:
        return (self.cfg.target,)

    def fit(self, train, cfg=None, **kwargs):
        """Fit on ``train``; CacheError if ``target=gt_depth`` and the cache has no ground truth."""
        c = cfg if isinstance(cfg, LogConfig) else self.cfg
        if c.target == "gt_depth" and not train.has_gt:
            raise CacheError(f"{train.path}: has no ground truth (gt_depth) for target=gt_depth; use target=disp "
                             "(the MDE's disparity) or a cache of a split with ground truth")
        return super().fit(train, cfg, **kwargs)

    def _decoder_init(self) -> str:
        return self.cfg.init

    def _disp_target(self) -> bool:
        return self.cfg.target == "disp"

    def _new_decoder(self, num_ch_enc):
        from dsdtool.models.monodepth2 import DepthDecoder

        return DepthDecoder(num_ch_enc, tuple(self.cfg.scales), uncertainty=True)

    def _loss(self, out, batch):
        import torch

        if self.cfg.target == "gt_depth":
            target, valid = gt_disparity(batch["gt_depth"])
        else:
            target = self._target(batch)
            valid = torch.ones_like(target, dtype=torch.bool)
        size = target.shape[-2:]
        gt = self.cfg.target == "gt_depth"
        losses = []
        for s in self.cfg.scales:
            mu, log_b = upsampled(out[("disp", s)], size), upsampled(out[("uncert", s)], size)
            losses.append(masked_laplace_nll(mu, log_b, target, valid) if gt else self_teaching_loss(mu, log_b, target))
        with torch.no_grad():
            mu0 = out[("disp", 0)]
            v = valid.to(mu0.dtype)
            l1 = ((mu0 - target).abs() * v).sum() / v.sum().clamp_min(1.0)
        return torch.stack(losses).mean(), {"L1_mu": l1.detach()}

    def _map(self, decoder, feats, batch, rows, seed):
        import torch

        b = torch.exp(self._decode(decoder, feats)[("uncert", 0)][:, 0])
        s = self.target_scale
        return b if s is None else b * s
