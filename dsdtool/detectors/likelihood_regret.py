"""Likelihood regret (Xiao, Yan, Amit, NeurIPS 2020) on the downscaled input image.

Model: the DCGAN VAE with a 256-way categorical decoder (:mod:`dsdtool.models.vae`) on X0
resized to ``image_height x image_width``, trained as the reference (train_pixel.py): loss =
summed pixel cross-entropy / batch + beta * mean KL, Adam 3e-4, weight decay 3e-5.

Score, per test image (compute_LR.py): NLL_before = IWAE estimate with the trained encoder;
then a copy of the encoder (decoder fixed, both in eval mode: BatchNorm running statistics)
is optimised for ``steps`` Adam steps (lr ``step_lr``, betas (0.9, 0.999), weight decay
``step_weight_decay``) on the negative ELBO of that image alone; NLL_after = IWAE estimate
with the optimised copy; regret = NLL_before - NLL_after (higher = more OOD). Variant
``regret``; ``nll`` (NLL_before, the plain likelihood score LR was built to improve on) comes
for free. NLLs are in nats per image.

Batched exactly: ``parallel_images`` encoder copies are optimised at once (torch.func.vmap
over stacked parameters). In eval mode each image's loss depends on its own copy only and
Adam is elementwise, so this equals optimising the copies one by one. The random draws of
each image come from a generator seeded by (seed, row), so scores do not depend on the
batching. Deviations: the IWAE weight uses the exact log q(z|x) (the reference omits the
division by the variance in its log q); NLL_before and NLL_after use the same standard-normal
draws (common random numbers; the reference draws afresh), so the regret has no Monte-Carlo
noise of its own (K = 0 gives exactly 0); inputs are rounded to 8-bit levels, which the
reference's 8-bit images are by construction.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dsdtool.compute.devices import full_precision
from dsdtool.core.config import check_positive
from dsdtool.core.errors import CheckpointError, ConfigError
from dsdtool.core.progress import bar
from dsdtool.detectors.base import Detector
from dsdtool.detectors.criteria import Criterion, curve_ends
from dsdtool.detectors.flags import IMAGE_SIZE_FLAG, TRAINING_FLAGS, CliFlag
from dsdtool.detectors.training import CacheBatches, TrainTask, fingerprint, run_training
from dsdtool.detectors.vae import resize_images

if TYPE_CHECKING:
    import torch

    from dsdtool.models.vae import DCGANDecoder, DCGANEncoder


@dataclass(frozen=True)
class LRConfig:
    """Likelihood regret (Xiao et al. 2020): DCGAN VAE with a 256-way per-pixel decoder.

    Training defaults are the reference's (train_pixel.py: Adam 3e-4, wd 3e-5, 200 epochs,
    batch 128, nz 100, ngf 32, beta 1); the image is X0 resized to image_height x image_width
    (32x32, the reference's CIFAR setting). Score-time: ``steps`` Adam steps (lr 2e-4, wd 5e-5)
    on a copy of the encoder per image, NLL by importance weighting with
    ``importance_samples`` samples (reference: 1000 = 200 x 5) decoded ``sample_chunk`` at a time
    (memory only; the reference decodes 200 at a time).
    ``parallel_images`` images are optimised at once (independent encoder copies).
    """

    image_height: int = 32
    image_width: int = 32
    nz: int = 100
    ngf: int = 32
    epochs: int = 200
    batch_size: int = 128
    lr: float = 3e-4
    weight_decay: float = 3e-5
    beta: float = 1.0
    steps: int = 100
    step_lr: float = 2e-4
    step_weight_decay: float = 5e-5
    importance_samples: int = 1000
    sample_chunk: int = 50
    parallel_images: int = 16

    def __post_init__(self):
        short, long_ = sorted((self.image_height, self.image_width))
        k = max(short.bit_length() - 3, 0)
        if short < 8 or short & (short - 1) or long_ % (2 ** k):
            raise ConfigError(f"image_height x image_width: the short side must be a power of two >= 8 and the "
                              f"long side a multiple of short/4 (DCGAN VAE), got {self.image_height}x{self.image_width}")
        check_positive(self, "nz", "ngf", "epochs", "batch_size", "lr", "importance_samples", "sample_chunk", "parallel_images")
        check_positive(self, "weight_decay", "beta", "steps", "step_lr", "step_weight_decay",
                  allow_zero=("weight_decay", "beta", "steps", "step_weight_decay"))



log = logging.getLogger(__name__)

LOG_2PI = math.log(2.0 * math.pi)
# Trained = the training negative ELBO (an upper bound on the NLL) at least this fraction below
# the uniform model's 8-bit NLL, 3 H W ln 256 nats: a VAE near the uniform model gives
# likelihoods (and regrets) that say little about the image.
LR_MARGIN = 0.10


def uniform_nll(cfg: LRConfig) -> float:
    """NLL (nats per image) of the uniform model over 256 levels of each of the 3 H W values."""
    return 3 * cfg.image_height * cfg.image_width * math.log(256.0)


def _lr_check(det, train) -> tuple[bool, float]:
    _, recon = curve_ends(det.train_log, "recon_nats")
    _, kl = curve_ends(det.train_log, "kl")
    u = uniform_nll(det.cfg)
    det.fit_info["nelbo_nats"], det.fit_info["uniform_nll_nats"] = recon + kl, u
    below = (u - (recon + kl)) / u
    return bool(below >= LR_MARGIN), below


LR_CRITERION = Criterion(
    "epochs", f"training negative ELBO (recon + KL, last 10 % of steps) at least {100 * LR_MARGIN:.0f} % below "
    "the uniform model's 8-bit NLL (3 H W ln 256 nats)", "(uniform NLL - nELBO) / uniform NLL", _lr_check)


def iwae_nll(decoder, mu: torch.Tensor, logvar: torch.Tensor, levels: torch.Tensor, eps: torch.Tensor,
             chunk: int) -> torch.Tensor:
    """Importance-weighted NLL of one image: -log mean_s p(x, z_s) / q(z_s | x).

    mu, logvar: (nz,); levels: (nc, H, W) integers; eps: (S, nz) standard normal draws.
    Returns a 0-d tensor (nats).
    """
    import torch

    from dsdtool.models.vae import log_px_z

    std = torch.exp(0.5 * logvar)
    z = mu + eps * std
    log_pz = -0.5 * (z.pow(2) + LOG_2PI).sum(1)
    log_qz = -0.5 * (eps.pow(2) + LOG_2PI + logvar).sum(1)  # (z - mu)^2 / var = eps^2
    log_px = torch.cat([log_px_z(decoder(z[i:i + chunk]), levels.expand(min(chunk, z.shape[0] - i), *levels.shape))
                        for i in range(0, z.shape[0], chunk)])
    w = log_px + log_pz - log_qz
    return -(torch.logsumexp(w, 0) - math.log(w.shape[0]))


class LRDetector(Detector):
    """Likelihood regret with per-image encoder optimisation (variants ``regret`` and ``nll``)."""

    name = "lr"
    cli_flags = (*TRAINING_FLAGS, IMAGE_SIZE_FLAG,
                 CliFlag("--steps", ("steps",), "Encoder optimisation steps per image.", "score", int),
                 CliFlag("--step-lr", ("step_lr",), "Adam learning rate of those steps.", "score", float),
                 CliFlag("--importance-samples", ("importance_samples",), "IWAE samples per NLL.", "score", int))
    config_cls = LRConfig
    criterion = LR_CRITERION
    mde_bound = False
    score_options = ("steps", "step_lr", "step_weight_decay", "importance_samples", "sample_chunk", "parallel_images")


    def __init__(self, cfg: LRConfig | None = None):
        super().__init__(cfg)
        self.encoder: DCGANEncoder | None = None
        self.decoder: DCGANDecoder | None = None

    def inputs(self) -> tuple[str, ...]:
        return ("X0",)

    def _new(self) -> tuple[DCGANEncoder, DCGANDecoder]:
        from dsdtool.models.vae import DCGANDecoder, DCGANEncoder

        c = self.cfg
        return (DCGANEncoder(c.image_height, c.image_width, 3, c.nz, c.ngf),
                DCGANDecoder(c.image_height, c.image_width, 3, c.nz, c.ngf))

    def _images(self, x: torch.Tensor) -> torch.Tensor:
        import torch

        c = self.cfg
        # quantise as the reference's 8-bit inputs are: the decoder models 256 levels
        return torch.round(resize_images(x, c.image_height, c.image_width).clamp(0, 1) * 255.0) / 255.0

    def _fit(self, train, *, device, seed, quiet, work_dir, restart) -> None:
        import torch

        from dsdtool.models.vae import dcgan_init, kl_normal, log_px_z, to_levels

        c = self.cfg
        torch.manual_seed(seed)
        enc, dec = self._new()
        dcgan_init(enc)
        dcgan_init(dec)
        enc.to(device)
        dec.to(device)
        opt_e = torch.optim.Adam(enc.parameters(), lr=c.lr, weight_decay=c.weight_decay)
        opt_d = torch.optim.Adam(dec.parameters(), lr=c.lr, weight_decay=c.weight_decay)
        beta = float(c.beta)
        par = self.parallel(device)
        enc_w, dec_w = par.wrap(enc), par.wrap(dec)

        def step(batch):
            x = self._images(batch["X0"])
            with par.autocast():
                mu, logvar = enc_w(x)
                mu, logvar = mu.float(), logvar.float()
                z = mu + par.randn_like(mu) * torch.exp(0.5 * logvar)
                recl = -log_px_z(dec_w(z).float(), to_levels(x)).mean()
                kld = kl_normal(mu, logvar).mean()
                loss = recl + beta * kld
            opt_e.zero_grad(set_to_none=True)
            opt_d.zero_grad(set_to_none=True)
            par.step(loss, opt_e, opt_d)
            return {"recon_nats": recl.detach(), "kl": kld.detach()}

        task = TrainTask(modules={"enc": enc, "dec": dec}, optimizers={"enc": opt_e, "dec": opt_d}, step=step, lr_of="enc")
        batches = CacheBatches(train, ("X0",), c.batch_size, device=device, par=par)
        fp = fingerprint({"config": c, "train": train.attrs.get("fingerprint", str(train.path)), "seed": seed})
        self.history = run_training(task, batches, epochs=c.epochs, seed=seed, work_dir=work_dir, fp=fp,
                                    restart=restart, quiet=quiet, description="lr vae", device=device, par=par)
        self.encoder, self.decoder = enc.cpu().eval(), dec.cpu().eval()

    # --- score -----------------------------------------------------------------------------

    def regret(self, x: torch.Tensor, rows, *, seed: int = 0, device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
        """(regret, nll_before) for a batch of images x (P, 3, H, W) in [0, 1] at cache rows ``rows``.

        In float32 whatever ``--amp`` (the optimisation has no GradScaler, and a regret is the
        difference of two NLLs of about 1e3 nats, which half-precision logits would swamp)."""
        with full_precision(device):
            return self._regret(x, rows, seed=seed, device=device)

    def _regret(self, x: torch.Tensor, rows, *, seed: int, device: str) -> tuple[np.ndarray, np.ndarray]:
        import torch
        from torch.func import functional_call, vmap

        from dsdtool.models.vae import kl_normal, log_px_z, to_levels

        c = self.cfg
        if self.encoder is None or self.decoder is None:
            raise CheckpointError(f"{self.name}: not fitted")
        enc, dec = self.encoder.to(device).eval(), self.decoder.to(device).eval()
        for p in dec.parameters():
            p.requires_grad_(False)
        x = self._images(x.to(device))
        levels = to_levels(x)
        P = x.shape[0]
        gens = [torch.Generator(device=device).manual_seed(int(seed) * 1_000_003 + int(r)) for r in rows]
        S = int(c.importance_samples)

        def draws(n):
            return torch.stack([torch.randn(n, c.nz, generator=g, device=device) for g in gens])

        eps_before = draws(S)
        params = {k: v.detach() for k, v in enc.named_parameters()}
        buffers = {k: v.detach() for k, v in enc.named_buffers()}

        def enc_one(p, xi):
            mu, logvar = functional_call(enc, (p, buffers), (xi.unsqueeze(0),))
            return mu[0], logvar[0]

        with torch.no_grad():
            mu, logvar = enc(x)
            before = torch.stack([iwae_nll(dec, mu[i], logvar[i], levels[i], eps_before[i], c.sample_chunk) for i in range(P)])
        stacked = {k: v.unsqueeze(0).repeat(P, *([1] * v.ndim)).clone().requires_grad_(True) for k, v in params.items()}
        if c.steps > 0:
            opt = torch.optim.Adam(list(stacked.values()), lr=c.step_lr, betas=(0.9, 0.999), weight_decay=c.step_weight_decay)
            batched = vmap(enc_one)
            for _ in range(c.steps):
                eps = draws(1)[:, 0]
                mu_i, logvar_i = batched(stacked, x)
                z = mu_i + eps * torch.exp(0.5 * logvar_i)
                # per-image negative ELBO, summed: each copy gets its own image's gradient
                loss = (-log_px_z(dec(z), levels) + kl_normal(mu_i, logvar_i)).sum()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        with torch.no_grad():
            mu_a, logvar_a = vmap(enc_one)({k: v.detach() for k, v in stacked.items()}, x)
            # the same standard-normal draws as before (common random numbers): the regret then
            # carries no Monte-Carlo noise of its own, and K = 0 gives exactly 0
            after = torch.stack([iwae_nll(dec, mu_a[i], logvar_a[i], levels[i], eps_before[i], c.sample_chunk) for i in range(P)])
        return (before - after).double().cpu().numpy(), before.double().cpu().numpy()

    def _score(self, cache, *, device, batch_size, quiet, maps, seed) -> dict[str, np.ndarray]:
        import torch

        c = self.cfg
        regrets, nlls = [], []
        t0 = time.perf_counter()
        with bar(f"score lr (K={c.steps}, S={c.importance_samples})", cache.n, quiet=quiet) as b:
            for rows, x in cache.iter_batches("X0", c.parallel_images):
                r, nll = self.regret(torch.from_numpy(x), rows, seed=seed, device=device)
                regrets.append(r)
                nlls.append(nll)
                b.advance(len(rows))
        dt = time.perf_counter() - t0
        self.encoder.cpu()
        self.decoder.cpu()
        self.last_seconds_per_image = dt / max(cache.n, 1)
        log.info("likelihood regret: %.4f s per image (K=%d steps, %d importance samples, %d images at once, %s)",
                 self.last_seconds_per_image, c.steps, c.importance_samples, c.parallel_images, device)
        return {"regret": np.concatenate(regrets), "nll": np.concatenate(nlls)}

    def _state(self) -> dict:
        if self.encoder is None or self.decoder is None:
            raise CheckpointError(f"{self.name}: nothing to save (not fitted)")
        return {"encoder": self.encoder.state_dict(), "decoder": self.decoder.state_dict()}

    def _load_state(self, state: dict) -> None:
        enc, dec = self._new()
        enc.load_state_dict(state["encoder"], strict=True)
        dec.load_state_dict(state["decoder"], strict=True)
        self.encoder, self.decoder = enc.eval(), dec.eval()
