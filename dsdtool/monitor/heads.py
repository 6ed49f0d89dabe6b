"""Each fitted detector's score of one frame as a torch module: the part of ``dsdtool export``
that follows the network's taps.

A head takes the frame's taps (as the cache stores them: float16 values, read as float32) and
the network's prediction, and returns ``(score (1,), map (1, 1, h, w))`` of one variant. It
calls the detector's own modules and functions (its generator, encoder, decoder, ``_map``,
``_run``, ``_to_disp``, the Mahalanobis statistics it fit) and re-expresses in torch only what
the detector computes in numpy on the way out: the per-image aggregation (mean, median, 95th
percentile with numpy's linear interpolation; min-max mean), the L2 normalisation and the
squared Mahalanobis distance (in float64, as the detector). Resizes with antialiasing
(:func:`dsdtool.detectors.vae.resize_images`) become two fixed matrices built by that function
from identity images: the same linear map, as two MatMuls any runtime has.

``drop``: the dropout masks of its ``passes`` stochastic passes are drawn when the head is
built, from the generator the PyTorch path seeds for stream row ``mask_row`` (0:
``seed * 1_000_003 + 0``), in the order the decoder applies them, and kept as constants: every
frame gets those masks (the PyTorch path draws per frame). ``lr`` optimises the encoder per
image (gradient steps on each frame): no forward pass, refused (:data:`REFUSED`).
"""

from __future__ import annotations

import copy
import types

import torch
from torch import nn

from dsdtool.core.errors import ConfigError

REFUSED = {
    "lr": ("likelihood regret optimises a copy of its VAE encoder on every frame (gradient steps per image), "
           "which no single forward pass expresses; monitor it on the PyTorch path (dsdtool monitor --model DIR)"),
}
NO_MAP = (1, 1, 1, 1)  # the map output of a detector without per-pixel maps: zeros of this shape


def no_map(like: torch.Tensor) -> torch.Tensor:
    return like.new_zeros(NO_MAP)


def pixel_aggregate(err: torch.Tensor, how: str) -> torch.Tensor:
    """The i2i aggregation (:func:`dsdtool.detectors.i2i.aggregate`) of maps (b, H, W) -> (b,) float64."""
    from dsdtool.detectors.i2i import median_of, percentile_of

    flat = err.flatten(1)
    if how == "mean":
        return flat.double().mean(1)
    if how not in ("median", "p95"):
        raise ValueError(f"unknown aggregation {how!r}")
    s = torch.sort(flat, dim=1).values  # a sort, not kthvalue: what the ONNX exporters take (TopK)
    n = int(flat.shape[1])
    if how == "median":
        return median_of(lambda k: s[:, k], n).double()
    return percentile_of(lambda k: s[:, k], n, 0.95).double()


def map_aggregate(maps: torch.Tensor, how: str) -> torch.Tensor:
    """:func:`dsdtool.detectors.image_decoder.aggregate_maps` in torch: maps (b, H, W) -> (b,) float64."""
    flat = maps.flatten(1).double()
    mean = flat.mean(1)
    if how == "mean":
        return mean
    if how == "minmax-mean":
        lo, hi = flat.amin(1), flat.amax(1)
        span = hi - lo
        return torch.where(span > 0, (mean - lo) / span.clamp_min(torch.finfo(torch.float64).tiny), torch.zeros_like(mean))
    raise ValueError(f"unknown aggregation {how!r}")


class Resize(nn.Module):
    """:func:`dsdtool.detectors.vae.resize_images` from (H, W) to (h, w); ``matrices``: as
    ``Rh @ x @ Rw^T`` (for ONNX: the TorchScript-based exporter has no antialiased resize).

    The resize is linear and separable; its two matrices are that function applied to identity
    images (a no-op at the same size). They agree with it to float32 rounding (~1e-7), not bit
    for bit, so a module that need not be portable calls the function itself.
    """

    def __init__(self, src_hw: tuple[int, int], dst_hw: tuple[int, int], matrices: bool = True):
        from dsdtool.detectors.vae import resize_images

        super().__init__()
        (H, W), (h, w) = (int(v) for v in src_hw), (int(v) for v in dst_hw)
        self.same, self.matrices, self.size = (H, W) == (h, w), bool(matrices), (h, w)
        with torch.no_grad():
            # column l of eye(H) is a delta at row l: resized to (h, H) it is column l of Rh (the
            # other side kept at its size: torch's antialiased kernel treats a side of 1 differently)
            rh = resize_images(torch.eye(H)[None, None], h, H)[0, 0].contiguous()   # (h, H)
            rw = resize_images(torch.eye(W)[None, None], W, w)[0, 0].contiguous()   # (W, w): row l = Rw[:, l]
        self.register_buffer("rh", rh)
        self.register_buffer("rw", rw)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        from dsdtool.detectors.vae import resize_images

        if self.same:
            return x
        return torch.matmul(torch.matmul(self.rh, x), self.rw) if self.matrices else resize_images(x, *self.size)


def _l2_normalise(f: torch.Tensor) -> torch.Tensor:
    """:func:`dsdtool.detectors.ssd.l2_normalise` in torch."""
    return f / torch.linalg.vector_norm(f, dim=1, keepdim=True).clamp_min(1e-12)


class Mahalanobis(nn.Module):
    """:func:`dsdtool.detectors.ssd.mahalanobis_min` in torch (float64): features (b, d) -> (b,)."""

    def __init__(self, stats: dict):
        from dsdtool.detectors.ssd import STD_EPS

        super().__init__()
        for k in ("mean", "std", "centers", "precisions"):
            self.register_buffer(k, torch.as_tensor(stats[k], dtype=torch.float64).clone())
        self.eps = float(STD_EPS)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        f = (_l2_normalise(feats.double()) - self.mean) / (self.std + self.eps)
        d = [((torch.matmul(f - mu, prec)) * (f - mu)).sum(1) for mu, prec in zip(self.centers, self.precisions, strict=True)]
        return torch.stack(d, 0).amin(0)


# --- the heads: forward(taps: dict, pred: (1, 1, H, W)) -> (score (1,), map) -------------------


class I2IHead(nn.Module):
    """U = |X_N - I2I(X_i)| aggregated (the paper's Eq. 7), as :meth:`I2IDetector._score` in eval mode."""

    def __init__(self, det, variant: str, size: tuple[int, int]):
        super().__init__()
        if det.cfg.test_mode != "eval":
            raise ConfigError(f"{det.fit_info.get('model_dir', 'i2i')}: scores with test_mode={det.cfg.test_mode} "
                              "(batch statistics, dropout drawn per frame), which no fixed forward pass gives; "
                              "export scores in test_mode=eval, the default: refit without --test-mode pix2pix")
        self.det = det
        self.G = det._generator_for(types.SimpleNamespace(height=size[0], width=size[1])).eval()
        self.layer, self.how = det.cfg.layer, variant.split("-", 1)[1]

    def forward(self, taps: dict, pred: torch.Tensor):
        err = (pred - self.det._to_disp(self.G(self.det._prep(taps[self.layer])))).abs()
        return pixel_aggregate(err[:, 0], self.how), err


class VAEHead(nn.Module):
    """Self-Oracle: ||x - x^||_2 of the resized image, z = mu (:meth:`VAEDetector._l2`)."""

    def __init__(self, det, variant: str, size: tuple[int, int], portable: bool = True):
        super().__init__()
        c = det.cfg
        self.model, self.resize = det.model.eval(), Resize(size, (c.image_height, c.image_width), portable)

    def forward(self, taps: dict, pred: torch.Tensor):
        x = self.resize(taps["X0"])
        recon, _, _ = self.model(x, sample=False)
        return torch.linalg.vector_norm((x - recon).flatten(1), dim=1).double(), no_map(pred)


class SSDHead(nn.Module):
    """SSD's squared Mahalanobis distance to the nearest cluster, of one variant (:meth:`SSDDetector._score`)."""

    def __init__(self, det, variant: str, size: tuple[int, int], portable: bool = True):
        super().__init__()
        c = det.cfg
        self.variant, self.layers = variant, tuple(c.pooled_layers)
        if variant == "contrastive":
            self.encoder = det.encoder.eval()
            self.resize = Resize(size, (c.image_height, c.image_width), portable)
        self.distance = Mahalanobis(det.stats[variant])

    def forward(self, taps: dict, pred: torch.Tensor):
        if self.variant == "contrastive":
            f = self.encoder(self.resize(pred))
        else:
            f = torch.cat([taps[n].mean(dim=(2, 3)) for n in self.layers], 1)
        return self.distance(f), no_map(pred)


class TSHead(nn.Module):
    """Self-teaching: the student's mean sigma or mean sigma / mu (:meth:`TSDetector._score`,
    :func:`~dsdtool.detectors.self_teaching.sigma_scores`)."""

    def __init__(self, det, variant: str, size: tuple[int, int]):
        super().__init__()
        self.det, self.student, self.variant = det, det.student.eval(), variant
        self.s0 = min(det.cfg.scales)

    def forward(self, taps: dict, pred: torch.Tensor):
        import torch.nn.functional as F

        from dsdtool.detectors.self_teaching import sigma_scores

        x = taps["X0"]
        out = self.det._run(self.student, x)
        ls, mu = out[("uncert", self.s0)], out[("disp", self.s0)]
        if self.s0:
            ls = F.interpolate(ls, size=x.shape[-2:], mode="bilinear", align_corners=False)
            mu = F.interpolate(mu, size=x.shape[-2:], mode="bilinear", align_corners=False)
        sigma, scale = torch.exp(ls), self.det.target_scale
        score = sigma_scores(mu[:, 0], sigma[:, 0], scale)[self.variant]
        return score, sigma if scale is None else sigma * scale


class PostHead(nn.Module):
    """Post: |d(x) - flip(d(flip(x)))| of the network itself (:func:`flip_disagreement`)."""

    def __init__(self, det, variant: str, size: tuple[int, int], mde=None):
        super().__init__()
        self.mde, self.how = mde, variant

    def forward(self, taps: dict, pred: torch.Tensor):
        from dsdtool.detectors.flip_disagreement import flip_disagreement

        u = flip_disagreement(self.mde, taps["X0"])
        return map_aggregate(u, self.how), u[:, None]


class DecoderHead(nn.Module):
    """imgdec, log, drop: the decoder on the frozen taps, the detector's own ``_map``, aggregated."""

    def __init__(self, det, variant: str, size: tuple[int, int]):
        super().__init__()
        self.det, self.how = det, variant
        self.decoder = det.decoder.eval()
        self.stem = det.stem_module.eval() if det.stem_module is not None else None

    def forward(self, taps: dict, pred: torch.Tensor):
        m = self.det._map(self.decoder, self.det.features(taps), taps, [0], 0)
        return map_aggregate(m, self.how), m[:, None]


class FixedDropout(nn.Module):
    """MC dropout with its masks fixed: Dropout2d's channel masks of ``passes`` passes drawn once.

    ``draw(example)`` runs the decoder once per pass to learn the order and sizes of its dropout
    calls, then draws every mask from ``torch.Generator().manual_seed(seed)`` in that order, as
    :class:`dsdtool.models.imgdec.DropoutDepthDecoder` draws them for a frame of that seed.
    """

    def __init__(self, decoder, p: float):
        from dsdtool.models.monodepth2 import DepthDecoder

        super().__init__()
        self.decoder = DepthDecoder(decoder.num_ch_enc, decoder.scales, decoder.num_output_channels)
        self.decoder.load_state_dict(decoder.state_dict())  # the same state dict (DropoutDepthDecoder's docstring)
        self.decoder.eval()
        self.p, self.calls, self._k, self._record = float(p), [], 0, False
        for i in range(4, -1, -1):
            for j in (0, 1):
                self.decoder.conv("upconv", i, j).register_forward_hook(self._hook)
        self.scales, self.mask_generators = self.decoder.scales, None

    def _hook(self, module, inputs, out):
        if self._record:
            self.calls.append(int(out.shape[1]))
            return None
        mask = getattr(self, f"mask{self._k}")
        self._k += 1
        return out * mask[None, :, None, None].to(out.dtype)

    def draw(self, run, seed: int) -> None:
        """``run()`` makes every pass once (recording); then the masks are drawn and kept as buffers."""
        self._record = True
        try:
            with torch.no_grad():
                run()
        finally:
            self._record = False
        g = torch.Generator().manual_seed(int(seed))
        for k, c in enumerate(self.calls):
            keep = torch.rand(c, generator=g) >= self.p
            self.register_buffer(f"mask{k}", keep.to(torch.float32) / (1.0 - self.p))

    def reset(self) -> None:
        self._k = 0

    def forward(self, feats):
        return self.decoder(feats)


class DropHead(DecoderHead):
    """MC dropout: the variance over ``passes`` passes with the fixed masks of :class:`FixedDropout`."""

    def __init__(self, det, variant: str, size: tuple[int, int], example: dict, seed: int = 0, mask_row: int = 0):
        super().__init__(det, variant, size)
        self.decoder = FixedDropout(det.decoder, det.cfg.p)
        self.mask_seed = int(seed) * 1_000_003 + int(mask_row)  # as DropDetector._map seeds a row
        self.decoder.draw(lambda: self.det._map(self.decoder, self.det.features(example), example, [0], 0), self.mask_seed)

    def forward(self, taps: dict, pred: torch.Tensor):
        self.decoder.reset()
        return super().forward(taps, pred)


HEADS = {"i2i": I2IHead, "vae": VAEHead, "ssd": SSDHead, "ts": TSHead, "post": PostHead, "imgdec": DecoderHead,
         "log": DecoderHead, "drop": DropHead}


def build_head(det, variant: str, size: tuple[int, int], *, mde, example: dict, seed: int = 0,
               portable: bool = True) -> nn.Module:
    """The head of fitted detector ``det`` for ``variant`` at the network's input ``size``; ConfigError for lr.

    ``portable``: only operators every ONNX exporter translates (:class:`Resize`)."""
    name = det.name
    if name in REFUSED:
        raise ConfigError(f"--detector {name}: cannot be exported: {REFUSED[name]}")
    if name not in HEADS:
        raise ConfigError(f"--detector {name}: no export for this detector (exportable: {', '.join(HEADS)})")
    det = copy.copy(det)  # the head holds the detector's modules; its own attributes stay as loaded
    if name == "post":
        return PostHead(det, variant, size, mde=mde)
    if name == "drop":
        return DropHead(det, variant, size, example, seed=seed)
    if name in ("vae", "ssd"):
        return HEADS[name](det, variant, size, portable)
    return HEADS[name](det, variant, size)
