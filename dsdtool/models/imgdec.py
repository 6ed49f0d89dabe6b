"""Decoders on a frozen Monodepth2 encoder: the image decoder, MC dropout and the encoder stem.

All of them are :class:`~dsdtool.models.monodepth2.DepthDecoder` (Monodepth2's decoder, its
skips and state-dict layout) fed with the frozen encoder's tensors [stem, X1, X2, X3, X4]:

- :func:`image_decoder`: 3 sigmoid output channels per scale, an RGB reconstruction of the
  encoder input (Hornauer et al., ICCV 2023, ``ImageDecoder`` of jhornauer/mde_ood);
- :class:`DropoutDepthDecoder`: spatial dropout (p = 0.2) after every up-convolution, active
  at training and at test time (MC dropout, mono-uncertainty's ``DepthUncertaintyDecoder``
  with ``dropout=True``); with per-sample generators the masks of a sample depend only on
  its own generator, so scores do not depend on the batch a sample is scored in;
- :class:`EncoderStem`: relu(bn1(conv1(normalise(x)))) of a Monodepth2 encoder, the H/2 skip
  the decoder needs, for caches that do not store ``stem``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dsdtool.models.monodepth2 import MD2_MEAN, MD2_STD, DepthDecoder

DROPOUT_P = 0.2  # mono-uncertainty / mde_ood decoder.py: self.p = 0.2


def image_decoder(num_ch_enc, scales=(0, 1, 2, 3)) -> DepthDecoder:
    """Monodepth2's decoder with 3 sigmoid channels per scale: an RGB image in [0, 1]."""
    return DepthDecoder(num_ch_enc, scales, num_output_channels=3)


class EncoderStem(nn.Module):
    """The first stage of a Monodepth2 ResNet encoder: (B, 3, H, W) RGB [0, 1] -> (B, 64, H/2, W/2)."""

    def __init__(self, out_channels: int = 64):
        super().__init__()
        self.conv1 = nn.Conv2d(3, out_channels, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)

    @classmethod
    def from_encoder(cls, encoder) -> EncoderStem:
        """A copy of the conv1/bn1 weights of a :class:`~dsdtool.models.monodepth2.ResnetEncoder`."""
        res = encoder.encoder
        stem = cls(int(res.conv1.out_channels))
        stem.conv1.load_state_dict(res.conv1.state_dict())
        stem.bn1.load_state_dict(res.bn1.state_dict())
        return stem.eval()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # the encoder normalises inside (Monodepth2's (x - 0.45) / 0.225), so do we
        return F.relu(self.bn1(self.conv1((x - MD2_MEAN) / MD2_STD)))


class DropoutDepthDecoder(DepthDecoder):
    """Monodepth2's depth decoder with Dropout2d(p) after each upconv, always on (MC dropout).

    The dropout sits in forward hooks, so the state dict is exactly a DepthDecoder's (a
    released ``depth.pth`` loads into it and back). ``mask_generators``: None draws masks from
    torch's global generator (training); a list of one ``torch.Generator`` per sample of the
    batch draws each sample's channel masks from its own generator (scoring), on the generator's
    device: a generator on the output's device draws the mask there, so no mask crosses PCIe.
    A CUDA generator draws other numbers than a CPU one of the same seed (Philox, not the
    Mersenne twister), so CUDA masks differ from CPU masks; each is deterministic per seed.
    """

    def __init__(self, num_ch_enc, scales=(0, 1, 2, 3), num_output_channels: int = 1, p: float = DROPOUT_P):
        super().__init__(num_ch_enc, scales, num_output_channels)
        if not 0.0 < p < 1.0:
            raise ValueError(f"dropout p must be in (0, 1), got {p}")
        self.p = float(p)
        self.mask_generators: list[torch.Generator] | None = None
        for i in range(4, -1, -1):
            for j in (0, 1):
                self.conv("upconv", i, j).register_forward_hook(self._dropout)

    def _dropout(self, module, inputs, out: torch.Tensor) -> torch.Tensor:
        gens = self.mask_generators
        if gens is None:
            return F.dropout2d(out, self.p, training=True)
        if len(gens) != out.shape[0]:
            raise ValueError(f"{len(gens)} mask generators for a batch of {out.shape[0]}")
        c = out.shape[1]
        keep = torch.stack([torch.rand(c, generator=g, device=g.device) >= self.p for g in gens])
        mask = keep.to(device=out.device, dtype=out.dtype) / (1.0 - self.p)  # a no-op copy when g is on out's device
        return out * mask[:, :, None, None]
