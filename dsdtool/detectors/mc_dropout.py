"""MC dropout (Gal & Ghahramani, ICML 2016; the 'Drop' baseline of Poggi et al., CVPR 2020 and
Hornauer et al., ICCV 2023) on a Monodepth2 decoder over the frozen MDE encoder.

Model: :class:`~dsdtool.models.imgdec.DropoutDepthDecoder`, Monodepth2's depth decoder with
Dropout2d(p = 0.2) after every upconv, always active (mono-uncertainty / mde_ood
``DepthUncertaintyDecoder(dropout=True)``), fed the cached [stem, X1..X4]. Training: L1 to
the cached disparity X_N at each scale in ``scales`` (upsampled to full size), dropout on;
Adam 1e-4, batch 12, 20 epochs, step x0.1 after 15 (Monodepth2's schedule). ``init=mde``
starts from the MDE's own depth.pth, so the dropout model begins as the MDE.

Score (mde_ood ``drop_uct``): the per-pixel variance (unbiased, as ``torch.var``) of the
scale-0 disparity over ``passes`` stochastic passes (8), ``mean`` over the image and
``minmax-mean`` (the reference min-max normalises each map). The dropout masks of a sample
come from a generator seeded by (seed, row), so scores are deterministic and do not depend on
the batch a sample is scored in. The generator lives on the scoring device, so the masks are
drawn there (none crosses PCIe): on CPU the masks (and the scores) are the ones of a CPU
generator; on CUDA they come from a CUDA generator (Philox), so they differ from the CPU's and
the scores agree with CPU scores statistically, not to the digit, while staying deterministic
per (seed, row) on that device.

Deviation: mono-uncertainty's Drop is the whole MDE trained self-supervised with dropout;
here only the decoder is trained, on the frozen encoder, distilling the MDE's disparity (no
image pairs are in a feature cache).

Any depth network (:mod:`dsdtool.detectors.image_decoder`): taps resampled to the decoder's
pyramid, no stem skip for a non-Monodepth2 network, ``init=mde`` refused there; the target of a
cache whose prediction is not a disparity is the prediction / s (s its 99.9th percentile on the
training cache, ``fit.target_scale``), and the variance map is given back times s^2 (the
prediction's units squared).
"""

from __future__ import annotations

from dataclasses import dataclass

from dsdtool.core.errors import ConfigError
from dsdtool.detectors.flags import TRAINING_FLAGS
from dsdtool.detectors.image_decoder import (
    DECODER_INITS,
    WIDER_AGGREGATIONS,
    FeatureDecoderDetector,
    check_decoder_common,
    upsampled,
)


@dataclass(frozen=True)
class DropConfig:
    """MC dropout (Gal & Ghahramani 2016) on a Monodepth2 decoder over frozen encoder features.

    A DepthDecoder with Dropout2d(p) after every upconv (mono-uncertainty's Drop, p = 0.2),
    trained with the L1 to the cached disparity at each scale in ``scales`` (upsampled); score =
    per-pixel variance (unbiased) of the scale-0 disparity over ``passes`` stochastic passes
    (reference 8), aggregated by ``mean`` and ``minmax-mean`` (the reference normalises each
    map). ``init``: ``random`` or ``mde`` (start from the MDE's own depth.pth; a Monodepth2 MDE only).
    """

    epochs: int = 20
    batch_size: int = 12
    lr: float = 1e-4
    step_epochs: int = 15
    gamma: float = 0.1
    scales: tuple[int, ...] = (0, 1, 2, 3)
    p: float = 0.2
    passes: int = 8
    init: str = "random"
    stem: str = "auto"
    mde: str = ""
    aggregations: tuple[str, ...] = WIDER_AGGREGATIONS

    def __post_init__(self):
        check_decoder_common(self)
        if not 0.0 < self.p < 1.0:
            raise ConfigError(f"p: expected a dropout probability in (0, 1), got {self.p}")
        if self.passes < 2:
            raise ConfigError(f"passes: a variance needs at least 2 stochastic passes, got {self.passes}")
        if self.init not in DECODER_INITS:
            raise ConfigError(f"init: expected one of {', '.join(DECODER_INITS)}, got {self.init!r}")




class DropDetector(FeatureDecoderDetector):
    """MC dropout: score = mean per-pixel variance of the disparity over N dropout passes."""

    name = "drop"
    cli_flags = TRAINING_FLAGS
    config_cls = DropConfig
    score_options = ("passes", "aggregations")
    map_name = "variance"


    def _targets(self) -> tuple[str, ...]:
        return ("disp",)

    def _decoder_init(self) -> str:
        return self.cfg.init

    def _disp_target(self) -> bool:
        return True

    def _new_decoder(self, num_ch_enc):
        from dsdtool.models.imgdec import DropoutDepthDecoder

        return DropoutDepthDecoder(num_ch_enc, tuple(self.cfg.scales), p=self.cfg.p)

    def _loss(self, out, batch):
        import torch

        target = self._target(batch)
        size = target.shape[-2:]
        losses = [(upsampled(out[("disp", s)], size) - target).abs().mean() for s in self.cfg.scales]
        return torch.stack(losses).mean(), {"L1_disp": losses[self.cfg.scales.index(0)].detach()}

    def _map(self, decoder, feats, batch, rows, seed):
        import torch

        device = feats[-1].device  # the masks are drawn where the decoder runs (a per-row generator there)
        decoder.mask_generators = [torch.Generator(device=device).manual_seed(int(seed) * 1_000_003 + int(r))
                                   for r in rows]
        try:
            disps = torch.stack([self._decode(decoder, feats)[("disp", 0)][:, 0] for _ in range(self.cfg.passes)])
        finally:
            decoder.mask_generators = None
        var = disps.var(dim=0, unbiased=True)
        s = self.target_scale
        return var if s is None else var * (s * s)
