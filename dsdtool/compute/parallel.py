"""What every training loop shares under torchrun and on GPUs: DDP, synchronised BatchNorm, AMP.

A :class:`Parallel` is made once per fit from the device, the :class:`TrainRuntime` options
(``--amp``, ``--cudnn-benchmark``) and torchrun's rank (:mod:`dsdtool.compute.distributed`). In one
process with ``--amp off`` every method is a pass-through, so a single-process fit runs the
very same operations it always did.

Under torchrun (WORLD_SIZE > 1) ``--batch-size`` is the GLOBAL batch: each of the N ranks
takes its 1/N slice of every batch of the single-process order (:meth:`Parallel.rows`),
:meth:`Parallel.wrap` puts the module in DistributedDataParallel (gradients averaged over
ranks) with its BatchNorm layers synchronised (statistics of the global batch), noise drawn
for the global batch is sliced per rank (:meth:`Parallel.randn_like`), and the logged losses
are the mean over ranks (:meth:`Parallel.mean`). With mean-reduced losses that is the
gradient, the loss and the BatchNorm statistics of one process at the same global batch.
"""

from __future__ import annotations

import inspect
import logging
from dataclasses import dataclass, field

from dsdtool.compute import distributed
from dsdtool.compute.devices import (
    autocast,
    channels_last,
    check_amp,
    cudnn_benchmark,
    grad_scaler,
    is_cuda,
    pin_memory,
)
from dsdtool.core.errors import ConfigError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainRuntime:
    """How a fit runs (not what it trains): mixed precision, the cuDNN autotuner, and
    ``deterministic`` (CUDA: deterministic algorithms, slower; the CPU always is)."""

    amp: str = "off"
    cudnn_benchmark: bool = False
    deterministic: bool = False

    def __post_init__(self):
        check_amp(self.amp, "cuda")  # the choice; the device is checked where it is known

    def fingerprint(self) -> dict:
        """What a fit's fingerprint adds (nothing at the defaults, so old fits stay valid)."""
        return {"amp": self.amp} if self.amp != "off" else {}


def check_global_batch(batch_size: int, dist: distributed.Dist, flag: str = "--batch-size") -> int:
    """The per-rank batch of global ``batch_size``; ConfigError if it does not divide by the world."""
    if batch_size % dist.world_size:
        lo = max(dist.world_size, batch_size - batch_size % dist.world_size)
        raise ConfigError(f"{flag} {batch_size}: under torchrun it is the global batch and must divide among the "
                          f"{dist.world_size} processes; use a multiple of {dist.world_size} (e.g. {lo} or "
                          f"{lo + dist.world_size})")
    return batch_size // dist.world_size


@dataclass
class Parallel:
    """One fit's distribution and precision (see the module docstring)."""

    device: str = "cpu"
    runtime: TrainRuntime = field(default_factory=TrainRuntime)
    dist: distributed.Dist = field(default_factory=distributed.Dist)

    def __post_init__(self):
        check_amp(self.runtime.amp, self.device)
        self._scalers: dict = {}
        self._pending: list = []  # scaler states of a resumed checkpoint, applied as scalers are made
        self._wrapped: list = []
        self._group = None

    @property
    def active(self) -> bool:
        """True when the fit is shared between ranks (DDP)."""
        return self.dist.active

    @property
    def cuda(self) -> bool:
        return is_cuda(self.device)

    @property
    def loader_kwargs(self) -> dict:
        """DataLoader options for the device: pinned host memory when batches go to a GPU."""
        return {"pin_memory": True} if pin_memory(self.device) else {}

    # --- data ------------------------------------------------------------------------------

    def rows(self, chunk):
        """This rank's slice of one global batch ``chunk`` (all of it in one process)."""
        if not self.active:
            return chunk
        per = len(chunk) // self.dist.world_size
        return chunk[self.dist.rank * per:(self.dist.rank + 1) * per]

    def splits_evenly(self, size: int) -> bool:
        """Whether a global batch of ``size`` gives every rank the same number of samples (>= 1)."""
        return not self.active or (size % self.dist.world_size == 0 and size >= self.dist.world_size)

    def randn_like(self, local):
        """Standard normal noise for this rank's rows: drawn for the global batch, then sliced.

        In one process it is ``torch.randn_like(local)``; under DDP every rank draws the same
        global tensor (same seed), so each sample gets the noise one process would give it.
        """
        import torch

        if not self.active:
            return torch.randn_like(local)
        n, w = local.shape[0], self.dist.world_size
        full = torch.randn((n * w, *local.shape[1:]), dtype=local.dtype, device=local.device)
        return full[self.dist.rank * n:(self.dist.rank + 1) * n]

    # --- modules ---------------------------------------------------------------------------

    def wrap(self, module):
        """``module`` ready to train here: under DDP synchronised BatchNorm + DistributedDataParallel.

        Call after ``module.to(device)``. The module itself (its parameters, its state_dict keys)
        is what optimizers and checkpoints keep using; call the returned one in the step. Every
        parameter that requires a gradient must get one from each step's loss (DDP fails at the
        2nd step otherwise): freeze the ones the forward never reaches (``requires_grad_(False)``,
        as :meth:`dsdtool.models.resnet.ResNet.freeze_classifier` does), rather than making DDP
        search the autograd graph for them on every step.
        """
        import torch

        if any(isinstance(m, torch.nn.Conv2d) for m in module.modules()):
            channels_last(module, self.device)  # CUDA: tensor cores want NHWC; a no-op for the values
        if not self.active:
            return module
        from torch.nn.parallel import DistributedDataParallel

        from dsdtool.compute import syncbn

        if self._group is None and not self.cuda:
            import torch.distributed as td

            self._group = td.new_group(backend="gloo")  # BatchNorm's collectives apart from DDP's buckets
        syncbn.convert(module, cuda=self.cuda, group=self._group)
        self._wrapped.append(module)
        ids = [torch.device(self.device).index] if self.cuda else None
        # BatchNorm buffers are the same on every rank already (global statistics): sync them at
        # construction only, not at every forward (newer torch names that option differently)
        params = inspect.signature(DistributedDataParallel).parameters
        sync = {"forward_sync_buffers": False} if "forward_sync_buffers" in params else {"broadcast_buffers": False}
        return DistributedDataParallel(module, device_ids=ids, **sync)

    def release(self) -> None:
        """Plain BatchNorm back in the wrapped modules (after training: scoring runs per rank)."""
        if self._wrapped:
            from dsdtool.compute import syncbn

            for m in self._wrapped:
                syncbn.revert(m)
            self._wrapped = []

    # --- precision and steps ---------------------------------------------------------------

    def autocast(self):
        """The forward pass's autocast context (null with ``--amp off``)."""
        return autocast(self.device, self.runtime.amp)

    def step(self, loss, *optimizers, clip_norm: float = 0.0) -> None:
        """``loss.backward()`` then each optimizer's step; scaled by a GradScaler under fp16.

        ``clip_norm`` > 0 clips the gradient norm of each optimizer's parameters (after unscaling
        under fp16; under DDP the gradients are already averaged, so every rank clips alike).
        """
        import torch

        def clip(o):
            if clip_norm > 0:
                torch.nn.utils.clip_grad_norm_([p for g in o.param_groups for p in g["params"]], clip_norm)

        if self.runtime.amp != "fp16":
            loss.backward()
            for o in optimizers:
                clip(o)
                o.step()
            return
        key = id(optimizers[0])
        scaler = self._scalers.get(key)
        if scaler is None:
            scaler = self._scalers[key] = grad_scaler(self.device, self.runtime.amp)
            if len(self._pending) >= len(self._scalers):
                scaler.load_state_dict(self._pending[len(self._scalers) - 1])
        scaler.scale(loss).backward()
        for o in optimizers:
            if clip_norm > 0:
                scaler.unscale_(o)
                clip(o)
            scaler.step(o)
        scaler.update()

    def scaler_states(self) -> list:
        """GradScaler states in creation order (empty unless fp16), for the resume checkpoint."""
        return [s.state_dict() for s in self._scalers.values()]

    def load_scaler_states(self, states) -> None:
        """Resume the GradScalers of a checkpoint (each applied when its scaler is made)."""
        self._pending = list(states or [])

    def mean(self, values: dict) -> dict:
        """Each float of ``values`` averaged over the ranks (itself in one process)."""
        if not self.active or not values:
            return values
        import torch
        import torch.distributed as td

        dev = self.device if self.cuda else "cpu"
        t = torch.tensor([float(v) for v in values.values()], dtype=torch.float64, device=dev)
        td.all_reduce(t)
        return dict(zip(values, (t / self.dist.world_size).tolist(), strict=True))

    def mean_tensor(self, t):
        """Tensor ``t`` averaged over the ranks (itself in one process): one all-reduce for many values."""
        if not self.active:
            return t
        import torch.distributed as td

        t = t.to(self.device if self.cuda else "cpu").clone()
        td.all_reduce(t)
        return t / self.dist.world_size

    def backend_flags(self):
        """``--cudnn-benchmark`` for the block (restored after); nothing on CPU."""
        return cudnn_benchmark(self.device, self.runtime.cudnn_benchmark)


class RankBatches:
    """This rank's slice of each global batch, in the order one process's shuffled DataLoader draws.

    A ``batch_sampler`` for torch's DataLoader, given the loader's own ``generator``: the
    permutation is drawn from it after the loader's worker seed, exactly where its
    RandomSampler would draw it, cut into global batches of ``batch_size`` (the trailing
    partial batch dropped, as ``drop_last``), of which rank r takes the r-th of ``world``
    equal parts. A split smaller than one batch is one batch, cut to a multiple of ``world``.
    """

    def __init__(self, n: int, batch_size: int, rank: int, world: int, generator):
        self.n, self.batch_size, self.rank, self.world, self.generator = n, batch_size, rank, world, generator

    def __len__(self) -> int:
        return max(1, self.n // self.batch_size)

    def __iter__(self):
        import torch

        perm = torch.randperm(self.n, generator=self.generator).tolist()
        size = self.batch_size if self.n >= self.batch_size else self.n - self.n % self.world
        per = size // self.world
        for b in range(len(self)):
            yield perm[b * size + self.rank * per:b * size + (self.rank + 1) * per]


class EpochBatches:
    """The batches of every epoch for one DataLoader kept over the epochs (persistent workers).

    Epoch e's batches are the ones a fresh shuffled DataLoader with a generator seeded
    ``seed_of(e)`` draws (:class:`RankBatches` after the loader's worker-seed draw: the same
    rows in the same order), each index given as ``(e, i)``: a persistent worker's copy of the
    dataset cannot see an epoch counter set in the main process, the keys carry it. Set
    :attr:`epoch` before iterating the loader.
    """

    def __init__(self, n: int, batch_size: int, rank: int, world: int, seed_of):
        self.n, self.batch_size, self.rank, self.world, self.seed_of = n, batch_size, rank, world, seed_of
        self.epoch = 0

    def __len__(self) -> int:
        return max(1, self.n // self.batch_size)

    def __iter__(self):
        import torch

        epoch = self.epoch
        gen = torch.Generator()
        gen.manual_seed(int(self.seed_of(epoch)))
        torch.empty((), dtype=torch.int64).random_(generator=gen)  # where a fresh loader draws its worker seed
        for batch in RankBatches(self.n, self.batch_size, self.rank, self.world, gen):
            yield [(epoch, i) for i in batch]
