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

Score: mean sigma (= exp(log sigma) at scale 0, disparity units) over the image, variant
``sigma-mean``; ``--maps`` writes the sigma maps. mono-uncertainty min-max normalises each
map for its sparsification plots; that would erase the between-image level OOD detection
needs, so the raw sigma is used.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from dsdtool.configio import check_positive
from dsdtool.detectors.base import TRAINING_FLAGS, Detector
from dsdtool.detectors.training import CacheBatches, TrainTask, fingerprint, run_training
from dsdtool.errors import CacheError, CheckpointError, ConfigError
from dsdtool.progress import bar

if TYPE_CHECKING:
    import torch


@dataclass(frozen=True)
class TSConfig:
    """Self-teaching (Poggi et al. 2020): a Monodepth2 student with a log-sigma head.

    Trained on the teacher's disparity (the cached X_N) from X0 with
    L = |mu - d_T| / sigma + log sigma at each decoder scale in ``scales`` (upsampled to the
    full resolution); score = mean sigma over the image. Optimiser as Monodepth2: Adam 1e-4,
    batch 12, 20 epochs, step decay x0.1 after 15.
    """

    epochs: int = 20
    batch_size: int = 12
    lr: float = 1e-4
    step_epochs: int = 15
    gamma: float = 0.1
    scales: tuple[int, ...] = (0, 1, 2, 3)
    num_layers: int = 18

    def __post_init__(self):
        check_positive(self, "epochs", "batch_size", "lr", "step_epochs", "gamma")
        if not self.scales or any(s not in (0, 1, 2, 3) for s in self.scales):
            raise ConfigError(f"scales: expected some of 0, 1, 2, 3, got {list(self.scales)}")
        if self.num_layers != 18:
            raise ConfigError(f"num_layers: the Monodepth2 student is ResNet-18 here, got {self.num_layers}")




def self_teaching_loss(mu: torch.Tensor, log_sigma: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """|mu - d_T| / sigma + log sigma, averaged over pixels (inputs (B, 1, H, W))."""
    import torch

    return ((mu - target).abs() * torch.exp(-log_sigma) + log_sigma).mean()


class TSDetector(Detector):
    """Teacher-student self-teaching: score = mean predicted sigma (variant ``sigma-mean``)."""

    name = "ts"
    cli_flags = TRAINING_FLAGS
    config_cls = TSConfig
    has_maps = True
    mde_bound = False  # scores read the image only; the teacher matters only when fitting
    score_options = ()

    # The demo's options per size (``dsdtool demo --size``); fields of the config, defaults otherwise.
    presets: ClassVar[dict[str, dict]] = {
        "tiny": {"epochs": 1, "step_epochs": 1, "batch_size": 8},
        # a few dozen steps at size small: the learning rate (reference: 1e-4) is raised so that
        # the student leaves the start of training (docs/demo.md, measured)
        "small": {"epochs": 1, "step_epochs": 1, "batch_size": 8, "lr": 1e-3},
        "paper": {},
    }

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

    def _fit(self, train, *, device, seed, quiet, work_dir, restart) -> None:
        import torch
        import torch.nn.functional as F

        c = self.cfg
        if train.height % 32 or train.width % 32:
            raise CacheError(f"{train.path}: resolution {train.height}x{train.width}; the Monodepth2 student needs multiples of 32")
        torch.manual_seed(seed)
        net = self._new().to(device)
        opt = torch.optim.Adam(net.parameters(), lr=c.lr)
        sched = torch.optim.lr_scheduler.StepLR(opt, c.step_epochs, c.gamma)
        scales = tuple(c.scales)

        def step(batch):
            x, target = batch["X0"], batch["disp"]
            out = net(x)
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
            loss.backward()
            opt.step()
            with torch.no_grad():
                l1 = (out[("disp", scales[0])] - F.interpolate(target, size=out[("disp", scales[0])].shape[-2:],
                                                               mode="bilinear", align_corners=False)).abs().mean()
            return {"loss": loss.item(), "L1_disp": l1.item()}

        task = TrainTask(modules={"student": net}, optimizers={"opt": opt}, step=step,
                         schedulers={"step": sched}, lr_of="opt")
        batches = CacheBatches(train, ("X0", "disp"), c.batch_size, device=device)
        fp = fingerprint({"config": c, "train": train.attrs.get("fingerprint", str(train.path)), "seed": seed})
        self.history = run_training(task, batches, epochs=c.epochs, seed=seed, work_dir=work_dir, fp=fp,
                                    restart=restart, quiet=quiet, description="ts student", device=device)
        self.student = net.cpu().eval()

    def _score(self, cache, *, device, batch_size, quiet, maps, seed) -> dict[str, np.ndarray]:
        import torch
        import torch.nn.functional as F

        if self.student is None:
            raise CheckpointError(f"{self.name}: not fitted")
        net = self.student.to(device).eval()
        s0 = min(self.cfg.scales)
        out = []
        writer = maps.child("sigma") if maps is not None else None
        with torch.no_grad(), bar("score ts", cache.n, quiet=quiet) as b:
            for rows, x in cache.iter_batches("X0", batch_size):
                pred = net(torch.from_numpy(x).to(device))
                ls = pred[("uncert", s0)]
                if s0:
                    ls = F.interpolate(ls, size=x.shape[-2:], mode="bilinear", align_corners=False)
                sigma = torch.exp(ls)[:, 0]
                out.append(sigma.flatten(1).double().mean(1).cpu().numpy())
                if writer is not None:
                    writer.write(rows, sigma.float().cpu().numpy())
                b.advance(len(rows))
        if writer is not None:
            writer.close()
        net.cpu()
        return {"sigma-mean": np.concatenate(out)}

    def _state(self) -> dict:
        if self.student is None:
            raise CheckpointError(f"{self.name}: nothing to save (not fitted)")
        return {"student": self.student.state_dict()}

    def _load_state(self, state: dict) -> None:
        net = self._new()
        net.load_state_dict(state["student"], strict=True)
        self.student = net.eval()
