"""Image decoder (Hornauer, Holzbock & Belagiannis, ICCV 2023) and the shared plumbing of the
decoders trained on a frozen MDE encoder's cached features (``imgdec``, ``drop``, ``log``).

Image decoder: a Monodepth2-shaped decoder (:func:`dsdtool.models.imgdec.image_decoder`) gets
the frozen encoder's [stem, X1, X2, X3, X4] and reconstructs the encoder input X0 (RGB in
[0, 1], sigmoid heads); trained with the L1 to X0 at every scale in ``scales`` (upsampled
bilinearly to full size, as Monodepth2 computes its losses). Score (mde_ood
``autoencoder_uct``): per pixel the max over the RGB channels of |I - I^|, averaged over the
image (``mean``), and, as the reference does before averaging, after min-max normalising each
map over its own pixels (``minmax-mean``; a constant map gives 0). Deviations: the reference's
training code is not released; epochs and optimiser follow Monodepth2 (its released weights
are ``weights_19``, i.e. 20 epochs), and the L1 is taken on every scale.

The stem skip (Monodepth2's decoder concatenates the encoder's H/2 stage at its last
upconv): read from the cache when it stores ``stem``, otherwise recomputed from X0 with a copy
of the MDE's conv1/bn1 (:class:`~dsdtool.models.imgdec.EncoderStem`, kept with the fitted
detector so scoring needs no MDE). The MDE is found by the config's ``mde`` or the path in
the cache's ``model`` attribute, and must have the cache's sha256.

Any depth network (the cache's ``mde_family``; docs/detectors.md, "Decoders on any taps"):

- Taps that are not Monodepth2's 2x pyramid (a ViT's four taps all at 1/14, a plug-in's any
  sizes) are resampled bilinearly to the pyramid the decoder concatenates: X4 at
  ceil(H/32) x ceil(W/32), X3, X2, X1 at 2x, 4x, 8x that size (:func:`decoder_pyramid`; the
  resampling DPT's reassemble stage does before its learned convolutions); the scale-0 output
  is brought to (H, W) bilinearly where 32 ceil(H/32) differs from H. Monodepth2's taps, already
  at strides 4..32, go through untouched (bit-identical).
- The stem skip: only Monodepth2 has one. A cache of another family without ``stem`` gives the
  decoder no H/2 skip (zero channels at that concatenation, ``stem=none``); ``stem=image`` and
  ``init=mde`` need a Monodepth2 encoder / depth decoder and are refused (ConfigError) for
  another family.
- Targets: the sigmoid heads fit a disparity in (0, 1). For a cache whose ``mde_output_kind`` is
  not ``disparity`` (relative inverse depth, metric depth), the cached prediction is divided by
  a scale s, the 99.9th percentile of the training cache's prediction (as the I2I's
  ``disp_scale``), kept in ``detector.json`` (``fit.target_scale``); maps and scores are given
  back in the prediction's units (b times s, variances times s^2). Monodepth2 caches: no scale.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dsdtool.core.config import check_positive
from dsdtool.core.errors import CacheError, CheckpointError, ConfigError
from dsdtool.core.progress import bar
from dsdtool.detectors.base import Detector
from dsdtool.detectors.criteria import loss_fell
from dsdtool.detectors.flags import TRAINING_FLAGS
from dsdtool.detectors.training import CacheBatches, TrainTask, fingerprint, run_training

if TYPE_CHECKING:
    import torch

    from dsdtool.models.imgdec import EncoderStem

WIDER_AGGREGATIONS = ("mean", "minmax-mean")
STEM_SOURCES = ("auto", "cache", "image", "none")
MONODEPTH2 = "monodepth2"
DECODER_INITS = ("random", "mde")


def check_decoder_common(cfg) -> None:
    """Checks shared by the decoders trained on frozen encoder features (imgdec, drop, log)."""
    check_positive(cfg, "epochs", "batch_size", "lr", "step_epochs", "gamma")
    if not cfg.scales or any(s not in (0, 1, 2, 3) for s in cfg.scales) or len(set(cfg.scales)) != len(cfg.scales):
        raise ConfigError(f"scales: expected distinct values of 0, 1, 2, 3, got {list(cfg.scales)}")
    if 0 not in cfg.scales:
        raise ConfigError(f"scales: must include 0 (the full-resolution output is what is scored), got {list(cfg.scales)}")
    if cfg.stem not in STEM_SOURCES:
        raise ConfigError(f"stem: expected one of {', '.join(STEM_SOURCES)}, got {cfg.stem!r}")
    check_aggregations(cfg)


def check_aggregations(cfg) -> None:
    bad = [a for a in cfg.aggregations if a not in WIDER_AGGREGATIONS]
    if bad or not cfg.aggregations:
        raise ConfigError(f"aggregations: expected some of {', '.join(WIDER_AGGREGATIONS)}, got {list(cfg.aggregations)}")


@dataclass(frozen=True)
class ImgDecConfig:
    """Image decoder (Hornauer et al., ICCV 2023): reconstruct the input from frozen features.

    A Monodepth2-shaped decoder with a 3-channel sigmoid head per scale, fed the frozen
    encoder's stem and X1..X4, trained with the L1 to X0 (each scale upsampled to full size, as
    Monodepth2 does its losses). Optimiser as Monodepth2 (the paper's weights_19 = 20 epochs):
    Adam 1e-4, batch 12, step x0.1 after 15. Score: per pixel max over RGB of |I - I^|;
    ``mean`` over the image, ``minmax-mean`` = mean after min-max normalising each map (the
    reference). ``stem``: the H/2 skip from the cache (``cache``), recomputed from X0 with
    the MDE's conv1/bn1 (``image``, Monodepth2 only; needs ``mde`` or the cache's model path),
    none (``none``: zero channels at that skip) or ``auto`` (the cache's; else ``image`` for
    Monodepth2, ``none`` for another family). Taps of any network: see the module docstring.
    """

    epochs: int = 20
    batch_size: int = 12
    lr: float = 1e-4
    step_epochs: int = 15
    gamma: float = 0.1
    scales: tuple[int, ...] = (0, 1, 2, 3)
    stem: str = "auto"
    mde: str = ""
    aggregations: tuple[str, ...] = WIDER_AGGREGATIONS

    def __post_init__(self):
        check_decoder_common(self)



log = logging.getLogger(__name__)

FEATURES = ("X1", "X2", "X3", "X4")


# --- helpers shared by imgdec, post, drop, log -----------------------------------------------


def cache_family(cache) -> str:
    """The depth-network family whose taps ``cache`` holds (attribute ``mde_family``; Monodepth2 if absent)."""
    return str(cache.attrs.get("mde_family", "") or MONODEPTH2)


def decoder_pyramid(height: int, width: int) -> dict[str, tuple[int, int]]:
    """The tap sizes Monodepth2's decoder concatenates for an image of ``height`` x ``width``:
    X4 at ceil(H/32) x ceil(W/32), X3, X2, X1 at 2x, 4x, 8x that size and the stem at 16x."""
    h4, w4 = -(-int(height) // 32), -(-int(width) // 32)
    return {"stem": (16 * h4, 16 * w4), "X1": (8 * h4, 8 * w4), "X2": (4 * h4, 4 * w4), "X3": (2 * h4, 2 * w4),
            "X4": (h4, w4)}


def target_scale_of(cache) -> float | None:
    """What a sigmoid head's disparity target is divided by: None for a cache whose prediction is a
    disparity (``mde_output_kind``; Monodepth2's sigmoid disparity), else the 99.9th percentile of
    the cache's prediction (:func:`dsdtool.detectors.i2i.disp_scale_of`)."""
    from dsdtool.detectors.i2i import disp_scale_of

    if str(cache.attrs.get("mde_output_kind", "") or "disparity") == "disparity":
        return None
    return disp_scale_of(cache)


def check_map_taps(cache, names) -> None:
    """CacheError naming the tap and its shape unless every tap of ``names`` is a (C, h, w) map."""
    for name in names:
        shape = tuple(cache.shape(name))
        if len(shape) != 3 or min(shape) < 1:
            raise CacheError(f"{cache.path}: tap {name} has shape {shape}; the decoder reads (C, h, w) maps "
                             "(re-extract with taps that are maps or tokens)")


def resolve_mde(mde_path: str, cache, *, device: str = "cpu"):
    """Load the MDE that made ``cache`` (``mde_path`` or the cache's ``model`` attribute), of any
    family, with the load options the cache records (attribute ``mde_load``).

    CheckpointError when it cannot be found; CacheError when its sha256 or resolution differ
    from the cache's. Returns an MDE (dsdtool.models.mde).
    """
    from dsdtool.models import load_mde
    from dsdtool.models.mde import parse_load_record

    loaded = getattr(cache, "loaded_mde", None)  # a monitored stream's network, already in memory
    if loaded is not None:
        return loaded
    path = str(mde_path or cache.attrs.get("model", "") or "")
    if not path:
        raise CheckpointError(f"{cache.path}: records no MDE path (attribute 'model'); pass --opt mde=PATH, "
                              "the depth network that made the cache")
    if not path.startswith("py:") and not Path(path).exists():
        src = "--opt mde" if mde_path else f"the cache {cache.path} (attribute 'model')"
        raise CheckpointError(f"{path}: the depth network named by {src} is not found; pass --opt mde=PATH, "
                              "the depth network that made the cache")
    options = parse_load_record(cache.attrs.get("mde_load", ""))
    mde = load_mde(path, device=device, **options)
    sha = str(cache.attrs.get("model_sha256", ""))
    if sha and mde.sha256 != sha:
        raise CacheError(f"{cache.path}: extracted with MDE weights {sha[:12]}..., but {path} holds "
                         f"{mde.sha256[:12]}...; pass the weights that made the cache with --opt mde=PATH")
    if (mde.height, mde.width) != (cache.height, cache.width):
        raise CacheError(f"{cache.path}: resolution {cache.height}x{cache.width}, but the MDE {path} takes "
                         f"{mde.height}x{mde.width}; pass the weights that made the cache with --opt mde=PATH")
    return mde


def mde_record(mde) -> dict:
    """The MDE as a fitted detector records it: {"path", "sha256"}, a folder or file as an absolute
    path, a ``py:MODULE:FACTORY`` as given (it names a module, not a file to resolve)."""
    src = str(mde.source)
    return {"path": src if src.startswith("py:") else str(Path(src).resolve()), "sha256": mde.sha256}


def aggregate_maps(maps: torch.Tensor, aggregations) -> dict[str, np.ndarray]:
    """Per-image aggregates of maps (b, H, W): ``mean``; ``minmax-mean`` = mean of (m - min) / (max - min).

    The min-max normalisation is over each map's own pixels (mde_ood); a constant map gives 0.
    Returns aggregation -> (b,) float64.
    """
    import torch

    flat = maps.flatten(1).double()
    mean = flat.mean(1)
    out = {}
    for a in aggregations:
        if a == "mean":
            out[a] = mean.cpu().numpy()
        elif a == "minmax-mean":
            lo, hi = flat.amin(1), flat.amax(1)
            span = hi - lo
            norm = torch.where(span > 0, (mean - lo) / span.clamp_min(torch.finfo(torch.float64).tiny), torch.zeros_like(mean))
            out[a] = norm.cpu().numpy()
        else:
            raise ValueError(f"unknown aggregation {a!r}")
    return out


def upsampled(x: torch.Tensor, size) -> torch.Tensor:
    """Bilinear resize to ``size`` (a no-op at that size), as Monodepth2 upsamples its scales."""
    import torch.nn.functional as F

    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)


# --- the shared base -------------------------------------------------------------------------


class FeatureDecoderDetector(Detector):
    """A Monodepth2-shaped decoder trained on the frozen encoder's cached [stem, X1..X4].

    Subclasses give the decoder (:meth:`_new_decoder`), the training targets and loss
    (:meth:`_targets`, :meth:`_loss`) and the per-pixel map that is scored (:meth:`_map`).
    """

    has_maps = True
    mde_bound = True
    map_name = "map"
    criterion = loss_fell("loss", 0.5)

    def __init__(self, cfg=None):
        super().__init__(cfg)
        self.decoder = None
        self.stem_module: EncoderStem | None = None
        self._stem = ""

    # --- inputs ----------------------------------------------------------------------------

    @property
    def stem_source(self) -> str:
        """``cache`` (read ``stem``), ``image`` (recompute it from X0), or ``""`` (auto, not fitted yet)."""
        return self.fit_info.get("stem") or self._stem or (self.cfg.stem if self.cfg.stem != "auto" else "")

    def _extra_inputs(self) -> tuple[str, ...]:
        return ()

    def _targets(self) -> tuple[str, ...]:
        return ()

    def inputs(self) -> tuple[str, ...]:
        # before an auto fit the stem's source is open: only the layers needed either way
        stem = {"cache": ("stem",), "image": ("X0",)}.get(self.stem_source, ())
        return tuple(dict.fromkeys((*FEATURES, *stem, *self._extra_inputs())))

    def fit_inputs(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys((*self.inputs(), *self._targets())))

    def fit(self, train, cfg=None, **kwargs):
        """Fit on ``train`` (see :meth:`Detector.fit`); decides where the stem skip comes from first."""
        if cfg is not None and not isinstance(cfg, self.config_cls):
            raise ConfigError(f"{self.name}: expected a {self.config_cls.__name__}, got {type(cfg).__name__}")
        c = cfg if cfg is not None else self.cfg
        family = cache_family(train)
        if c.stem == "cache" and "stem" not in train.layers:
            fix = ("--opt stem=image (recompute it from X0 with the MDE)" if family == MONODEPTH2
                   else "--opt stem=none (no H/2 skip)")
            raise CacheError(f"{train.path}: has no layer stem (it holds {', '.join(train.layers)}); re-extract with "
                             f"--layers including stem, or pass {fix}")
        if c.stem == "image" and family != MONODEPTH2:
            raise ConfigError(f"stem=image: recomputes the H/2 skip with a Monodepth2 encoder's conv1/bn1, but {train.path} "
                              f"holds taps of a {family} network; use stem=auto or stem=none")
        if getattr(c, "init", "random") == "mde" and family != MONODEPTH2:
            raise ConfigError(f"init=mde: starts from a Monodepth2 depth decoder, but {train.path} holds taps of a "
                              f"{family} network; use init=random")
        if c.stem in ("cache", "image", "none"):
            self._stem = c.stem
        else:
            self._stem = "cache" if "stem" in train.layers else ("image" if family == MONODEPTH2 else "none")
        self.fit_info = {}
        return super().fit(train, cfg, **kwargs)

    def features(self, batch: dict) -> list[torch.Tensor]:
        """[stem, X1, X2, X3, X4] of a batch of cache tensors, resampled to :func:`decoder_pyramid`
        where their sizes differ (the stem recomputed, or zero channels, if need be)."""
        import torch

        sizes = decoder_pyramid(self.fit_info["height"], self.fit_info["width"])
        source = self.stem_source
        if source == "cache":
            stem = upsampled(batch["stem"], sizes["stem"])
        elif source == "none":
            x4 = batch["X4"]
            stem = x4.new_zeros((x4.shape[0], 0, *sizes["stem"]))
        else:
            if self.stem_module is None:
                raise CheckpointError(f"{self.name}: no stem weights; fit the detector first")
            with torch.no_grad():
                stem = self.stem_module(batch["X0"])
        return [stem, *(upsampled(batch[k], sizes[k]) for k in FEATURES)]

    def _decode(self, decoder, feats: list[torch.Tensor]) -> dict:
        """The decoder's outputs, scale 0 brought to the image size where the pyramid's differs."""
        size = (int(self.fit_info["height"]), int(self.fit_info["width"]))
        return {k: upsampled(v, size) if k[1] == 0 else v for k, v in decoder(feats).items()}

    # --- the target of the sigmoid heads ---------------------------------------------------

    def _disp_target(self) -> bool:
        """Whether the heads fit the cached prediction ``disp`` (drop; log with target=disp)."""
        return False

    @property
    def target_scale(self) -> float | None:
        """The scale the cached prediction is divided by (None: a disparity cache, no scale)."""
        s = self.fit_info.get("target_scale")
        return None if s is None else float(s)

    def _target(self, batch: dict) -> torch.Tensor:
        """The cached prediction as the sigmoid heads' target (divided by :attr:`target_scale`)."""
        s = self.target_scale
        return batch["disp"] if s is None else batch["disp"] / s

    # --- what subclasses provide -----------------------------------------------------------

    def _new_decoder(self, num_ch_enc):
        raise TypeError(f"{type(self).__name__} must define _new_decoder()")

    def _loss(self, out: dict, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        raise TypeError(f"{type(self).__name__} must define _loss()")

    def _map(self, decoder, feats: list[torch.Tensor], batch: dict, rows: np.ndarray, seed: int) -> torch.Tensor:
        raise TypeError(f"{type(self).__name__} must define _map()")

    def _decoder_init(self) -> str:
        """``random``, or ``mde`` to start from the MDE's depth decoder (drop, log: ``cfg.init``)."""
        return "random"

    def _init_from_mde(self, decoder, mde) -> None:
        """Copy the MDE's depth decoder into ``decoder`` (upconvs and the disparity heads)."""
        src = mde.net.depth
        keys = [("upconv", i, j) for i in range(4, -1, -1) for j in (0, 1)]
        keys += [("dispconv", s) for s in decoder.scales]
        for key in keys:
            if key[0] == "dispconv" and key[1] not in src.scales:
                continue
            dst, s = decoder.conv(*key), src.conv(*key)
            try:
                dst.load_state_dict(s.state_dict())
            except RuntimeError as exc:
                raise CheckpointError(f"{mde.source}: depth decoder {key} does not fit this decoder ({exc})") from None

    # --- fit -------------------------------------------------------------------------------

    def _fit(self, train, *, device, seed, quiet, work_dir, restart) -> None:
        import torch

        from dsdtool.models.imgdec import EncoderStem

        c = self.cfg
        check_map_taps(train, FEATURES)
        if self._disp_target() and (scale := target_scale_of(train)) is not None:
            self.fit_info["target_scale"] = scale
            log.info("%s: target = the cached %s / %.4g (99.9th percentile on the training cache)", self.name,
                     train.attrs.get("mde_output_kind"), scale)
        mde = None
        if self.stem_source == "image" or self._decoder_init() == "mde":
            mde = resolve_mde(c.mde, train, device="cpu")
            self.fit_info["mde"] = mde_record(mde)
        self.fit_info["stem"] = self.stem_source
        if self.stem_source == "image":
            self.stem_module = EncoderStem.from_encoder(mde.net.encoder)
            stem_ch = int(self.stem_module.conv1.out_channels)
        else:
            stem_ch = int(train.shape("stem")[0]) if self.stem_source == "cache" else 0
        num_ch_enc = [stem_ch, *(int(train.shape(k)[0]) for k in FEATURES)]
        self.fit_info["arch"] = {"num_ch_enc": num_ch_enc}
        sizes = decoder_pyramid(train.height, train.width)
        taps = (*FEATURES, "stem") if self.stem_source == "cache" else FEATURES
        resampled = {k: [list(train.shape(k)[1:]), list(sizes[k])] for k in taps if tuple(train.shape(k)[1:]) != sizes[k]}
        if resampled:  # tap -> [its size, the pyramid's] (Monodepth2's taps: none)
            self.fit_info["arch"]["resampled"] = resampled
        torch.manual_seed(seed)
        decoder = self._new_decoder(num_ch_enc)
        if self._decoder_init() == "mde":
            self._init_from_mde(decoder, mde)
        decoder.to(device)
        stem = self.stem_module.to(device).eval() if self.stem_module is not None else None
        opt = torch.optim.Adam(decoder.parameters(), lr=c.lr)
        sched = torch.optim.lr_scheduler.StepLR(opt, c.step_epochs, c.gamma)
        features = self.features
        par = self.parallel(device)
        decoder_w = par.wrap(decoder)

        def step(batch):
            with par.autocast():
                out = {k: v.float() for k, v in self._decode(decoder_w, features(batch)).items()}
                loss, logs = self._loss(out, batch)
            opt.zero_grad(set_to_none=True)
            par.step(loss, opt)
            return {"loss": loss.detach(), **logs}

        task = TrainTask(modules={"decoder": decoder}, optimizers={"opt": opt}, step=step,
                         schedulers={"step": sched}, lr_of="opt")
        batches = CacheBatches(train, self.fit_inputs(), c.batch_size, device=device, par=par)
        fp = fingerprint({"config": c, "train": train.attrs.get("fingerprint", str(train.path)), "seed": seed,
                          "stem": self.stem_source})
        self.history = run_training(task, batches, epochs=c.epochs, seed=seed, work_dir=work_dir, fp=fp,
                                    restart=restart, quiet=quiet, description=f"{self.name} decoder", device=device, par=par)
        self.decoder = decoder.cpu().eval()
        if stem is not None:
            self.stem_module = stem.cpu().eval()

    # --- score -----------------------------------------------------------------------------

    def _score(self, cache, *, device, batch_size, quiet, maps, seed) -> dict[str, np.ndarray]:
        import torch

        if self.decoder is None:
            raise CheckpointError(f"{self.name}: not fitted")
        decoder = self.decoder.to(device).eval()
        if self.stem_module is not None:
            self.stem_module.to(device).eval()
        aggs = tuple(self.cfg.aggregations)
        parts: dict[str, list[np.ndarray]] = {a: [] for a in aggs}
        writer = maps.child(self.map_name) if maps is not None else None
        try:
            with torch.no_grad(), bar(f"score {self.name}", cache.n, quiet=quiet) as b:
                for rows, data in cache.iter_batches(list(self.inputs()), batch_size):
                    batch = {k: torch.from_numpy(v).to(device) for k, v in data.items()}
                    m = self._map(decoder, self.features(batch), batch, rows, seed)
                    for a, v in aggregate_maps(m, aggs).items():
                        parts[a].append(v)
                    if writer is not None:
                        writer.write(rows, m.float().cpu().numpy())
                    b.advance(len(rows))
        finally:
            decoder.cpu()
            if self.stem_module is not None:
                self.stem_module.cpu()
        if writer is not None:
            writer.close()
        return {a: np.concatenate(v) for a, v in parts.items()}

    # --- state -----------------------------------------------------------------------------

    def _state(self) -> dict:
        if self.decoder is None:
            raise CheckpointError(f"{self.name}: nothing to save (not fitted)")
        state = {"decoder": self.decoder.state_dict()}
        if self.stem_module is not None:
            state["stem"] = self.stem_module.state_dict()
        return state

    def _load_state(self, state: dict) -> None:
        from dsdtool.models.imgdec import EncoderStem

        arch = self.fit_info.get("arch")
        if not arch:
            raise KeyError("fit.arch missing in detector.json")
        dec = self._new_decoder(arch["num_ch_enc"])
        dec.load_state_dict(state["decoder"], strict=True)
        self.decoder = dec.eval()
        if self.fit_info.get("stem") == "image":
            stem = EncoderStem(int(arch["num_ch_enc"][0]))
            stem.load_state_dict(state["stem"], strict=True)
            self.stem_module = stem.eval()


# --- the image decoder -----------------------------------------------------------------------


class ImgDecDetector(FeatureDecoderDetector):
    """Image decoder: score = mean (or min-max-normalised mean) of max_c |X0 - decoder(features)|."""

    name = "imgdec"
    cli_flags = TRAINING_FLAGS
    config_cls = ImgDecConfig
    score_options = ("aggregations",)
    map_name = "error"


    def _extra_inputs(self) -> tuple[str, ...]:
        return ("X0",)

    def _new_decoder(self, num_ch_enc):
        from dsdtool.models.imgdec import image_decoder

        return image_decoder(num_ch_enc, tuple(self.cfg.scales))

    def _loss(self, out, batch):
        import torch

        target = batch["X0"]
        size = target.shape[-2:]
        losses = [(upsampled(out[("disp", s)], size) - target).abs().mean() for s in self.cfg.scales]
        loss = torch.stack(losses).mean()
        return loss, {"L1_rgb": losses[self.cfg.scales.index(0)].detach()}

    def _map(self, decoder, feats, batch, rows, seed):
        rgb = self._decode(decoder, feats)[("disp", 0)]
        return (batch["X0"] - rgb).abs().amax(dim=1)
