"""`dsdtool train-mde`: the one training loop of the depth network (a ResNet or a small ViT).

``arch`` ``resnet`` (default): the Monodepth2 architecture; ``vit-dpt``: a small ViT + DPT built
as the transformers implementation of Depth Anything (:mod:`dsdtool.models.vit_dpt`, extra
``dsdtool[hf]``), whose metric depth the same losses supervise (one full-resolution scale).

Two supervisions share it: ``depth`` (a loss on log depth against ``depth_m`` where valid,
every decoder scale upsampled to full resolution) and ``stereo`` (Monodepth2's photometric
loss of the left image against the right one warped by the predicted depth, with the
dataset's true baseline and focal length, so the result is metric). No pretrained weights:
the encoder starts from He initialisation (the ViT from transformers' random initialisation).

Output folder of the ResNet: ``encoder.pth`` (with height, width, use_stereo) and ``depth.pth``
in the Monodepth2 format, ``mde_config.json`` (the config, per-epoch history, validation
metrics), ``config.json`` and ``train_state.pt`` (model, optimiser, scheduler and RNG state after the
last finished epoch: rerunning the same command resumes from there). Of the ViT: its
``save_pretrained`` (``config.json`` + ``model.safetensors``) and ``preprocessor_config.json``,
which :func:`dsdtool.models.loader.load_mde` reads as family ``transformers``, beside
``mde_config.json``, ``train_state.pt`` and dsdtool's config as ``dsdtool_config.json``.

Under torchrun (docs/scale_out.md, "Training under torchrun") the ranks share every batch with
DistributedDataParallel: ``batch_size`` is the global batch, each rank loads its slice of the
single-process order, BatchNorm statistics span the ranks, rank 0 validates and writes the
folder, and every rank resumes from the same ``train_state.pt``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dsdtool import __version__
from dsdtool.compute import distributed
from dsdtool.compute.devices import check_amp, default_workers, pin_memory, require_device
from dsdtool.core.config import to_dict, write_config
from dsdtool.core.errors import CheckpointError, ConfigError, DatasetError
from dsdtool.core.outputs import atomic_path
from dsdtool.core.progress import bar
from dsdtool.data.augment import JITTER, color_jitter
from dsdtool.data.base import DatasetRef, require_intrinsics
from dsdtool.metrics.depth import MAX_DEPTH_M, MIN_DEPTH_M

if TYPE_CHECKING:

    from dsdtool.compute.parallel import Parallel
    from dsdtool.models.monodepth2 import Monodepth2
    from dsdtool.models.vit_dpt import ViTDPT

MDE_ARCHS = ("resnet", "vit-dpt")
MDE_SUPERVISIONS = ("depth", "stereo")
MDE_DEPTH_LOSSES = ("silog", "berhu", "l1_log")
MDE_SCHEDULES = ("onecycle", "step", "constant")
VIT_PATCH = 8  # vit-dpt's patch size: its input sides are multiples of it
VIT_MIN_SIZE = 4 * VIT_PATCH
CONFIG_ASIDE = "dsdtool_config.json"  # dsdtool's config in a vit-dpt folder, whose config.json is the model's


@dataclass(frozen=True)
class TrainMDEConfig:
    """`dsdtool train-mde`: the Monodepth2 architecture (ResNet encoder + depth decoder) or a ViT.

    arch "resnet": ``num_layers`` and ``scales`` decoder outputs, sides multiples of 32.
    arch "vit-dpt": the small ViT + DPT of :mod:`dsdtool.models.vit_dpt` (patch 8: sides and
    ``crop_width`` multiples of 8), one full-resolution metric depth, ``max_depth`` its range.

    supervision "depth": ``depth_loss`` against depth_m where valid (silog: Eigen's
    scale-invariant log loss with variance weight ``silog_lambda``, x10 as in BTS/AdaBins;
    berhu; l1_log: L1 on log depth), every decoder scale upsampled to full resolution.
    supervision "stereo": Monodepth2's photometric loss between the left image and the right
    image warped by the predicted depth (SSIM 0.85 + L1 0.15, per-pixel auto-masking,
    edge-aware smoothness ``smoothness`` / 2**scale, all scales at full resolution), using the
    true ``baseline_m`` and K, so the model is metric (evaluate with --scaling none).
    Defaults: Adam, ``lr`` with a one-cycle schedule (``step``: Monodepth2's x0.1 at 3/4 of the
    epochs), Monodepth2's augmentation (flip, colour jitter, p=0.5 each).
    """

    data: DatasetRef  # the training split (and loader options); val_split is of the same dataset
    out: Path = Path("mde")
    val_split: str | None = None
    arch: str = "resnet"
    supervision: str = "depth"
    depth_loss: str = "silog"
    silog_lambda: float = 0.85
    epochs: int = 20
    lr: float = 1e-4
    schedule: str = "onecycle"
    warmup: float = 0.3  # one-cycle: fraction of the steps spent rising to lr
    weight_decay: float = 0.0
    height: int = 192
    width: int = 640
    batch_size: int = 12
    num_layers: int = 18
    scales: int = 4
    smoothness: float = 1e-3
    ssim_weight: float = 0.85
    automask: bool = True
    augment: bool = True
    min_depth: float = 0.1
    max_depth: float = 100.0
    max_samples: int | None = None
    crop_width: int | None = None  # train on random full-height crops this wide (multiple of 32)
    device: str = "cpu"
    seed: int = 0
    workers: int = dataclasses.field(default_factory=default_workers)  # this machine's (compute.devices)
    val_images: int = 500  # validated per epoch, evenly spread over the split; 0 = all
    amp: str = "off"
    cudnn_benchmark: bool = False

    def __post_init__(self):
        check_amp(self.amp, self.device)
        if self.arch not in MDE_ARCHS:
            raise ConfigError(f"--arch: expected one of {', '.join(MDE_ARCHS)}, got {self.arch!r}")
        if self.supervision not in MDE_SUPERVISIONS:
            raise ConfigError(f"--supervision: expected one of {', '.join(MDE_SUPERVISIONS)}, got {self.supervision!r}")
        if self.depth_loss not in MDE_DEPTH_LOSSES:
            raise ConfigError(f"--depth-loss: expected one of {', '.join(MDE_DEPTH_LOSSES)}, got {self.depth_loss!r}")
        if self.schedule not in MDE_SCHEDULES:
            raise ConfigError(f"--schedule: expected one of {', '.join(MDE_SCHEDULES)}, got {self.schedule!r}")
        if self.arch == "vit-dpt":
            self._check_vit()
        elif self.height < 64 or self.width < 64 or self.height % 32 or self.width % 32:
            raise ConfigError(f"--height/--width: expected multiples of 32, at least 64 (5 stride-2 stages, then a reflection pad), got {self.height}x{self.width}")
        if self.num_layers not in (18, 34, 50):
            raise ConfigError(f"--num-layers: expected 18, 34 or 50, got {self.num_layers}")
        if not 1 <= self.scales <= 4:
            raise ConfigError(f"--scales: expected 1..4, got {self.scales}")
        for name in ("epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')}: expected >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ConfigError(f"--lr: expected > 0, got {self.lr}")
        if self.workers < 0:
            raise ConfigError(f"--workers: expected >= 0, got {self.workers}")
        if self.val_images < 0:
            raise ConfigError(f"--val-images: expected >= 0 (0 = the whole validation split), got {self.val_images}")
        if not 0 < self.min_depth < self.max_depth:
            raise ConfigError(f"--min-depth/--max-depth: need 0 < min < max, got {self.min_depth}, {self.max_depth}")
        if self.max_samples is not None and self.max_samples < 1:
            raise ConfigError(f"--max-samples: expected >= 1, got {self.max_samples}")
        if not 0.0 < self.warmup < 1.0:
            raise ConfigError(f"--warmup: expected a fraction of the steps in (0, 1), got {self.warmup}")
        step, least = (VIT_PATCH, VIT_MIN_SIZE) if self.arch == "vit-dpt" else (32, 64)
        if self.crop_width is not None and (self.crop_width < least or self.crop_width % step or self.crop_width > self.width):
            raise ConfigError(f"--crop-width: expected a multiple of {step} in [{least}, --width={self.width}], got {self.crop_width}")

    def _check_vit(self) -> None:
        if self.height < VIT_MIN_SIZE or self.width < VIT_MIN_SIZE or self.height % VIT_PATCH or self.width % VIT_PATCH:
            raise ConfigError(f"--height/--width: --arch vit-dpt takes multiples of its patch size {VIT_PATCH}, at least {VIT_MIN_SIZE}, got {self.height}x{self.width}")
        if not float(self.max_depth).is_integer():
            raise ConfigError(f"max_depth: --arch vit-dpt keeps it in the transformers config as whole metres, got {self.max_depth}")


log = logging.getLogger(__name__)

STATE_FILE = "train_state.pt"
DEFAULT_PRIOR_DEPTH_M = 10.0  # initial prediction without ground truth (a typical street scene)
# config fields that may change between a run and its resumption (epochs too, but only with a
# constant learning rate: the one-cycle and step schedules are laid out over the epoch count)
RESUMABLE_FIELDS = ("device", "workers", "cudnn_benchmark", "val_images")


# --- data ---------------------------------------------------------------------------------


class _TrainRows:
    """Samples resized to the model input, with Monodepth2's augmentation (seeded per epoch and sample).

    A map-style dataset for torch's DataLoader, which needs only ``__len__`` and ``__getitem__``
    (no ``torch.utils.data.Dataset`` base, so this module imports without torch).
    """

    def __init__(self, ds, indices, cfg: TrainMDEConfig, augment: bool):
        self.ds, self.indices = ds, list(indices)
        self.cfg, self.augment = cfg, augment
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, key: int | tuple[int, int]) -> dict:
        """Row ``j`` of ``key = j`` or ``(epoch, j)`` (:class:`~dsdtool.compute.parallel.EpochBatches`:
        a persistent worker's copy does not see :attr:`epoch` change)."""
        import torch

        from dsdtool.models.monodepth2 import image_to_input, resize_gt

        cfg = self.cfg
        epoch, j = key if isinstance(key, tuple) else (self.epoch, key)
        i = self.indices[j]
        s = self.ds[i]
        h, w = cfg.height, cfg.width
        rng = np.random.default_rng([cfg.seed, epoch, i])
        left = torch.from_numpy(image_to_input(s.image, h, w))
        item = {"index": i}
        if cfg.supervision == "stereo":
            right = torch.from_numpy(image_to_input(s.right, h, w))
            item["fx_px"] = float(require_intrinsics(s, "stereo supervision")[0, 0]) * w / s.image.shape[1]
            item["baseline_m"] = float(s.baseline_m)
        if s.depth_m is not None:
            gt = torch.from_numpy(resize_gt(s.depth_m, h, w))[None]
        else:
            gt = torch.zeros(1, h, w)
        flip = self.augment and rng.random() < 0.5
        jitter = self.augment and rng.random() < 0.5
        factors = tuple(float(v) for v in (rng.uniform(1 - JITTER[0], 1 + JITTER[0]),
                                           rng.uniform(1 - JITTER[1], 1 + JITTER[1]),
                                           rng.uniform(1 - JITTER[2], 1 + JITTER[2]),
                                           rng.uniform(-JITTER[3], JITTER[3])))
        if flip:
            if cfg.supervision == "stereo":
                # a mirrored right view is a left view of the mirrored world: swap, keep the warp sign
                left, right = right.flip(-1), left.flip(-1)
                gt = torch.zeros_like(gt)  # the left GT does not belong to the new left view
            else:
                left, gt = left.flip(-1), gt.flip(-1)
        item["color"] = left
        item["color_aug"] = color_jitter(left, factors) if jitter else left
        item["gt"] = gt
        if cfg.supervision == "stereo":
            item["right"] = right
        return item


# --- state -------------------------------------------------------------------------------


def _identity(cfg: TrainMDEConfig) -> dict:
    d = to_dict(cfg)
    for k in RESUMABLE_FIELDS:
        d.pop(k, None)
    if cfg.arch == "resnet":
        d.pop("arch", None)  # the identity of runs from before --arch existed
    if cfg.amp == "off":
        d.pop("amp", None)  # the identity of runs from before --amp existed
    if cfg.schedule == "constant":
        d.pop("epochs", None)
    return d


def _make_scheduler(opt, cfg: TrainMDEConfig, steps_per_epoch: int):
    import torch

    if cfg.schedule == "onecycle":
        total = max(1, cfg.epochs * steps_per_epoch)
        # torch divides by (warmup * total - 1): a warm-up of exactly one step would divide by zero
        pct = cfg.warmup if abs(cfg.warmup * total - 1.0) > 1e-9 else cfg.warmup * 0.999
        return torch.optim.lr_scheduler.OneCycleLR(
            opt, max_lr=cfg.lr, total_steps=total, pct_start=pct,
            anneal_strategy="cos", div_factor=25.0, final_div_factor=1e3)
    if cfg.schedule == "step":
        return torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, round(0.75 * cfg.epochs)), gamma=0.1)
    return None


def _save_state(path: Path, payload: dict) -> None:
    import torch

    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def validation_loader(ds, cfg: TrainMDEConfig, *, batch_size: int = 8, device="cpu"):
    """The validation images of ``ds`` in order: at most ``cfg.val_images`` (0 = all), evenly
    spread over the split; ``cfg.workers`` persistent workers (it is read every epoch)."""
    import torch

    n = len(ds) if not cfg.val_images else min(len(ds), cfg.val_images)
    rows = _TrainRows(ds, np.unique(np.linspace(0, len(ds) - 1, n).round().astype(np.int64)).tolist(),
                      dataclasses.replace(cfg, supervision="depth"), augment=False)
    return torch.utils.data.DataLoader(rows, batch_size=batch_size, shuffle=False, num_workers=cfg.workers,
                                       persistent_workers=cfg.workers > 0, pin_memory=pin_memory(device))


def validate(net: Monodepth2 | ViTDPT, loader, cfg: TrainMDEConfig, *, device) -> dict:
    """Abs Rel etc. on the model-resolution ground truth of the :func:`validation_loader`
    ``loader``, unscaled and median-scaled."""
    import torch

    from dsdtool.metrics.depth import DepthAccumulator
    from dsdtool.models.monodepth2 import disp_to_depth

    with torch.no_grad():  # the whole body, as @torch.no_grad() had it
        net.eval()
        acc_none = DepthAccumulator(options={"min_depth": MIN_DEPTH_M, "max_depth": MAX_DEPTH_M})
        acc_med = DepthAccumulator(options={"min_depth": MIN_DEPTH_M, "max_depth": MAX_DEPTH_M, "median_scaling": True})
        for batch in loader:
            out = net(batch["color"].to(device, non_blocking=True))
            depth = out["depth"] if "depth" in out else disp_to_depth(out[("disp", 0)], cfg.min_depth, cfg.max_depth)[1]
            depth = depth.cpu().numpy()
            for gt, pred in zip(batch["gt"].numpy(), depth, strict=True):
                if not ((gt[0] > MIN_DEPTH_M) & (gt[0] < MAX_DEPTH_M)).any():
                    continue
                acc_none.update(gt[0], pred[0])
                acc_med.update(gt[0], pred[0])
        if not acc_none.rows:
            return {}
        out = {f"{k}": v for k, v in acc_none.compute().items()}
        out.update({f"{k}_median": v for k, v in acc_med.compute().items()})
        out["n"] = len(acc_none.rows)
        return out


def _median_depth(ds, indices, cfg: TrainMDEConfig, n: int = 16) -> float:
    """Median valid ground-truth depth over up to ``n`` training samples (10 m without GT)."""
    values = []
    idx = list(indices)
    for i in idx[:: max(1, len(idx) // n)][:n]:
        d = ds[i].depth_m
        if d is not None:
            v = d[(d > cfg.min_depth) & (d < min(cfg.max_depth, MAX_DEPTH_M))]
            if v.size:
                values.append(float(np.median(v)))
    return float(np.median(values)) if values else DEFAULT_PRIOR_DEPTH_M


def init_depth_prior(net: Monodepth2, depth_m: float, min_depth: float, max_depth: float) -> None:
    """Set every disparity head's bias so the untrained network predicts ``depth_m`` everywhere.

    Monodepth2 starts at sigmoid(0) = 0.5, i.e. ~0.2 m with the (0.1, 100) range, far from any
    scene; starting at the data's median depth spares the steps it would spend getting there.
    """
    import torch

    from dsdtool.models.monodepth2 import depth_to_disp

    disp = float(np.clip(depth_to_disp(depth_m, min_depth, max_depth), 1e-4, 1 - 1e-4))
    logit = math.log(disp / (1 - disp))
    with torch.no_grad():
        for s in net.depth.scales:
            net.depth.conv("dispconv", s).conv.bias.fill_(logit)


def _check_supervision(ds, cfg: TrainMDEConfig, what: str) -> None:
    s = ds[0]
    if cfg.supervision == "depth" and s.depth_m is None:
        raise DatasetError(f"{ds.root}: {what} split {ds.split!r} of {cfg.data.name} has no depth ground truth; "
                           "use --supervision stereo (rectified pairs) or a split with ground truth")
    if cfg.supervision == "stereo" and (s.right is None or s.baseline_m is None):
        raise DatasetError(f"{ds.root}: {what} split {ds.split!r} of {cfg.data.name} has no right image/baseline_m; "
                           "--supervision stereo needs rectified stereo pairs (use --supervision depth)")


def fit_mde(train_ds, val_ds, cfg: TrainMDEConfig, *, quiet: bool = False,
            dist: distributed.Dist | None = None) -> dict:
    """Train (or resume) on ``train_ds``; writes the checkpoint folder ``cfg.out``; returns a summary.

    ``dist`` (under torchrun): the ranks share each batch (DDP), rank 0 validates and writes.
    """
    import torch

    from dsdtool.compute.parallel import Parallel, TrainRuntime
    from dsdtool.models.losses import SSIM
    from dsdtool.models.monodepth2 import CONFIG_FILE

    if cfg.arch == "vit-dpt":
        from dsdtool.models.hf_depth import require_transformers

        require_transformers("--arch vit-dpt")  # before any work
    dist = dist or distributed.Dist()
    device = torch.device(distributed.rank_device(cfg.device, dist))
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {cfg.device}: CUDA is not available on this machine; use --device cpu")
    if len(train_ds) == 0:
        raise DatasetError(f"{cfg.data.root}: the training split {cfg.data.split!r} is empty")
    _check_supervision(train_ds, cfg, "training")
    out = Path(cfg.out)
    if dist.is_main:
        out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    indices = _train_indices(len(train_ds), cfg)
    rows = _TrainRows(train_ds, indices, cfg, augment=cfg.augment)
    steps_per_epoch = max(1, len(rows) // cfg.batch_size)  # drop_last keeps BatchNorm batches full
    net = _build_net(cfg, _median_depth(train_ds, indices, cfg))
    net.to(device)
    par = Parallel(str(device), TrainRuntime(cfg.amp, cfg.cudnn_benchmark), dist)
    net_w = par.wrap(net)  # no unused parameters: the builders freeze what the loss never reaches
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = _make_scheduler(opt, cfg, steps_per_epoch)
    state_path = out / STATE_FILE
    start_epoch, history = _resume(state_path, cfg, net, opt, sched, device, par)
    if dist.is_main:
        write_config(cfg, out, CONFIG_ASIDE if cfg.arch == "vit-dpt" else "config.json")
    ssim = SSIM().to(device)
    loader = _loader(rows, cfg, par)  # one for every epoch: its workers persist
    val_loader = validation_loader(val_ds, cfg, device=device) if dist.is_main and val_ds is not None and len(val_ds) else None
    t_start = time.perf_counter()
    with par.backend_flags():
        for epoch in range(start_epoch, cfg.epochs):
            t0 = time.perf_counter()
            losses = _train_epoch(net_w, loader, opt, sched, ssim, cfg, epoch, device, quiet or not dist.is_main, par)
            if cfg.schedule == "step":
                sched.step()
            entry = {"epoch": epoch + 1, "loss": float(np.mean(losses)) if losses else math.nan,
                     "seconds": time.perf_counter() - t0, "lr": opt.param_groups[0]["lr"]}
            if dist.is_main:  # the others go on to the next epoch and wait for rank 0 in its first step
                if val_loader is not None:
                    entry["val"] = validate(net, val_loader, cfg, device=device)
                log.info("epoch %d: loss %.4f%s", epoch + 1, entry["loss"],
                         f", val abs_rel {entry['val'].get('abs_rel', math.nan):.4f} (median-scaled {entry['val'].get('abs_rel_median', math.nan):.4f})" if entry.get("val") else "")
                _save_epoch(out, state_path, cfg, net, opt, sched, epoch, history + [entry], par)
            history.append(entry)
    par.release()
    distributed.barrier()  # rank 0's last save is done before anyone reads the summary
    summary = json.loads((out / CONFIG_FILE).read_text()) if (out / CONFIG_FILE).is_file() else {}
    summary["seconds_this_run"] = time.perf_counter() - t_start
    return summary


def _build_net(cfg: TrainMDEConfig, prior_depth_m: float) -> Monodepth2 | ViTDPT:
    """The untrained network of ``cfg.arch``, predicting about ``prior_depth_m`` everywhere."""
    if cfg.arch == "vit-dpt":
        from dsdtool.models.vit_dpt import build_vit_dpt, init_vit_depth_prior

        net = build_vit_dpt(height=cfg.height, width=cfg.width, patch=VIT_PATCH, max_depth=cfg.max_depth)
        init_vit_depth_prior(net, prior_depth_m, cfg.max_depth)
        return net
    from dsdtool.models.monodepth2 import Monodepth2

    net = Monodepth2(cfg.num_layers, scales=range(cfg.scales))
    init_depth_prior(net, prior_depth_m, cfg.min_depth, cfg.max_depth)
    return net


def _train_indices(n: int, cfg: TrainMDEConfig):
    """The training sample indices: all ``n``, or a seeded random subset of ``cfg.max_samples``."""
    if cfg.max_samples is not None and cfg.max_samples < n:
        pick = np.random.default_rng(cfg.seed).choice(n, cfg.max_samples, replace=False)
        return sorted(int(i) for i in pick)
    return range(n)


def _resume(state_path: Path, cfg: TrainMDEConfig, net: Monodepth2 | ViTDPT, opt, sched, device,
            par: Parallel | None = None) -> tuple[int, list[dict]]:
    """Load the training state of an interrupted run into net/opt/sched; (epochs done, history).

    Read on the CPU whatever ``device`` is: the RNG states must be CPU tensors, and
    ``load_state_dict`` puts the weights and the optimiser's moments on each parameter's device
    (Adam's step counter stays on the CPU, where it costs no synchronisation). A finished run's
    state gives epochs done = ``cfg.epochs``: the rerun trains nothing.
    """
    import torch

    if not state_path.is_file():
        return 0, []
    device = torch.device(device)
    try:
        state = torch.load(state_path, map_location="cpu", weights_only=True)  # never run code from a file
    except Exception as exc:  # noqa: BLE001 - a damaged state file is the user's to remove
        raise CheckpointError(f"{state_path}: unreadable training state ({type(exc).__name__}); delete it to start again") from None
    if state.get("identity") != _identity(cfg):
        raise ConfigError(f"{state_path.parent}: holds a training run with other settings; pass another --out, or delete {state_path} to start again")
    net.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    if sched is not None and state.get("scheduler") is not None:
        sched.load_state_dict(state["scheduler"])
    torch.set_rng_state(state["torch_rng"].cpu())
    if state.get("cuda_rng") is not None and device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda_rng"].cpu(), device)
    if par is not None:
        par.load_scaler_states(state.get("scalers"))
    start_epoch, history = int(state["epoch"]), list(state["history"])
    if start_epoch >= cfg.epochs:
        log.info("%s: already trained for %d epochs; nothing to do (another --out, or more --epochs "
                 "with --schedule constant, trains further)", state_path.parent, start_epoch)
    else:
        log.info("%s: resuming after epoch %d of %d", state_path.parent, start_epoch, cfg.epochs)
    return start_epoch, history


def _loader(rows: _TrainRows, cfg: TrainMDEConfig, par: Parallel | None):
    """The training DataLoader of every epoch (``cfg.workers`` persistent workers): epoch e's
    batches are one process's shuffled drop_last batches of a generator seeded (cfg.seed, e),
    or this rank's slices of them; set ``loader.batch_sampler.epoch`` before each epoch."""
    import torch

    from dsdtool.compute.parallel import EpochBatches

    rank, world = (par.dist.rank, par.dist.world_size) if par is not None and par.active else (0, 1)
    batches = EpochBatches(len(rows), cfg.batch_size, rank, world, lambda epoch: cfg.seed * 1000003 + epoch)
    pin = par.loader_kwargs if par is not None else {}
    workers_gen = torch.Generator()  # the workers' seeds (unused by the rows), not torch's global generator
    workers_gen.manual_seed(cfg.seed)
    return torch.utils.data.DataLoader(rows, batch_sampler=batches, num_workers=cfg.workers,
                                       persistent_workers=cfg.workers > 0, generator=workers_gen, **pin)


def _train_epoch(net: Monodepth2 | ViTDPT, loader, opt, sched, ssim, cfg: TrainMDEConfig, epoch: int, device,
                 quiet: bool, par: Parallel | None = None) -> list[float]:
    """One pass over the :func:`_loader` ``loader`` (shuffled and cropped from seeds of (cfg.seed, epoch)); the batch losses.

    ``par`` under torchrun: this rank's slice of each global batch, the loss averaged over ranks.
    """
    import torch

    from dsdtool.models.losses import depth_supervised_loss, stereo_photometric_loss

    loader.batch_sampler.epoch = epoch
    crop_rng = np.random.default_rng([cfg.seed, epoch, 17])
    use_stereo = cfg.supervision == "stereo"
    net.train()
    losses = []
    with bar(f"train-mde epoch {epoch + 1}/{cfg.epochs}", len(loader), quiet=quiet) as b:
        for batch in loader:
            if cfg.crop_width is not None and cfg.crop_width < cfg.width:
                # one random full-height window per batch: the vertical position cues stay
                x0 = int(crop_rng.integers(0, cfg.width - cfg.crop_width + 1))
                batch = {k: (v[..., x0:x0 + cfg.crop_width] if torch.is_tensor(v) and v.ndim == 4 else v)
                         for k, v in batch.items()}
            batch = {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
            with par.autocast() if par is not None else contextlib.nullcontext():
                outputs = {k: v.float() for k, v in net(batch["color_aug"]).items()}
                loss = stereo_photometric_loss(outputs, batch, cfg, ssim) if use_stereo else depth_supervised_loss(outputs, batch, cfg)
            opt.zero_grad(set_to_none=True)
            if par is not None:
                par.step(loss, opt)
            else:
                loss.backward()
                opt.step()
            # read after the step is queued (a GPU runs backward meanwhile); a non-finite loss stops
            # the run here, before any checkpoint of this epoch is written
            value = par.mean({"loss": loss.item()})["loss"] if par is not None else loss.item()
            if not math.isfinite(value):
                raise ConfigError(f"train-mde: the loss became {value} at epoch {epoch + 1}; lower --lr")
            if cfg.schedule == "onecycle":
                sched.step()
            losses.append(value)
            b.advance(1, info=f"loss {np.mean(losses[-20:]):.4f}")
    return losses


def _save_epoch(out: Path, state_path: Path, cfg: TrainMDEConfig, net: Monodepth2 | ViTDPT, opt, sched, epoch: int,
                history: list[dict], par: Parallel | None = None) -> None:
    """The checkpoint (weights + metadata) and the resumable training state after ``epoch`` (the
    CPU's and, on CUDA, this device's RNG state; fp16's GradScaler states)."""
    import torch

    from dsdtool.models.monodepth2 import save_monodepth2

    use_stereo = cfg.supervision == "stereo"
    meta = {"dsdtool_version": __version__, "config": to_dict(cfg), "height": cfg.height, "width": cfg.width,
            "use_stereo": use_stereo, "supervision": cfg.supervision, "epochs_done": epoch + 1,
            "history": history, "metric_depth": True,
            "note": "metric depth: evaluate with --scaling none (or median)"}
    net.eval()
    if cfg.arch == "vit-dpt":
        from dsdtool.models.vit_dpt import save_vit_dpt

        save_vit_dpt(net, out, height=cfg.height, width=cfg.width, patch=VIT_PATCH, config=meta)
    else:
        save_monodepth2(net, out, height=cfg.height, width=cfg.width, use_stereo=use_stereo, config=meta)
    dev = next(net.parameters()).device
    _save_state(state_path, {
        "epoch": epoch + 1, "epochs": cfg.epochs, "identity": _identity(cfg), "model": net.state_dict(),
        "optimizer": opt.state_dict(), "scheduler": None if sched is None else sched.state_dict(),
        "torch_rng": torch.get_rng_state(), "history": history,
        "cuda_rng": torch.cuda.get_rng_state(dev) if dev.type == "cuda" else None,
        "scalers": par.scaler_states() if par is not None else [],
    })


def train_mde(cfg: TrainMDEConfig, *, quiet: bool = False) -> dict:
    """Run ``dsdtool train-mde``: open the splits, train, write the checkpoint folder (DDP under torchrun)."""
    from dsdtool.compute.parallel import check_global_batch

    require_device(cfg.device)
    if distributed.context().active:
        check_global_batch(cfg.batch_size, distributed.context())
    with distributed.session(cfg.device) as dist:
        train_ds = cfg.data.open()
        val_ds = cfg.data.with_split(cfg.val_split).open() if cfg.val_split else None
        return fit_mde(train_ds, val_ds, cfg, quiet=quiet, dist=dist)
