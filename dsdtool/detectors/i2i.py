"""The paper's method: a pix2pix I2I maps MDE tensor X_i to the MDE's own disparity X_N.

Training (pix2pix, Isola et al. 2017, as the paper uses it): conditional GAN on pairs
(A = X_i, B = X_N) from an ID cache; G = :class:`~dsdtool.models.pix2pix.I2IGenerator`
(U-Net), D = PatchGAN on concat(A, B); loss_G = BCE(D(A, G(A)), real) + lambda * |G(A) - B|_1,
loss_D = 0.5 [BCE(D(A, B), real) + BCE(D(A, G(A)), fake)]; Adam 2e-4 (0.5, 0.999); LR
constant for ``epochs - decay_epochs`` epochs, then linear decay to 0 (pix2pix's 'linear'
policy). B is the disparity as a pix2pix image in [-1, 1]: 2 clip(d / s, 0, 1) - 1, with s the
99.9th percentile of the training cache's disparity (``disp_scale="auto"``; a Monodepth2
sigmoid disparity of a metric model spans only ~[0, 0.02], which 2d - 1 would squeeze into
tanh's saturated corner) or s = 1 (``"none"``); s is stored with the model. X0 is mapped to
[-1, 1] too; X1..X4 go through the generator's 1x1 conv + BN adapter unscaled.

Scoring (the paper's Eq. 7): U = |X_N - s (G(X_i) + 1) / 2| per pixel, in disparity units,
aggregated per image by mean (the paper's choice), median and 95th percentile: variants
``X3-mean``, ``X3-median``, ``X3-p95``.

Test mode: pix2pix's test.py keeps BatchNorm on batch statistics and dropout active unless
``--eval`` is given; that makes an image's score depend on the other images of its batch and
on the random draw. dsdtool scores in ``eval`` mode by default (running statistics, no
dropout: deterministic, batch-independent). ``test_mode="pix2pix"`` reproduces the released
behaviour with batch size 1 and dropout seeded per sample (deterministic too).
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dsdtool.core.config import apply_options, check_positive
from dsdtool.core.errors import CheckpointError, ConfigError
from dsdtool.core.progress import bar
from dsdtool.detectors.base import Detector
from dsdtool.detectors.criteria import loss_fell
from dsdtool.detectors.flags import CliFlag
from dsdtool.detectors.training import CacheBatches, TrainTask, fingerprint, run_training
from dsdtool.models.layers import LAYER_NAMES

if TYPE_CHECKING:
    import torch

    from dsdtool.models.pix2pix import I2IGenerator

I2I_AGGREGATIONS = ("mean", "median", "p95")
I2I_TEST_MODES = ("eval", "pix2pix")
I2I_DISP_SCALES = ("auto", "none")


@dataclass(frozen=True)
class I2IConfig:
    """The paper's translator (pix2pix cGAN) for one layer X_i -> X_N (disparity).

    Defaults follow pix2pix / the paper: 200 epochs (100 constant + 100 linear decay), Adam
    2e-4 beta1 0.5, lambda_L1 100, vanilla GAN, unet + basic PatchGAN, BatchNorm, dropout.
    Deviation: batch 8 (pix2pix: 1) so the BatchNorm running statistics used at scoring
    (test_mode "eval") match the training-time batch statistics. num_downs 0 = auto.
    """

    layer: str = "X3"
    epochs: int = 200
    decay_epochs: int = 100
    batch_size: int = 8
    lr: float = 2e-4
    beta1: float = 0.5
    lambda_l1: float = 100.0
    ngf: int = 64
    ndf: int = 64
    n_layers_d: int = 3
    num_downs: int = 0
    adapter_channels: int = 64
    dropout: bool = True
    test_mode: str = "eval"
    aggregations: tuple[str, ...] = I2I_AGGREGATIONS
    disp_scale: str = "auto"  # target B = 2·clip(X_N / s, 0, 1) − 1; auto: s = p99.9 of the ID disparity

    def __post_init__(self):
        if self.layer not in LAYER_NAMES:
            raise ConfigError(f"layer: expected one of {', '.join(LAYER_NAMES)}, got {self.layer!r}")
        check_positive(self, "epochs", "batch_size", "lr", "ngf", "ndf", "n_layers_d", "adapter_channels")
        check_positive(self, "decay_epochs", "lambda_l1", "num_downs", allow_zero=("decay_epochs", "lambda_l1", "num_downs"))
        if self.decay_epochs > self.epochs:
            raise ConfigError(f"decay_epochs: {self.decay_epochs} exceeds epochs {self.epochs}")
        if self.num_downs and not 2 <= self.num_downs <= 8:
            raise ConfigError(f"num_downs: expected 2..8 or 0 (auto), got {self.num_downs}")
        if not 0.0 <= self.beta1 < 1.0:
            raise ConfigError(f"beta1: expected [0, 1), got {self.beta1}")
        if self.test_mode not in I2I_TEST_MODES:
            raise ConfigError(f"test_mode: expected one of {', '.join(I2I_TEST_MODES)}, got {self.test_mode!r}")
        if self.disp_scale not in I2I_DISP_SCALES:
            raise ConfigError(f"disp_scale: expected one of {', '.join(I2I_DISP_SCALES)}, got {self.disp_scale!r}")
        bad = [a for a in self.aggregations if a not in I2I_AGGREGATIONS]
        if bad or not self.aggregations:
            raise ConfigError(f"aggregations: expected some of {', '.join(I2I_AGGREGATIONS)}, got {list(self.aggregations)}")

    @classmethod
    def from_options(cls, options: dict) -> I2IConfig:
        """The defaults with ``options`` (field -> str or value) applied; ``epochs`` given without
        ``decay_epochs`` decays over its last half (pix2pix: half constant, half linear decay)."""
        if "epochs" in options and "decay_epochs" not in options:
            epochs = apply_options(cls(decay_epochs=0), {"epochs": options["epochs"]}).epochs
            options = {**options, "decay_epochs": epochs // 2}
        return apply_options(cls(), options)



log = logging.getLogger(__name__)


def linear_decay(epochs: int, decay_epochs: int):
    """pix2pix's ``lr_policy='linear'`` as a LambdaLR factor of the 0-based epoch.

    factor = 1 - max(0, epoch + 1 - n_const) / (decay_epochs + 1), n_const = epochs - decay_epochs.
    """
    n_const = epochs - decay_epochs

    def factor(epoch: int) -> float:
        return 1.0 - max(0, epoch + 1 - n_const) / float(decay_epochs + 1)

    return factor


def disp_scale_of(cache, max_rows: int = 256) -> float:
    """The 99.9th percentile of the disparity over up to ``max_rows`` evenly spread cache rows."""
    rows = np.unique(np.linspace(0, cache.n - 1, min(cache.n, max_rows)).astype(np.int64))
    d = cache.read("disp", rows)
    s = float(np.percentile(d[np.isfinite(d)], 99.9)) if d.size else 0.0
    return s if s > 0 else 1.0


def aggregate(err: np.ndarray, aggregations) -> dict[str, np.ndarray]:
    """Per-image aggregates of per-pixel errors ``err`` (b, P): mean, median, p95 -> (b,).

    The definition, in numpy; scoring computes it on the device with :func:`aggregate_on_device`."""
    out = {}
    for a in aggregations:
        if a == "mean":
            out[a] = err.mean(axis=1, dtype=np.float64)
        elif a == "median":
            out[a] = np.median(err, axis=1)
        elif a == "p95":
            out[a] = np.percentile(err, 95.0, axis=1)
        else:
            raise ValueError(f"unknown aggregation {a!r}")
    return out


def _order_statistic(flat: torch.Tensor, k: int) -> torch.Tensor:
    """The k-th smallest (0-based) of each row of ``flat`` (b, P) -> (b,): a selection, not a sort."""
    import torch

    return torch.kthvalue(flat, k + 1, dim=1).values


def percentile_of(order_statistic, n: int, q: float):
    """numpy's ``percentile(x, 100 q)`` ('linear') of n values from their order statistics:
    ``order_statistic(k)`` the k-th smallest (0-based), any array type. The same two order
    statistics and numpy's two-sided lerp, so equal bit for bit to numpy in the same dtype
    (torch.quantile is not used: it refuses inputs over 2**24 elements, a batch of 16 at 375x1242)."""
    pos = q * (n - 1)
    lo = int(pos // 1)
    t = pos - lo
    a = order_statistic(lo)
    if t == 0.0:
        return a
    b = order_statistic(lo + 1)
    d = b - a
    return b - d * (1.0 - t) if t >= 0.5 else a + d * t


def median_of(order_statistic, n: int):
    """numpy's ``median`` of n values from their order statistics (the middle one, or the mean of the two)."""
    return order_statistic(n // 2) if n % 2 else (order_statistic(n // 2 - 1) + order_statistic(n // 2)) / 2


def aggregate_on_device(err: torch.Tensor, aggregations) -> dict[str, np.ndarray]:
    """:func:`aggregate` of ``err`` (b, P) where it lies (the GPU): only the (b,) aggregates come
    to the host, in one copy. The same dtypes as :func:`aggregate` (mean float64, median and p95
    float32) and, on CPU, the same values (median and p95 bit for bit, the mean to float64
    rounding: another summation order)."""
    import torch

    flat = err.float()
    n = int(flat.shape[1])
    cols = []
    for a in aggregations:
        if a == "mean":
            cols.append(flat.sum(dim=1, dtype=torch.float64) / n)
        elif a == "median":
            cols.append(median_of(partial(_order_statistic, flat), n).double())
        elif a == "p95":
            cols.append(percentile_of(partial(_order_statistic, flat), n, 0.95).double())
        else:
            raise ValueError(f"unknown aggregation {a!r}")
    if not cols:
        return {}
    # kthvalue orders a NaN last; numpy's median and percentile give NaN for a row holding one
    nan = torch.isnan(flat).any(dim=1, keepdim=True)
    host = torch.where(nan, torch.nan, torch.stack(cols, dim=1)).cpu().numpy()
    return {a: host[:, i] if a == "mean" else host[:, i].astype(np.float32) for i, a in enumerate(aggregations)}


class I2IDetector(Detector):
    """pix2pix I2I on one layer (``cfg.layer``); score = aggregated |X_N - I2I(X_i)|."""

    name = "i2i"
    cli_flags = (
        CliFlag("--epochs", ("epochs",), "Total epochs; given without --decay-epochs, the last half decay.", type=int),
        CliFlag("--decay-epochs", ("decay_epochs",), "Last epochs with linear LR decay.", type=int),
        CliFlag("--batch-size", ("batch_size",), "Samples per batch; under torchrun the GLOBAL batch, split evenly among the processes.", type=int),
        CliFlag("--lr", ("lr",), "Adam learning rate.", type=float),
        CliFlag("--lambda-l1", ("lambda_l1",), "Weight of the L1 term.", type=float),
        CliFlag("--num-downs", ("num_downs",), "U-Net downsamplings (0 = auto from the size; 8 = unet_256).", type=int),
        CliFlag("--test-mode", ("test_mode",), f"Scoring mode: {', '.join(I2I_TEST_MODES)} (eval: running BN stats, "
                "no dropout; pix2pix: batch stats, seeded dropout, batch 1).", "score"),
    )
    config_cls = I2IConfig
    criterion = loss_fell("L1_disp", 0.5)
    has_maps = True
    mde_bound = True
    score_options = ("test_mode", "aggregations")


    def __init__(self, cfg: I2IConfig | None = None, init_from: Path | None = None):
        super().__init__(cfg)
        self.init_from = init_from
        self.generator: I2IGenerator | None = None

    def inputs(self) -> tuple[str, ...]:
        return (self.cfg.layer, "disp")

    # --- model -----------------------------------------------------------------------------

    def _prep(self, x: torch.Tensor) -> torch.Tensor:
        # pix2pix feeds images as Normalize(0.5, 0.5) -> [-1, 1]; features go through the adapter's BN
        return x * 2.0 - 1.0 if self.cfg.layer == "X0" else x

    def _build_generator(self, arch: dict) -> I2IGenerator:
        from dsdtool.models.pix2pix import I2IGenerator

        return I2IGenerator(arch["in_channels"], tuple(arch["in_size"]), tuple(arch["out_size"]),
                            output_nc=arch["output_nc"], num_downs=arch["num_downs"], ngf=arch["ngf"],
                            adapter_channels=arch["adapter_channels"], use_dropout=arch["dropout"])

    def _arch(self, in_shape, out_size, init: dict | None) -> dict:
        cfg = self.cfg
        from dsdtool.models.pix2pix import auto_num_downs

        arch = {"in_channels": int(in_shape[0]), "in_size": [int(in_shape[1]), int(in_shape[2])],
                "out_size": [int(out_size[0]), int(out_size[1])], "output_nc": 1,
                "num_downs": cfg.num_downs or auto_num_downs(*out_size), "ngf": cfg.ngf,
                "adapter_channels": cfg.adapter_channels, "dropout": cfg.dropout, "disp_scale": 1.0}
        if init is not None:
            if arch["in_channels"] != init["input_nc"]:
                raise CheckpointError(f"{self.init_from}: generator takes {init['input_nc']} channels, {cfg.layer} has {arch['in_channels']}")
            if (init["num_downs"], init["ngf"]) != (arch["num_downs"], arch["ngf"]):
                log.info("--init-from: using the file's U-Net depth %d and ngf %d", init["num_downs"], init["ngf"])
            arch.update(num_downs=init["num_downs"], ngf=init["ngf"])
        return arch

    # --- fit -------------------------------------------------------------------------------

    def _fit(self, train, *, device, seed, quiet, work_dir, restart) -> None:
        import torch
        import torch.nn.functional as F

        from dsdtool.models.pix2pix import (
            ConditionalDiscriminator,
            init_weights,
            read_pix2pix_generator,
        )

        cfg = self.cfg
        layer = cfg.layer
        init = None
        if self.init_from is not None:
            init_sd, init = read_pix2pix_generator(self.init_from)
        arch = self._arch(train.shape(layer), (train.height, train.width), init)
        if cfg.disp_scale == "auto":
            arch["disp_scale"] = disp_scale_of(train)
            log.info("i2i %s: target B = 2 clip(X_N / %.4g, 0, 1) - 1 (99.9th percentile of the ID prediction)",
                     layer, arch["disp_scale"])
        scale = float(arch["disp_scale"])
        torch.manual_seed(seed)
        G = self._build_generator(arch)
        D = ConditionalDiscriminator(arch["in_channels"], tuple(arch["in_size"]), tuple(arch["out_size"]),
                                     ndf=cfg.ndf, n_layers=cfg.n_layers_d, adapter_channels=cfg.adapter_channels)
        init_weights(G)
        init_weights(D)
        if init is not None:
            self._load_published(G, init, init_sd)
        G.to(device)
        D.to(device)
        par = self.parallel(device)
        Gw, Dw = par.wrap(G), par.wrap(D)  # G, D themselves under DDP; the step calls these
        opt_g = torch.optim.Adam(G.parameters(), lr=cfg.lr, betas=(cfg.beta1, 0.999))
        opt_d = torch.optim.Adam(D.parameters(), lr=cfg.lr, betas=(cfg.beta1, 0.999))
        rule = linear_decay(cfg.epochs, cfg.decay_epochs)
        scheds = {"G": torch.optim.lr_scheduler.LambdaLR(opt_g, rule),
                  "D": torch.optim.lr_scheduler.LambdaLR(opt_d, rule)}
        bce = torch.nn.BCEWithLogitsLoss()
        prep, lam = self._prep, float(cfg.lambda_l1)

        def step(batch):
            a = prep(batch[layer])
            b = (batch["disp"] / scale).clamp(0.0, 1.0) * 2.0 - 1.0
            with par.autocast():
                fake = Gw(a)
            # D: real pairs -> 1, fake pairs -> 0 (fake detached: no gradient into G)
            for p in D.parameters():
                p.requires_grad_(True)
            opt_d.zero_grad(set_to_none=True)
            with par.autocast():
                pred_fake = Dw(a, fake.detach())
                pred_real = Dw(a, b)
                loss_d = 0.5 * (bce(pred_fake, torch.zeros_like(pred_fake)) + bce(pred_real, torch.ones_like(pred_real)))
            par.step(loss_d, opt_d)
            # G: fool D + lambda * L1 (D unwrapped: its frozen parameters are not DDP's to reduce)
            for p in D.parameters():
                p.requires_grad_(False)
            opt_g.zero_grad(set_to_none=True)
            with par.autocast():
                pred = D(a, fake)
                loss_gan = bce(pred, torch.ones_like(pred))
                l1 = F.l1_loss(fake.float(), b)
            par.step(loss_gan + lam * l1, opt_g)
            return {"G_GAN": loss_gan.detach(), "L1_disp": l1.detach().double() * (0.5 * scale), "D": loss_d.detach()}

        task = TrainTask(modules={"G": G, "D": D}, optimizers={"G": opt_g, "D": opt_d}, step=step,
                         schedulers=scheds, lr_of="G")
        batches = CacheBatches(train, (layer, "disp"), cfg.batch_size, device=device, par=par)
        fp = fingerprint({"config": self.cfg, "train": train.attrs.get("fingerprint", str(train.path)),
                          "seed": seed, "init_from": str(self.init_from or "")})
        self.history = run_training(task, batches, epochs=cfg.epochs, seed=seed, work_dir=work_dir, fp=fp,
                                    restart=restart, quiet=quiet, description=f"i2i {layer}", device=device, par=par)
        for p in D.parameters():
            p.requires_grad_(True)
        self.generator = G.cpu().eval()
        self.fit_info["arch"] = arch
        if self.init_from is not None:
            self.fit_info["init_from"] = str(self.init_from)

    # --- published weights -----------------------------------------------------------------

    def _load_published(self, G, init: dict, init_sd: dict) -> None:
        """Start generator ``G`` from a published pix2pix generator (``--init-from``)."""
        from dsdtool.models.pix2pix import load_unet_state

        if init["output_nc"] != 1:
            # a 3-channel (RGB) target: average the outermost up conv over its output channels,
            # which makes the generator emit the grey value of what it learnt
            init_sd = dict(init_sd)
            init_sd["model.model.3.weight"] = init_sd["model.model.3.weight"].mean(dim=1, keepdim=True)
            init_sd["model.model.3.bias"] = init_sd["model.model.3.bias"].mean().reshape(1)
        load_unet_state(G.unet, init_sd, self.init_from)

    @classmethod
    def from_pix2pix(cls, path: Path, cfg: I2IConfig | None = None) -> I2IDetector:
        """An X0 detector from a released pix2pix ``*_net_G.pth`` (unet, batch norm).

        The file's input must be 3 channels (the image); a 3-channel output is averaged to one
        (a depth map saved as a grey image). The resolution is taken from the scored cache.
        """
        from dsdtool.models.pix2pix import read_pix2pix_generator

        path = Path(path)
        sd, arch = read_pix2pix_generator(path)
        if arch["input_nc"] != 3:
            raise CheckpointError(f"{path}: generator takes {arch['input_nc']} channels; a published generator is usable for the 3-channel image X0 only")
        cfg = cfg or I2IConfig(layer="X0")
        if cfg.layer != "X0":
            raise CheckpointError(f"{path}: a published pix2pix generator maps the image (X0), not {cfg.layer}")
        det = cls(cfg)
        det.fit_info = {"source": "pix2pix", "model_dir": str(path), "published_state": True,
                        "arch": {"in_channels": 3, "in_size": None, "out_size": None,
                                 "output_nc": arch["output_nc"], "num_downs": arch["num_downs"],
                                 "ngf": arch["ngf"], "adapter_channels": cfg.adapter_channels, "dropout": True}}
        det._published_sd = sd
        return det

    def _generator_for(self, cache) -> I2IGenerator:
        from dsdtool.models.pix2pix import load_unet_state

        arch = self.fit_info["arch"]
        if arch.get("out_size") is None:  # a published file: any resolution (padded to the U-Net multiple)
            arch = {**arch, "in_size": [cache.height, cache.width], "out_size": [cache.height, cache.width]}
            G = self._build_generator(arch)
            load_unet_state(G.unet, dict(self._published_sd), Path(self.fit_info["model_dir"]))
            return G.eval()
        if self.generator is None:
            raise CheckpointError(f"{self.name}: no generator weights loaded")
        return self.generator

    # --- score -----------------------------------------------------------------------------

    def _score(self, cache, *, device, batch_size, quiet, maps, seed) -> dict[str, np.ndarray]:
        import torch

        cfg = self.cfg
        layer = cfg.layer
        G = self._generator_for(cache).to(device)
        pix2pix_mode = cfg.test_mode == "pix2pix"
        if pix2pix_mode:
            G = copy.deepcopy(G).train()  # batch statistics + dropout, on a copy (running stats untouched)
            batch_size = 1
        else:
            G.eval()
        parts: dict[str, list[np.ndarray]] = {a: [] for a in cfg.aggregations}
        writer = maps.child(layer) if maps is not None else None
        with torch.no_grad(), bar(f"score i2i {layer}", cache.n, quiet=quiet) as b:
            for rows, data in cache.iter_batches([layer, "disp"], batch_size):
                x = torch.from_numpy(data[layer]).to(device)
                disp = torch.from_numpy(data["disp"]).to(device)
                if pix2pix_mode:
                    torch.manual_seed(int(seed) * 1_000_003 + int(rows[0]))
                pred = self._to_disp(G(self._prep(x)))
                err = (disp - pred).abs()[:, 0]
                # aggregated on the device: only (b,) per variant comes back unless maps are written
                for a, v in aggregate_on_device(err.flatten(1), cfg.aggregations).items():
                    parts[a].append(v)
                if writer is not None:
                    writer.write(rows, err.float().cpu().numpy(), pred[:, 0].float().cpu().numpy())
                b.advance(len(rows))
        if writer is not None:
            writer.close()
        G.cpu()
        return {f"{layer}-{a}": np.concatenate(v) if v else np.zeros(0) for a, v in parts.items()}

    def _to_disp(self, out: torch.Tensor) -> torch.Tensor:
        """Generator output in [-1, 1] -> disparity: a 3-channel (published) output by its grey value."""
        if out.shape[1] > 1:
            out = out.mean(dim=1, keepdim=True)
        return (out + 1.0) / 2.0 * self.disp_scale

    @property
    def disp_scale(self) -> float:
        """s of the target normalisation (1.0 for models saved before it, and published files)."""
        return float((self.fit_info.get("arch") or {}).get("disp_scale", 1.0))

    def predict(self, x: torch.Tensor, *, device: str = "cpu") -> torch.Tensor:
        """The I2I disparity estimate (B, 1, H, W), in the cache's disparity units, for a batch of X_i (eval mode)."""
        import torch

        if self.generator is None:
            raise CheckpointError(f"{self.name}: no generator weights loaded")
        G = self.generator.to(device).eval()
        with torch.no_grad():
            return self._to_disp(G(self._prep(x.to(device))))

    # --- state -----------------------------------------------------------------------------

    def _state(self) -> dict:
        if self.generator is None:
            raise CheckpointError(f"{self.name}: nothing to save (not fitted)")
        return {"G": self.generator.state_dict()}

    def _load_state(self, state: dict) -> None:
        arch = self.fit_info.get("arch")
        if not arch:
            raise KeyError("fit.arch missing in detector.json")
        G = self._build_generator(arch)
        G.load_state_dict(state["G"], strict=True)
        self.generator = G.eval()
