"""Self-Oracle (Stocco et al., ICSE 2020): VAE reconstruction error of the input image.

Model: :class:`~dsdtool.models.vae.MLPVAE` on X0 (the image as fed to the MDE, RGB [0, 1])
resized to ``image_height x image_width`` (80x160 as the reference). Training loss: the
per-pixel MSE (Keras ``mean_squared_error``, as the reference compiles it) plus
``kl_weight * KL / D`` (D = number of pixel values, so ``kl_weight=1`` is the usual VAE
objective with a squared error summed over pixels). The reference has **no KL term**, hence
the default ``kl_weight=0``. Score: ``||x - x^||_2`` over the flattened image (the reference's
``_distance_metrics``), with x^ decoded from z = mu so scores are deterministic (the Keras
model samples z at predict time too) and without the reference's scoring-time augmentation.
Optional: Gamma-fit thresholds of the training scores (``gamma_thresholds``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dsdtool.core.config import check_positive
from dsdtool.core.errors import CheckpointError
from dsdtool.core.progress import bar
from dsdtool.detectors.base import Detector
from dsdtool.detectors.criteria import Criterion
from dsdtool.detectors.flags import IMAGE_SIZE_FLAG, TRAINING_FLAGS, CliFlag
from dsdtool.detectors.training import CacheBatches, TrainTask, fingerprint, run_training

if TYPE_CHECKING:
    import torch

    from dsdtool.models.vae import MLPVAE


@dataclass(frozen=True)
class VAEConfig:
    """Self-Oracle (Stocco et al. 2020): MLP VAE on the downscaled image, score = ||x - x^||_2.

    Defaults are the reference's (testingautomated-usi/selforacle): 80x160x3 input, one
    512-unit hidden layer, latent 2, Adam (Keras default lr 1e-3), batch 32, 2 epochs, and
    NO KL term (kl_weight 0: the reference trains on reconstruction MSE only).
    """

    image_height: int = 80
    image_width: int = 160
    hidden: int = 512
    latent_dim: int = 2
    kl_weight: float = 0.0
    epochs: int = 2
    batch_size: int = 32
    lr: float = 1e-3

    def __post_init__(self):
        check_positive(self, "image_height", "image_width", "hidden", "latent_dim", "epochs", "batch_size", "lr")
        check_positive(self, "kl_weight", allow_zero=("kl_weight",))



GAMMA_QUANTILES = (0.68, 0.90, 0.95, 0.99, 0.999, 0.9999, 0.99999)  # selforacle utils_thresholds.py
# Trained = the reconstruction MSE (z = mu, as scored) on the training cache at most this
# fraction of the MSE of the training-mean image: a VAE that reconstructs "the mean image"
# scores how far an image is from the mean, not what it has learnt.
VAE_MEAN_IMAGE_FRACTION = 0.9


def mean_image_mse(cache, height: int, width: int, batch_size: int = 64) -> float:
    """MSE per value of the cache's X0 (resized) against its own per-pixel mean image (= mean variance)."""
    import torch

    s = s2 = None
    for _, x in cache.iter_batches("X0", batch_size):
        x = resize_images(torch.from_numpy(x), height, width).double()
        s = x.sum(0) if s is None else s + x.sum(0)
        s2 = (x * x).sum(0) if s2 is None else s2 + (x * x).sum(0)
    m = s / cache.n
    return float((s2 / cache.n - m * m).clamp_min(0).mean())


def _vae_check(det, train) -> tuple[bool, float]:
    c = det.cfg
    # the training scores the fit just computed on its device (the Gamma thresholds' input), not a
    # second pass on the CPU; a detector that did not just fit computes them here
    l2 = det.train_scores if det.train_scores is not None else det._l2(train, device="cpu", batch_size=64, quiet=True)
    mse = float(np.mean(l2 ** 2)) / (3 * c.image_height * c.image_width)
    ref = mean_image_mse(train, c.image_height, c.image_width)
    det.fit_info["train_recon_mse"], det.fit_info["mean_image_mse"] = mse, ref
    r = mse / ref if ref > 0 else float("nan")
    return bool(r <= VAE_MEAN_IMAGE_FRACTION), r


VAE_CRITERION = Criterion(
    "epochs", f"reconstruction MSE on the training cache at most {100 * VAE_MEAN_IMAGE_FRACTION:.0f} % of the "
    "training-mean image's", "recon MSE / mean-image MSE", _vae_check)


def resize_images(x: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B, C, H, W) -> (B, C, height, width), bilinear with antialiasing (a no-op at that size)."""
    import torch.nn.functional as F

    if tuple(x.shape[-2:]) == (height, width):
        return x
    return F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False, antialias=True)


def gamma_thresholds(train_scores: np.ndarray) -> dict[str, float]:
    """Self-Oracle's thresholds: quantiles of a Gamma (loc 0) fit to the training scores."""
    from scipy import stats

    shape, loc, scale = stats.gamma.fit(np.asarray(train_scores, dtype=float), floc=0)
    return {f"{q:g}": float(stats.gamma.ppf(q, shape, loc=loc, scale=scale)) for q in GAMMA_QUANTILES}


class VAEDetector(Detector):
    """Self-Oracle: score = L2 reconstruction error of the downscaled image (variant ``l2``)."""

    name = "vae"
    cli_flags = (*TRAINING_FLAGS, IMAGE_SIZE_FLAG,
                 CliFlag("--kl-weight", ("kl_weight",), "Weight of the KL term (0 = the reference, no KL).", type=float),
                 CliFlag("--latent-dim", ("latent_dim",), "Latent size.", type=int))
    config_cls = VAEConfig
    criterion = VAE_CRITERION
    mde_bound = False  # reads the image only
    score_options = ()


    def __init__(self, cfg: VAEConfig | None = None):
        super().__init__(cfg)
        self.model: MLPVAE | None = None
        self.train_scores: np.ndarray | None = None  # L2 of the training cache after this process's fit

    def inputs(self) -> tuple[str, ...]:
        return ("X0",)

    def _new_model(self) -> MLPVAE:
        from dsdtool.models.vae import MLPVAE

        c = self.cfg
        return MLPVAE((3, c.image_height, c.image_width), hidden=c.hidden, latent=c.latent_dim)

    def _fit(self, train, *, device, seed, quiet, work_dir, restart) -> None:
        import torch
        import torch.nn.functional as F

        from dsdtool.models.vae import kl_normal

        c = self.cfg
        torch.manual_seed(seed)
        model = self._new_model().to(device)
        opt = torch.optim.Adam(model.parameters(), lr=c.lr)
        n_values = 3 * c.image_height * c.image_width
        kl_w = float(c.kl_weight)
        par = self.parallel(device)
        net = par.wrap(model)
        # under DDP each sample's z-noise is the one a single process draws for it (global draw, sliced)
        noise = {"noise": par.randn_like} if par.active else {}

        def step(batch):
            x = resize_images(batch["X0"], c.image_height, c.image_width)
            with par.autocast():
                recon, mu, logvar = net(x, sample=True, **noise)
                mse = F.mse_loss(recon.float(), x)
                loss = mse
                kl = kl_normal(mu.float(), logvar.float()).mean()
                if kl_w > 0:
                    loss = mse + kl_w * kl / n_values
            opt.zero_grad(set_to_none=True)
            par.step(loss, opt)
            return {"mse": mse.detach(), "kl": kl.detach()}

        task = TrainTask(modules={"vae": model}, optimizers={"vae": opt}, step=step, lr_of="vae")
        batches = CacheBatches(train, ("X0",), c.batch_size, device=device, par=par)
        fp = fingerprint({"config": c, "train": train.attrs.get("fingerprint", str(train.path)), "seed": seed})
        self.history = run_training(task, batches, epochs=c.epochs, seed=seed, work_dir=work_dir, fp=fp,
                                    restart=restart, quiet=quiet, description="vae", device=device, par=par)
        self.model = model.cpu().eval()
        self.fit_info["kl_weight"] = kl_w
        self.train_scores = self._l2(train, device=device, batch_size=64, quiet=True)
        self.fit_info["gamma_thresholds"] = gamma_thresholds(self.train_scores)

    def _l2(self, cache, *, device, batch_size, quiet) -> np.ndarray:
        import torch

        c = self.cfg
        if self.model is None:
            raise CheckpointError(f"{self.name}: not fitted")
        model = self.model.to(device).eval()
        out = []
        with torch.no_grad(), bar("score vae", cache.n, quiet=quiet) as b:
            for rows, x in cache.iter_batches("X0", batch_size):
                x = resize_images(torch.from_numpy(x).to(device), c.image_height, c.image_width)
                recon, _, _ = model(x, sample=False)
                out.append(torch.linalg.vector_norm((x - recon).flatten(1), dim=1).double().cpu().numpy())
                b.advance(len(rows))
        model.cpu()
        return np.concatenate(out) if out else np.zeros(0)

    def _score(self, cache, *, device, batch_size, quiet, maps, seed) -> dict[str, np.ndarray]:
        return {"l2": self._l2(cache, device=device, batch_size=batch_size, quiet=quiet)}

    def _state(self) -> dict:
        if self.model is None:
            raise CheckpointError(f"{self.name}: nothing to save (not fitted)")
        return {"vae": self.model.state_dict()}

    def _load_state(self, state: dict) -> None:
        m = self._new_model()
        m.load_state_dict(state["vae"], strict=True)
        self.model = m.eval()
