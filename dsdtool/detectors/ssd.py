"""SSD (Sehwag, Chiang, Mittal, ICLR 2021): Mahalanobis distance in a self-supervised space.

Variant ``contrastive`` (the method as published, on depth as [13]/the paper's Table S2 use
it): a SimCLR encoder (:mod:`dsdtool.models.contrastive`) trained on the ID predicted
disparity maps X_N (resized to ``image_height x image_width``); its features before the
projection head are L2-normalised, then standardised with the training mean and std
(eps 1e-10, as eval_ssd.py); k-means (``clusters``, 1 by default as the reference; sklearn,
seeded) on the training features; score = min over clusters of the **squared** Mahalanobis
distance (f - mu_c)^T Sigma_c^-1 (f - mu_c). Sigma_c: Ledoit-Wolf shrinkage by default
(robust when features outnumber samples); ``covariance="empirical"`` is the reference's
biased covariance with a pseudo-inverse. A warning is logged when a cluster's covariance is
ill-conditioned or has fewer samples than dimensions.

Variant ``pooled`` (cheap, no training): the same normalisation and Mahalanobis statistics
on the MDE's own encoder features, global-average-pooled ``pooled_layers`` (X4 by default),
concatenated.
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dsdtool.compute.devices import full_precision
from dsdtool.core.config import check_positive, check_size
from dsdtool.core.errors import CheckpointError, ConfigError
from dsdtool.core.progress import bar
from dsdtool.detectors.base import Detector
from dsdtool.detectors.criteria import NO_TRAINING, Criterion, curve_ends
from dsdtool.detectors.flags import IMAGE_SIZE_FLAG, TRAINING_FLAGS, CliFlag
from dsdtool.detectors.training import CacheBatches, TrainTask, fingerprint, run_training
from dsdtool.detectors.vae import resize_images
from dsdtool.models.layers import LAYER_NAMES

if TYPE_CHECKING:
    import torch

SSD_VARIANTS = ("contrastive", "pooled")
SSD_COVARIANCES = ("ledoit_wolf", "empirical")
SSD_BACKBONES = ("resnet18", "convnet")


@dataclass(frozen=True)
class SSDConfig:
    """SSD (Sehwag et al. 2021): Mahalanobis distance in a self-supervised feature space.

    ``contrastive``: a SimCLR encoder trained on the ID predicted disparity maps (resized to
    image_height x image_width), features L2-normalised then standardised, k-means ``clusters``
    (1 as the reference), squared Mahalanobis distance to the nearest cluster with a
    Ledoit-Wolf covariance (``empirical`` = the reference's biased covariance + pinv).
    ``pooled``: the same statistics on the MDE's global-average-pooled ``pooled_layers``.
    """

    variants: tuple[str, ...] = SSD_VARIANTS
    image_height: int = 96
    image_width: int = 320
    backbone: str = "resnet18"
    width: int = 32
    proj_dim: int = 128
    temperature: float = 0.5
    epochs: int = 100
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-6
    clusters: int = 1
    covariance: str = "ledoit_wolf"
    pooled_layers: tuple[str, ...] = ("X4",)

    def __post_init__(self):
        bad = [v for v in self.variants if v not in SSD_VARIANTS]
        if bad or not self.variants:
            raise ConfigError(f"variants: expected some of {', '.join(SSD_VARIANTS)}, got {list(self.variants)}")
        check_size(self, "image_height", "image_width", 16, "the encoder downsamples 16x")
        check_positive(self, "width", "proj_dim", "temperature", "epochs", "lr", "clusters")
        check_positive(self, "weight_decay", allow_zero=("weight_decay",))
        if self.batch_size < 2:
            raise ConfigError(f"batch_size: SimCLR needs >= 2 images a batch (negatives), got {self.batch_size}")
        if self.backbone not in SSD_BACKBONES:
            raise ConfigError(f"backbone: expected one of {', '.join(SSD_BACKBONES)}, got {self.backbone!r}")
        if self.covariance not in SSD_COVARIANCES:
            raise ConfigError(f"covariance: expected one of {', '.join(SSD_COVARIANCES)}, got {self.covariance!r}")
        bad = [x for x in self.pooled_layers if x not in LAYER_NAMES[1:]]
        if bad or not self.pooled_layers:
            raise ConfigError(f"pooled_layers: expected some of X1..X4, got {list(self.pooled_layers)}")



log = logging.getLogger(__name__)

STD_EPS = 1e-10
ILL_CONDITIONED = 1e10
# Trained = NT-Xent (last 10 % of steps) at most this fraction of its chance level ln(2B - 1),
# the loss of an encoder whose views carry no information about each other.
SSD_CHANCE_FRACTION = 0.8


def _ssd_check(det, train) -> tuple[bool, float]:
    """NT-Xent over its chance level, both averaged over the last 10 % of steps. Each step logs
    its own ``chance`` (an epoch's short last batch has fewer negatives: a lower chance level);
    a log without the column (an older fit) falls back to the full batch's."""
    _, last = curve_ends(det.train_log, "nt_xent")
    _, chance = curve_ends(det.train_log, "chance")
    if not math.isfinite(chance):
        chance = math.log(2 * min(int(det.cfg.batch_size), int(train.n)) - 1)
    r = last / chance
    return bool(r <= SSD_CHANCE_FRACTION), r


SSD_CRITERION = Criterion(
    "epochs", f"SimCLR NT-Xent (last 10 % of steps) at most {100 * SSD_CHANCE_FRACTION:.0f} % of the chance "
    "level ln(2B - 1)", "NT-Xent / ln(2B - 1)", _ssd_check)


def l2_normalise(f: np.ndarray) -> np.ndarray:
    """Rows of f (n, d) divided by their L2 norm (zero rows stay zero)."""
    norm = np.linalg.norm(f, axis=1, keepdims=True)
    return f / np.maximum(norm, 1e-12)


def fit_gaussians(feats: np.ndarray, *, clusters: int = 1, covariance: str = "ledoit_wolf",
                  seed: int = 0, what: str = "ssd") -> dict[str, np.ndarray]:
    """SSD's statistics of training features (n, d): normalisation, cluster means, precisions.

    Returns float64 arrays: mean (d,), std (d,), centers (k, d), precisions (k, d, d).
    """
    from sklearn.cluster import KMeans
    from sklearn.covariance import LedoitWolf

    f = l2_normalise(np.asarray(feats, dtype=np.float64))
    mean, std = f.mean(0), f.std(0)
    f = (f - mean) / (std + STD_EPS)
    n, d = f.shape
    if clusters > n:
        raise ValueError(f"{what}: {clusters} clusters for {n} training samples")
    if clusters == 1:
        labels = np.zeros(n, dtype=int)
    else:
        labels = KMeans(n_clusters=clusters, n_init=10, random_state=seed).fit_predict(f)
    centers, precisions = [], []
    for c in range(clusters):
        x = f[labels == c]
        if x.shape[0] < d:
            log.warning("%s: cluster %d has %d samples for %d feature dims; its covariance is singular (%s)",
                        what, c, x.shape[0], d, "shrunk" if covariance == "ledoit_wolf" else "pseudo-inverse")
        mu = x.mean(0)
        if covariance == "ledoit_wolf":
            lw = LedoitWolf(assume_centered=False).fit(x)
            cov, prec = lw.covariance_, lw.precision_
        else:
            cov = np.cov(x.T, bias=True).reshape(d, d)
            prec = np.linalg.pinv(cov)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cond = np.linalg.cond(cov)
        if not np.isfinite(cond) or cond > ILL_CONDITIONED:
            log.warning("%s: cluster %d covariance is ill-conditioned (condition number %.3g)", what, c, cond)
        centers.append(mu)
        precisions.append(prec)
    return {"mean": mean, "std": std, "centers": np.stack(centers), "precisions": np.stack(precisions)}


def mahalanobis_min(feats: np.ndarray, stats: dict) -> np.ndarray:
    """min over clusters of the squared Mahalanobis distance of normalised feats (n, d) -> (n,)."""
    f = (l2_normalise(np.asarray(feats, dtype=np.float64)) - stats["mean"]) / (stats["std"] + STD_EPS)
    out = np.full(f.shape[0], np.inf)
    for mu, prec in zip(stats["centers"], stats["precisions"], strict=True):
        x = f - mu
        out = np.minimum(out, np.einsum("ij,jk,ik->i", x, prec, x))
    return out


class SSDDetector(Detector):
    """SSD: variants ``contrastive`` (SimCLR on disparity maps) and ``pooled`` (MDE features)."""

    name = "ssd"
    cli_flags = (*TRAINING_FLAGS, IMAGE_SIZE_FLAG,
                 CliFlag("--clusters", ("clusters",), "k-means clusters.", type=int),
                 CliFlag("--covariance", ("covariance",), f"Covariance: {', '.join(SSD_COVARIANCES)} (empirical = the reference's pinv)."),
                 CliFlag("--variants", ("variants",), f"Comma list of {', '.join(SSD_VARIANTS)}."),
                 CliFlag("--backbone", ("backbone",), f"Encoder: {', '.join(SSD_BACKBONES)}."))
    config_cls = SSDConfig
    criterion = SSD_CRITERION
    mde_bound = True
    score_options = ()


    def __init__(self, cfg: SSDConfig | None = None):
        super().__init__(cfg)
        self.encoder = None
        self.stats: dict[str, dict[str, np.ndarray]] = {}

    def criterion_for(self) -> Criterion:
        """The contrastive encoder's criterion; statistics only (closed form) without it."""
        return SSD_CRITERION if "contrastive" in self.cfg.variants else NO_TRAINING

    def inputs(self) -> tuple[str, ...]:
        names = []
        if "contrastive" in self.cfg.variants:
            names.append("disp")
        if "pooled" in self.cfg.variants:
            names += list(self.cfg.pooled_layers)
        return tuple(names)

    def _maps(self, disp: torch.Tensor) -> torch.Tensor:
        return resize_images(disp, self.cfg.image_height, self.cfg.image_width)

    def _fit(self, train, *, device, seed, quiet, work_dir, restart) -> None:
        import torch

        from dsdtool.models.contrastive import ProjectionHead, augment, build_encoder, nt_xent

        c = self.cfg
        if "contrastive" in c.variants:
            torch.manual_seed(seed)
            enc = build_encoder(c.backbone, c.width).to(device)
            head = ProjectionHead(enc.dim, c.proj_dim).to(device)
            params = list(enc.parameters()) + list(head.parameters())
            opt = torch.optim.Adam(params, lr=c.lr, weight_decay=c.weight_decay)
            sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=c.epochs)
            temp = float(c.temperature)
            par = self.parallel(device)
            enc_w, head_w = par.wrap(enc), par.wrap(head)

            def step(batch):
                x = self._maps(batch["disp"])
                v1, v2 = augment(x), augment(x)
                with par.autocast():
                    # under DDP the NT-Xent negatives are the other images of this rank's share
                    loss = nt_xent(head_w(enc_w(v1)).float(), head_w(enc_w(v2)).float(), temp)
                opt.zero_grad(set_to_none=True)
                par.step(loss, opt)
                # chance: the loss of views that say nothing of each other, ln(2b - 1) for this
                # step's b images (a short last batch has a lower one)
                return {"nt_xent": loss.detach(), "chance": math.log(2 * x.shape[0] - 1)}

            task = TrainTask(modules={"enc": enc, "head": head}, optimizers={"opt": opt}, step=step,
                             schedulers={"cos": sched}, lr_of="opt")
            batches = CacheBatches(train, ("disp",), c.batch_size, device=device, par=par)
            fp = fingerprint({"config": c, "train": train.attrs.get("fingerprint", str(train.path)), "seed": seed})
            self.history = run_training(task, batches, epochs=c.epochs, seed=seed, work_dir=work_dir, fp=fp,
                                        restart=restart, quiet=quiet, description="ssd simclr", device=device, par=par)
            self.encoder = enc.cpu().eval()
        feats = self._features(train, device=device, batch_size=64, quiet=quiet)
        self.stats = {v: fit_gaussians(f, clusters=c.clusters, covariance=c.covariance, seed=seed, what=f"ssd/{v}")
                      for v, f in feats.items()}
        self.fit_info["feature_dims"] = {v: int(f.shape[1]) for v, f in feats.items()}

    def _features(self, cache, *, device, batch_size, quiet) -> dict[str, np.ndarray]:
        import torch

        c = self.cfg
        names = list(self.inputs())
        out: dict[str, list[np.ndarray]] = {v: [] for v in c.variants}
        enc = self.encoder.to(device).eval() if self.encoder is not None else None
        if "contrastive" in c.variants and enc is None:
            raise CheckpointError(f"{self.name}: no contrastive encoder (not fitted)")
        # float32 whatever --amp: the Gaussians were fit on float32 features (docs/detectors.md)
        with torch.no_grad(), full_precision(device), bar("ssd features", cache.n, quiet=quiet) as b:
            for rows, data in cache.iter_batches(names, batch_size):
                if "contrastive" in c.variants:
                    x = self._maps(torch.from_numpy(data["disp"]).to(device))
                    out["contrastive"].append(enc(x).double().cpu().numpy())
                if "pooled" in c.variants:
                    out["pooled"].append(np.concatenate([data[n].mean(axis=(2, 3)) for n in c.pooled_layers], 1).astype(np.float64))
                b.advance(len(rows))
        if enc is not None:
            enc.cpu()
        return {v: np.concatenate(p) for v, p in out.items()}

    def _score(self, cache, *, device, batch_size, quiet, maps, seed) -> dict[str, np.ndarray]:
        feats = self._features(cache, device=device, batch_size=batch_size, quiet=quiet)
        return {v: mahalanobis_min(f, self.stats[v]) for v, f in feats.items()}

    def _state(self) -> dict:
        import torch

        if not self.stats:
            raise CheckpointError(f"{self.name}: nothing to save (not fitted)")
        state = {"stats": {v: {k: torch.from_numpy(np.ascontiguousarray(a)) for k, a in s.items()} for v, s in self.stats.items()}}
        if self.encoder is not None:
            state["encoder"] = self.encoder.state_dict()
        return state

    def _load_state(self, state: dict) -> None:
        from dsdtool.models.contrastive import build_encoder

        c = self.cfg
        self.stats = {v: {k: t.double().numpy() for k, t in s.items()} for v, s in state["stats"].items()}
        missing = [v for v in c.variants if v not in self.stats]
        if missing:
            raise KeyError(f"statistics of variant(s) {missing}")
        if "contrastive" in c.variants:
            enc = build_encoder(c.backbone, c.width)
            enc.load_state_dict(state["encoder"], strict=True)
            self.encoder = enc.eval()
