"""The one training loop every detector model goes through, and batches from a feature cache.

What varies between models (pix2pix GAN, VAEs, SimCLR, the self-teaching student) is a
:class:`TrainTask`: its modules, optimizers, per-epoch schedulers and one ``step(batch)``
function returning its losses. :func:`run_training` owns epochs, shuffling, seeding, the
progress bar, the history and the per-epoch checkpoint (modules + optimizer + scheduler
state): rerunning an interrupted fit with the same config continues from the last finished
epoch and gives the same result as an uninterrupted run on the same device.

Every optimisation step is logged (:class:`TrainHistory`'s ``steps``: epoch, step, each loss,
lr, seconds since the fit began); the fitted detector writes them to ``train_log.csv``. On the
CPU training runs with ``torch.use_deterministic_algorithms(True)`` (restored afterwards), so a
seeded fit repeats bit for bit on one machine and thread count; on CUDA only with
``--deterministic`` (:func:`dsdtool.compute.devices.deterministic` says what that covers).

Under torchrun a :class:`~dsdtool.compute.parallel.Parallel` shares the fit between the ranks:
``batch_size`` is the global batch, each rank trains on its slice of every batch of the
single-process order, the logged losses are the mean over ranks, every rank resumes from the
same checkpoint and only rank 0 writes it (docs/scale_out.md, "Training under torchrun").
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dsdtool.compute.devices import deterministic, is_cuda
from dsdtool.compute.prefetch import prefetch
from dsdtool.core.errors import CheckpointError
from dsdtool.core.outputs import atomic_path
from dsdtool.core.progress import bar

if TYPE_CHECKING:
    import torch

    from dsdtool.compute.parallel import Parallel

log = logging.getLogger(__name__)

CHECKPOINT_FILE = "checkpoint.pt"
PRELOAD_MAX_BYTES = 2 << 30  # caches smaller than this (as float32) are read into memory once
LOG_EVERY = 50  # steps between reads of the logged losses (a GPU sync and, under DDP, an all-reduce each)


def fingerprint(payload: dict) -> str:
    """sha256 of a JSON-able dict (config + training data identity)."""
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


def epoch_seed(seed: int, epoch: int) -> int:
    """A per-epoch seed, so a resumed run draws exactly what an uninterrupted one would."""
    return (int(seed) * 1_000_003 + int(epoch) * 7919) % (2 ** 31)


class CacheBatches:
    """Training batches of cache datasets as float32 tensors on ``device``.

    Small caches (< ``preload_max_bytes`` as float32; None: :data:`PRELOAD_MAX_BYTES`) are read
    once into memory: on a GPU into its memory in the cache's dtype (float16), so that a batch is
    an index on the device, widened there. Larger ones stream from the HDF5 file: the next batches
    are read, widened (CPU) or pinned in the cache's dtype (GPU: half the bytes to copy, widened
    after the copy) on a background thread. Each epoch is a seeded permutation; a trailing batch
    of a single sample is dropped (BatchNorm).

    With ``par`` under torchrun, ``batch_size`` is the global batch and each epoch yields this
    rank's slice of every global batch (a trailing batch that does not split evenly between
    the ranks is dropped).
    """

    def __init__(self, cache, names: tuple[str, ...], batch_size: int, *, device: str = "cpu",
                 preload_max_bytes: int | None = None, transform: Callable | None = None,
                 par: Parallel | None = None, read_ahead: int = 2):
        self.cache, self.names, self.batch_size = cache, tuple(names), int(batch_size)
        self.device, self.transform, self.par, self.read_ahead = device, transform, par, int(read_ahead)
        self.cuda = is_cuda(device)
        self.n = cache.n
        per_row = sum(int(np.prod(cache.shape(nm))) * 4 for nm in self.names)
        budget = PRELOAD_MAX_BYTES if preload_max_bytes is None else preload_max_bytes
        self.arrays = None
        if per_row * self.n <= budget:
            if self.cuda:
                import torch

                self.arrays = {nm: torch.from_numpy(cache.read(nm, slice(None), stored=True)).to(device)
                               for nm in self.names}
            else:
                self.arrays = {nm: cache.read(nm, slice(None)) for nm in self.names}

    @property
    def streams(self) -> bool:
        """True when the batches are read from the file as the epoch goes (the cache is over budget)."""
        return self.arrays is None

    def __len__(self) -> int:
        full, rest = divmod(self.n, self.batch_size)
        if self.par is not None and self.par.active:
            return full + (1 if rest and self.par.splits_evenly(rest) else 0)
        return full + (1 if rest > 1 or (rest == 1 and full == 0) else 0)

    def _rows(self, seed: int) -> list[np.ndarray]:
        perm = np.random.default_rng(seed).permutation(self.n)
        chunks = [perm[i:i + self.batch_size] for i in range(0, self.n, self.batch_size)]
        if self.par is not None and self.par.active:
            if chunks and not self.par.splits_evenly(chunks[-1].size):
                chunks = chunks[:-1]
            return [self.par.rows(c) for c in chunks]
        if len(chunks) > 1 and chunks[-1].size == 1:
            chunks = chunks[:-1]
        return chunks

    def _host(self, rows: np.ndarray) -> dict[str, torch.Tensor]:
        """One streamed batch in host memory (on the read-ahead thread): float32 for the CPU;
        the cache's dtype, pinned, for a GPU. FeatureCache.read reads the sorted unique rows and
        returns them in the order asked."""
        import torch

        host = {nm: torch.from_numpy(self.cache.read(nm, rows, stored=self.cuda)) for nm in self.names}
        return {k: v.pin_memory() for k, v in host.items()} if self.cuda else host

    def _on_device(self, host: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if self.cuda:
            host = {k: v.to(self.device, non_blocking=True).float() for k, v in host.items()}
        return self.transform(host) if self.transform is not None else host

    def _preloaded(self, rows: np.ndarray) -> dict[str, torch.Tensor]:
        import torch

        if self.cuda:
            idx = torch.from_numpy(rows).to(self.device, non_blocking=True)
            out = {nm: a.index_select(0, idx).float() for nm, a in self.arrays.items()}
        else:
            out = {nm: torch.from_numpy(np.ascontiguousarray(a[rows])) for nm, a in self.arrays.items()}
        return self.transform(out) if self.transform is not None else out

    def epoch(self, seed: int) -> Iterator[dict[str, torch.Tensor]]:
        """The batches of one epoch in the order given by ``seed``."""
        chunks = self._rows(seed)
        if self.arrays is not None:
            for rows in chunks:
                yield self._preloaded(rows)
            return
        reads = map(self._host, chunks)
        yield from map(self._on_device, prefetch(reads, self.read_ahead) if self.read_ahead > 0 else reads)


class TrainHistory(list):
    """The per-epoch history rows (a list, as before) plus ``steps``: one row per optimisation step."""

    def __init__(self, epochs=(), steps=()):
        super().__init__(epochs)
        self.steps: list[dict] = list(steps)


@dataclass
class TrainTask:
    """What one kind of model brings to :func:`run_training`.

    step(batch) runs one optimisation step and returns its losses (floats, or 0-d tensors left on
    the device: :func:`run_training` reads them every :data:`LOG_EVERY` steps); schedulers are
    stepped once per epoch; ``lr_of`` names the optimizer whose LR the history records.
    """

    modules: dict[str, torch.nn.Module]
    optimizers: dict[str, torch.optim.Optimizer]
    step: Callable[[dict[str, torch.Tensor]], dict[str, float]]
    schedulers: dict[str, object] = field(default_factory=dict)
    lr_of: str | None = None


def _save_checkpoint(path: Path, task: TrainTask, epoch: int, history: TrainHistory, fp: str,
                     scalers: list | None = None) -> None:
    import torch

    state = {
        "epoch": epoch, "fingerprint": fp, "history": list(history), "steps": history.steps,
        "modules": {k: m.state_dict() for k, m in task.modules.items()},
        "optimizers": {k: o.state_dict() for k, o in task.optimizers.items()},
        "schedulers": {k: s.state_dict() for k, s in task.schedulers.items()},
    }
    if scalers:  # fp16 GradScalers (their loss scale); absent otherwise, as before
        state["scalers"] = scalers
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def _load_checkpoint(path: Path, task: TrainTask, fp: str, device: str,
                     par: Parallel | None = None) -> tuple[int, TrainHistory]:
    import torch

    try:
        state = torch.load(path, map_location="cpu", weights_only=True)  # load_state_dict places each tensor
    except Exception as exc:  # noqa: BLE001 - a damaged file can raise anything from the unpickler
        raise CheckpointError(f"{path}: unreadable checkpoint ({exc}); delete it or pass --restart") from None
    if state.get("fingerprint") != fp:
        raise CheckpointError(
            f"{path}: made with another config or training cache; rerun with the same options, "
            "pass --restart to start over, or use another --out"
        )
    for k, m in task.modules.items():
        m.load_state_dict(state["modules"][k])
    for k, o in task.optimizers.items():
        o.load_state_dict(state["optimizers"][k])
    for k, s in task.schedulers.items():
        s.load_state_dict(state["schedulers"][k])
    if par is not None:
        par.load_scaler_states(state.get("scalers"))
    return int(state["epoch"]), TrainHistory(state.get("history", []), state.get("steps", []))


def run_training(task: TrainTask, batches: CacheBatches, *, epochs: int, seed: int,
                 work_dir: Path | None = None, fp: str = "", restart: bool = False,
                 quiet: bool = True, description: str = "train", device: str = "cpu",
                 par: Parallel | None = None) -> TrainHistory:
    """Train ``task`` for ``epochs`` epochs over ``batches``; returns the per-epoch history.

    With ``work_dir`` a checkpoint is written after every epoch and resumed from on rerun
    (same ``fp`` required). History rows: epoch, mean of each loss, lr, seconds, samples/s;
    ``.steps`` of the result: epoch, step, each loss, lr, seconds (cumulative) per step.
    ``par`` (under torchrun): losses averaged over ranks, every rank resumes from the same
    checkpoint, rank 0 alone writes it; the wrapped modules get plain BatchNorm back at the end.
    """
    strict = par is not None and par.runtime.deterministic
    with deterministic(device, strict), (par.backend_flags() if par is not None else _null()):
        try:
            return _run_training(task, batches, epochs=epochs, seed=seed, work_dir=work_dir, fp=fp, restart=restart,
                                 quiet=quiet, description=description, device=device, par=par)
        finally:
            if par is not None:
                par.release()


@contextmanager
def _null():
    yield


def _run_training(task: TrainTask, batches: CacheBatches, *, epochs: int, seed: int, work_dir: Path | None,
                  fp: str, restart: bool, quiet: bool, description: str, device: str,
                  par: Parallel | None) -> TrainHistory:
    import torch

    main = par is None or par.dist.is_main  # the one process that writes the checkpoint
    world = par.dist.world_size if par is not None and par.active else 1
    ckpt = Path(work_dir) / CHECKPOINT_FILE if work_dir is not None else None
    start, history = 0, TrainHistory()
    if ckpt is not None:
        if main:
            ckpt.parent.mkdir(parents=True, exist_ok=True)
        if ckpt.exists() and not restart:
            start, history = _load_checkpoint(ckpt, task, fp, device, par)
            if start < epochs:
                log.info("%s: resuming at epoch %d of %d", ckpt, start + 1, epochs)
    per_epoch = len(batches)
    with bar(description, epochs * per_epoch, quiet=quiet or not main, completed=start * per_epoch) as b:
        for epoch in range(start, epochs):
            torch.manual_seed(epoch_seed(seed, epoch))
            for m in task.modules.values():
                m.train()
            sums: dict[str, float] = {}
            steps, samples, t0 = 0, 0, time.perf_counter()
            base = history.steps[-1]["seconds"] if history.steps else 0.0
            pending: list[tuple[dict, dict]] = []  # steps whose losses are not read yet
            label = f"ep {epoch + 1}/{epochs}"
            for batch in batches.epoch(epoch_seed(seed, epoch)):
                losses = task.step(batch)
                steps += 1
                row = {"epoch": epoch + 1, "step": len(history.steps) + 1, **dict.fromkeys(losses)}
                if task.lr_of is not None:
                    row["lr"] = task.optimizers[task.lr_of].param_groups[0]["lr"]
                row["seconds"] = round(base + time.perf_counter() - t0, 4)
                history.steps.append(row)
                pending.append((row, losses))
                samples += int(next(iter(batch.values())).shape[0]) * world
                b.advance(1)
                if len(pending) >= LOG_EVERY:
                    _read_pending(pending, sums, par, world, b, label)
            _read_pending(pending, sums, par, world, b, label)
            dt = time.perf_counter() - t0
            rec = {"epoch": epoch + 1, **{k: v / max(steps, 1) for k, v in sums.items()},
                   "seconds": round(dt, 3), "samples_per_s": round(samples / dt, 2) if dt > 0 else None}
            if task.lr_of is not None:
                rec["lr"] = task.optimizers[task.lr_of].param_groups[0]["lr"]
            for s in task.schedulers.values():
                s.step()
            history.append(rec)
            log.info("%s epoch %d/%d: %s", description, epoch + 1, epochs,
                     ", ".join(f"{k} {v:.4g}" for k, v in rec.items() if isinstance(v, float)))
            if ckpt is not None and main:
                _save_checkpoint(ckpt, task, epoch + 1, history, fp, par.scaler_states() if par is not None else None)
    total_steps = epochs * per_epoch
    if total_steps < 200:
        log.warning("%s: only %d optimisation steps in total; the model is likely undertrained "
                    "(raise --epochs for small caches)", description, total_steps)
    return history


def _read_pending(pending: list[tuple[dict, dict]], sums: dict, par, world: int, b, label: str) -> None:
    """Read the pending steps' losses (:func:`_read_losses`) into their rows, the epoch's sums and
    the progress bar; empties ``pending``."""
    read = _read_losses(pending, par, world)
    for row_losses in read:
        for k, v in row_losses.items():
            sums[k] = sums.get(k, 0.0) + v
    if read:
        b.set_info(f"{label} " + " ".join(f"{k} {v:.4g}" for k, v in read[-1].items()))
    pending.clear()


def _read_losses(pending: list[tuple[dict, dict]], par: Parallel | None, world: int) -> list[dict[str, float]]:
    """The losses of the ``pending`` steps as floats (each step's row filled in too), read at once.

    A step returns its losses as floats or as 0-d tensors left on the device: reading a tensor
    waits for the GPU, so the steps' tensors are stacked and read in one go (one wait, and under
    torchrun one all-reduce for the mean over the ranks, per :data:`LOG_EVERY` steps).
    """
    import torch

    if not pending:
        return []
    values = [v for _, losses in pending for v in losses.values()]
    tensors = [v for v in values if torch.is_tensor(v)]
    dev = torch.device(par.device) if world > 1 and par.cuda else tensors[0].device if tensors and world == 1 \
        else torch.device("cpu")
    floats = torch.tensor([float(v) for v in values if not torch.is_tensor(v)], dtype=torch.float64).to(dev)
    # one stack of the 0-d tensors (stack promotes mixed dtypes), widened once: values unchanged
    stacked = torch.stack(tensors).detach().to(dev, torch.float64) if tensors else floats[:0]
    flat = torch.cat([stacked.reshape(-1), floats])
    if world > 1:
        flat = par.mean_tensor(flat)
    got = flat.tolist()
    it_t, it_f = iter(got[:len(tensors)]), iter(got[len(tensors):])
    out = []
    for row, losses in pending:
        read = {k: next(it_t) if torch.is_tensor(v) else next(it_f) for k, v in losses.items()}
        row.update(read)
        out.append(read)
    return out


def remove_checkpoint(work_dir: Path | None) -> None:
    """Delete the resume checkpoint once the fitted detector is saved (it holds optimizer state)."""
    if work_dir is not None:
        p = Path(work_dir) / CHECKPOINT_FILE
        if p.exists():
            p.unlink()
