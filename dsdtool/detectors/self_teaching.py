"""Self-teaching uncertainty (Poggi et al., CVPR 2020): a student that predicts its own sigma.

Student: the Monodepth2 architecture (ResNet-18 encoder + depth decoder,
:class:`dsdtool.models.monodepth2.Monodepth2` with ``uncertainty=True``: one extra 3x3
``uncertconv`` head per scale, no activation, read as log sigma as mono-uncertainty's
``--log`` variants do). Input X0 at the cache resolution; teacher d_T = the cached MDE
disparity X_N. Loss (the paper's self-teaching loss) per scale s in ``scales``, with mu_s and
log sigma_s bilinearly upsampled to full resolution as Monodepth2 does for its losses:
mean(|mu - d_T| * exp(-log sigma) + log sigma), averaged over the scales. Adam 1e-4, batch 12,
20 epochs, LR x0.1 after 15 (Monodepth2's schedule). The student starts from random weights
(no ImageNet weights are available offline; the paper's used them).

Scores (:func:`sigma_scores`, at scale 0, over every pixel of the image): ``sigma-mean``, the
mean sigma (= exp(log sigma), disparity units); ``sigma-rel``, the mean of sigma / max(mu,
:data:`MU_EPS`), the student's relative uncertainty (no unit). sigma-mean follows the level of
the student's predicted disparity and falls where a shift shrinks it as a whole
(docs/detectors.md, "The unit trap"); sigma-rel does not move under a global scale of the
student's output. ``--maps`` writes the sigma maps. mono-uncertainty min-max normalises each map
for its sparsification plots; that would erase the between-image level OOD detection needs, so
the raw sigma is used.

Any depth network: the student is always this ResNet-18 Monodepth2 (not a student of the MDE's
own family), since it reads only X0. At a cache size the ResNet cannot take (not multiples of
32 or under 64 px, e.g. a ViT's multiples of 14) the image is padded (replicate, bottom and
right) to :func:`student_size` and every output cropped back to (H, W) (scales s > 0 upsampled
to the padded size first); Monodepth2 sizes run unpadded. The teacher of a cache whose
prediction is not a disparity (``mde_output_kind``) is the prediction / s, s its 99.9th
percentile on the training cache (``fit.target_scale``), so the sigmoid mu can fit it; sigma is
given back times s (the prediction's units). Monodepth2 caches: no scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dsdtool.core.config import check_positive
from dsdtool.core.errors import CheckpointError, ConfigError
from dsdtool.core.progress import bar
from dsdtool.detectors.base import Detector
from dsdtool.detectors.criteria import Criterion
from dsdtool.detectors.flags import TRAINING_FLAGS
from dsdtool.detectors.image_decoder import target_scale_of
from dsdtool.detectors.training import (
    CacheBatches,
    TrainTask,
    epoch_seed,
    fingerprint,
    run_training,
)

if TYPE_CHECKING:
    import torch


TS_SIGMA_INITS = ("first_batch", "default")
# Trained = sigma follows the student's error on the training cache: per-image mean sigma and
# mean |mu - d_T| rank-correlated (Spearman) at least this much, and mean sigma within a factor
# TS_SIGMA_RATIO of the mean error.
TS_MIN_SPEARMAN = 0.3
TS_SIGMA_RATIO = 2.0
STUDENT_MULTIPLE, STUDENT_MIN = 32, 64  # what the ResNet-18 student takes
# sigma-rel's floor under mu, in the student's own units (its sigmoid disparity in (0, 1); a teacher that
# is not a disparity divided by fit.target_scale): 1e-3 of the sigmoid's range, far below the ID disparities
# (the demo's ~0.016), so only pixels at the far end of the range (Monodepth2's 0.1..100 m: beyond ~50 m) are
# floored, and a few of them cannot outweigh the image. sigma-rel is scale-free while mu stays above it.
MU_EPS = 1e-3


def student_size(height: int, width: int) -> tuple[int, int]:
    """The size the student runs at: (height, width) rounded up to a multiple of 32, at least 64."""
    return tuple(max(STUDENT_MIN, -(-int(v) // STUDENT_MULTIPLE) * STUDENT_MULTIPLE) for v in (height, width))


def _ts_check(det, train) -> tuple[bool, float]:
    rho, ratio = det.fit_info.get("sigma_error_spearman"), det.fit_info.get("sigma_over_error")
    if rho is None or ratio is None:
        return False, float("nan")
    return bool(rho >= TS_MIN_SPEARMAN and 1 / TS_SIGMA_RATIO <= ratio <= TS_SIGMA_RATIO), float(rho)


TS_CRITERION = Criterion(
    "epochs", f"per-image mean sigma and the student's mean |mu - d_T| on the training cache: Spearman >= "
    f"{TS_MIN_SPEARMAN:g} and mean sigma within x{TS_SIGMA_RATIO:g} of the mean error",
    "Spearman(sigma, error)", _ts_check)


@dataclass(frozen=True)
class TSConfig:
    """Self-teaching (Poggi et al. 2020): a Monodepth2 student with a log-sigma head.

    Trained on the teacher's disparity (the cached X_N) from X0 with
    L = |mu - d_T| / sigma + log sigma at each decoder scale in ``scales`` (upsampled to the
    full resolution); scores = mean sigma and mean sigma / mu over the image. Optimiser as
    Monodepth2: Adam 1e-4, batch 12, 20 epochs, step decay x0.1 after 15. ``sigma_init``: ``first_batch`` sets the
    log-sigma heads' bias to log of the student's mean error on the first training batch
    (``default``: PyTorch's init, sigma ~ 1); ``calibrate_sigma`` shifts the log-sigma biases
    after training by the loss's closed-form optimum over a constant shift on the training
    cache (sigma times a constant: every ranking metric is unchanged). ``grad_clip`` > 0 clips
    the gradient norm at each step (0: off, as the reference); the demo's raised learning rates
    use it, because L = |e| / sigma turns one large error under a small sigma into a step that
    diverges (docs/detectors.md, "The bench `ts` schedule"). Any cache size: padded to a multiple
    of 32 and cropped back; a teacher that is not a disparity is divided by its 99.9th percentile
    (the module docstring).
    """

    epochs: int = 20
    batch_size: int = 12
    lr: float = 1e-4
    step_epochs: int = 15
    gamma: float = 0.1
    scales: tuple[int, ...] = (0, 1, 2, 3)
    num_layers: int = 18
    sigma_init: str = "first_batch"
    calibrate_sigma: bool = True
    grad_clip: float = 0.0

    def __post_init__(self):
        check_positive(self, "epochs", "batch_size", "lr", "step_epochs", "gamma")
        if not self.grad_clip >= 0:
            raise ConfigError(f"grad_clip: expected a gradient norm >= 0 (0 = off), got {self.grad_clip}")
        if self.sigma_init not in TS_SIGMA_INITS:
            raise ConfigError(f"sigma_init: expected one of {', '.join(TS_SIGMA_INITS)}, got {self.sigma_init!r}")
        if not self.scales or any(s not in (0, 1, 2, 3) for s in self.scales):
            raise ConfigError(f"scales: expected some of 0, 1, 2, 3, got {list(self.scales)}")
        if self.num_layers != 18:
            raise ConfigError(f"num_layers: the Monodepth2 student is ResNet-18 here, got {self.num_layers}")




def self_teaching_loss(mu: torch.Tensor, log_sigma: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """|mu - d_T| / sigma + log sigma, averaged over pixels (inputs (B, 1, H, W))."""
    import torch

    return ((mu - target).abs() * torch.exp(-log_sigma) + log_sigma).mean()


def sigma_scores(mu: torch.Tensor, sigma: torch.Tensor, scale: float | None = None) -> dict[str, torch.Tensor]:
    """The per-image ``ts`` scores of the student's mu and sigma (B, H, W), both in the student's own units.

    ``sigma-mean``: the mean of sigma x ``scale`` (the prediction's units; ``scale`` is
    ``fit.target_scale``, None for a disparity cache). ``sigma-rel``: the mean of
    sigma / max(mu, :data:`MU_EPS`) over the same pixels: the relative uncertainty, in which the
    scale cancels. Both (B,) float64.
    """
    s = sigma if scale is None else sigma * scale
    rel = sigma.double() / mu.double().clamp_min(MU_EPS)
    return {"sigma-mean": s.flatten(1).double().mean(1), "sigma-rel": rel.flatten(1).mean(1)}


class TSDetector(Detector):
    """Teacher-student self-teaching: scores = mean predicted sigma (``sigma-mean``) and mean
    sigma / mu (``sigma-rel``, :func:`sigma_scores`)."""

    name = "ts"
    cli_flags = TRAINING_FLAGS
    config_cls = TSConfig
    criterion = TS_CRITERION
    has_maps = True
    mde_bound = False  # scores read the image only; the teacher matters only when fitting
    score_options = ()


    def __init__(self, cfg: TSConfig | None = None):
        super().__init__(cfg)
        self.student = None

    def inputs(self) -> tuple[str, ...]:
        return ("X0",)

    def fit_inputs(self) -> tuple[str, ...]:
        return ("X0", "disp")

    def _new(self):
        from dsdtool.models.monodepth2 import Monodepth2

        return Monodepth2(self.cfg.num_layers, scales=self.cfg.scales, uncertainty=True)

    def _run(self, net, x: torch.Tensor) -> dict:
        """The student's outputs for images x (B, 3, H, W); padded to :func:`student_size` and cropped
        back to (H, W) at a size the ResNet cannot take (Monodepth2 sizes: ``net(x)`` itself)."""
        import torch.nn.functional as F

        h, w = x.shape[-2:]
        ph, pw = student_size(h, w)
        if (ph, pw) == (h, w):
            return net(x)
        out = net(F.pad(x, (0, pw - w, 0, ph - h), mode="replicate"))
        full = {k: v if tuple(v.shape[-2:]) == (ph, pw) else F.interpolate(v, size=(ph, pw), mode="bilinear",
                                                                            align_corners=False)
                for k, v in out.items()}
        return {k: v[..., :h, :w] for k, v in full.items()}

    @property
    def target_scale(self) -> float | None:
        """What the teacher is divided by (None: a disparity cache, no scale)."""
        s = self.fit_info.get("target_scale")
        return None if s is None else float(s)

    def _teacher(self, disp):
        s = self.target_scale
        return disp if s is None else disp / s

    def _fit(self, train, *, device, seed, quiet, work_dir, restart) -> None:
        import torch
        import torch.nn.functional as F

        c = self.cfg
        if (scale := target_scale_of(train)) is not None:
            self.fit_info["target_scale"] = scale
        if (size := student_size(train.height, train.width)) != (train.height, train.width):
            self.fit_info["student_size"] = list(size)  # padded to this, cropped back
        torch.manual_seed(seed)
        net = self._new().to(device)
        opt = torch.optim.Adam(net.parameters(), lr=c.lr)
        sched = torch.optim.lr_scheduler.StepLR(opt, c.step_epochs, c.gamma)
        scales = tuple(c.scales)
        par = self.parallel(device)
        batches = CacheBatches(train, ("X0", "disp"), c.batch_size, device=device, par=par)
        # the sigma start comes from the first GLOBAL batch, the same on every rank (before DDP)
        first = CacheBatches(train, ("X0", "disp"), c.batch_size, device=device) if par.active else batches
        if c.sigma_init == "first_batch":
            self.fit_info["sigma_init"] = self._init_sigma(net, next(iter(first.epoch(epoch_seed(seed, 0)))))
        net_w = par.wrap(net)
        run, teacher = self._run, self._teacher

        def step(batch):
            x, target = batch["X0"], teacher(batch["disp"])
            with par.autocast():
                out = {k: v.float() for k, v in run(net_w, x).items()}
                size = target.shape[-2:]
                losses = []
                for s in scales:
                    mu, ls = out[("disp", s)], out[("uncert", s)]
                    if s:
                        mu = F.interpolate(mu, size=size, mode="bilinear", align_corners=False)
                        ls = F.interpolate(ls, size=size, mode="bilinear", align_corners=False)
                    losses.append(self_teaching_loss(mu, ls, target))
                loss = torch.stack(losses).mean()
            opt.zero_grad(set_to_none=True)
            par.step(loss, opt, clip_norm=c.grad_clip)
            with torch.no_grad():
                l1 = (out[("disp", scales[0])] - F.interpolate(target, size=out[("disp", scales[0])].shape[-2:],
                                                               mode="bilinear", align_corners=False)).abs().mean()
            return {"loss": loss.detach(), "L1_disp": l1.detach()}

        task = TrainTask(modules={"student": net}, optimizers={"opt": opt}, step=step,
                         schedulers={"step": sched}, lr_of="opt")
        fp = fingerprint({"config": c, "train": train.attrs.get("fingerprint", str(train.path)), "seed": seed})
        self.history = run_training(task, batches, epochs=c.epochs, seed=seed, work_dir=work_dir, fp=fp,
                                    restart=restart, quiet=quiet, description="ts student", device=device, par=par)
        self.student = net.cpu().eval()
        self._sigma_vs_error(train, device=device)

    def _heads(self, net):
        return [net.depth.conv("uncertconv", s).conv for s in self.cfg.scales]

    def _init_sigma(self, net, batch) -> float:
        """Set the log-sigma biases to log(mean |mu - d_T|) of ``batch`` (the untrained student's)."""
        import copy

        import torch

        state = copy.deepcopy(net.state_dict())  # the probe pass must not move BatchNorm statistics
        with torch.no_grad():
            out = self._run(net, batch["X0"])
            s0 = min(self.cfg.scales)
            mu = out[("disp", s0)]
            target = torch.nn.functional.interpolate(self._teacher(batch["disp"]), size=mu.shape[-2:],
                                                     mode="bilinear", align_corners=False)
            err = float((mu - target).abs().mean())
        net.load_state_dict(state)
        with torch.no_grad():
            for conv in self._heads(net):
                conv.bias.fill_(math.log(max(err, 1e-6)))
        return err

    def _sigma_vs_error(self, train, *, device: str, batch_size: int = 16) -> None:
        """Per-image mean sigma vs mean |mu - d_T| on ``train`` (scale 0); calibrate the sigma level."""
        import torch
        from scipy.stats import spearmanr

        net = self.student.to(device).eval()
        s0 = min(self.cfg.scales)
        sig, err, w = [], [], []
        with torch.no_grad():
            for _, data in train.iter_batches(["X0", "disp"], batch_size):
                out = self._run(net, torch.from_numpy(data["X0"]).to(device))
                ls = torch.nn.functional.interpolate(out[("uncert", s0)], size=data["disp"].shape[-2:],
                                                     mode="bilinear", align_corners=False) if s0 else out[("uncert", s0)]
                mu = torch.nn.functional.interpolate(out[("disp", s0)], size=data["disp"].shape[-2:],
                                                     mode="bilinear", align_corners=False) if s0 else out[("disp", s0)]
                e = (mu - self._teacher(torch.from_numpy(data["disp"]).to(device))).abs().double()
                sig.append(torch.exp(ls).double().flatten(1).mean(1).cpu().numpy())
                err.append(e.flatten(1).mean(1).cpu().numpy())
                w.append((e * torch.exp(-ls.double())).flatten(1).mean(1).cpu().numpy())
        sig, err, w = np.concatenate(sig), np.concatenate(err), np.concatenate(w)
        shift = 0.0
        if self.cfg.calibrate_sigma:
            # d/db mean(e exp(-(ls + b)) + ls + b) = 0  ->  b = log mean(e exp(-ls))
            shift = float(np.log(max(w.mean(), 1e-12)))
            with torch.no_grad():
                for conv in self._heads(net):
                    conv.bias.add_(shift)
            sig = sig * np.exp(shift)
        net.cpu()
        rho = float(spearmanr(sig, err).statistic) if np.ptp(sig) > 0 and np.ptp(err) > 0 else float("nan")
        self.fit_info.update({"sigma_calibration_shift": shift, "train_mean_sigma": float(sig.mean()),
                              "train_mean_error": float(err.mean()), "sigma_over_error": float(sig.mean() / err.mean()),
                              "sigma_error_spearman": rho})

    def _score(self, cache, *, device, batch_size, quiet, maps, seed) -> dict[str, np.ndarray]:
        import torch
        import torch.nn.functional as F

        if self.student is None:
            raise CheckpointError(f"{self.name}: not fitted")
        net = self.student.to(device).eval()
        s0 = min(self.cfg.scales)
        out: dict[str, list[np.ndarray]] = {}
        writer = maps.child("sigma") if maps is not None else None
        scale = self.target_scale
        with torch.no_grad(), bar("score ts", cache.n, quiet=quiet) as b:
            for rows, x in cache.iter_batches("X0", batch_size):
                pred = self._run(net, torch.from_numpy(x).to(device))
                ls, mu = pred[("uncert", s0)], pred[("disp", s0)]
                if s0:
                    ls = F.interpolate(ls, size=x.shape[-2:], mode="bilinear", align_corners=False)
                    mu = F.interpolate(mu, size=x.shape[-2:], mode="bilinear", align_corners=False)
                sigma = torch.exp(ls)[:, 0]
                for k, v in sigma_scores(mu[:, 0], sigma, scale).items():
                    out.setdefault(k, []).append(v.cpu().numpy())
                if writer is not None:
                    writer.write(rows, (sigma if scale is None else sigma * scale).float().cpu().numpy())
                b.advance(len(rows))
        if writer is not None:
            writer.close()
        net.cpu()
        return {k: np.concatenate(v) for k, v in out.items()}

    def _state(self) -> dict:
        if self.student is None:
            raise CheckpointError(f"{self.name}: nothing to save (not fitted)")
        return {"student": self.student.state_dict()}

    def _load_state(self, state: dict) -> None:
        net = self._new()
        net.load_state_dict(state["student"], strict=True)
        self.student = net.eval()
