"""Running under ``torchrun``: this process's rank, the process group, and rank-0-only work.

``torchrun --nproc-per-node N -m dsdtool ...`` (or ``srun torchrun ...`` under Slurm) starts N
copies of the command with ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR`` and
``MASTER_PORT`` set. :func:`context` reads them (one process when they are absent, so every
command runs unchanged without torchrun); :func:`init` joins the process group with the
backend for the device (gloo on CPU, nccl on CUDA) and gives each rank its own GPU
(``cuda:LOCAL_RANK`` when ``--device cuda`` names none). Nothing here schedules anything:
the launcher is PyTorch's.

How each command uses it (docs/scale_out.md): ``extract`` and ``score``
split the samples by rank and rank 0 merges; ``train-mde`` and ``fit``
train with DistributedDataParallel and rank 0 writes.
"""

from __future__ import annotations

import contextlib
import logging
import os
from dataclasses import dataclass

from dsdtool.core.errors import ConfigError, DsdError

log = logging.getLogger(__name__)

ENV_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
# How long a collective waits for the slowest rank. The inference commands wait at their
# gathers while other ranks still extract and while rank 0 merges, which on a large split
# takes hours; a rank that dies is caught sooner by torchrun, which then stops the others.
TIMEOUT_S = 24 * 3600.0


class RankFailed(DsdError):
    """Another rank of the torchrun job failed (its message is in this one's)."""

    exit_code = 1


@dataclass(frozen=True)
class Dist:
    """Where this process stands: ``rank`` of ``world_size`` (0 of 1 without torchrun)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1  # the ranks on this node (they share its CPUs)

    @property
    def active(self) -> bool:
        """True under a launcher with more than one process."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one process that writes shared outputs (configs, logs, checkpoints, merges)."""
        return self.rank == 0

    @property
    def shard(self) -> tuple[int, int]:
        """This rank's shard as the 1-based ``(K, N)`` of ``--shard K/N``."""
        return self.rank + 1, self.world_size


def _env_int(name: str, default: int) -> int:
    text = os.environ.get(name)
    if text is None or text == "":
        return default
    try:
        return int(text)
    except ValueError:
        raise ConfigError(f"environment variable {name}={text!r}: expected an integer (set by torchrun)") from None


def context() -> Dist:
    """This process's rank and world size from torchrun's environment (0 of 1 without it)."""
    world = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local = _env_int("LOCAL_RANK", rank)
    if world < 1 or not 0 <= rank < world:
        raise ConfigError(f"torchrun environment: RANK={rank} WORLD_SIZE={world} is not a rank of the world; "
                          "start the command with torchrun, or unset RANK and WORLD_SIZE")
    return Dist(rank, world, local, max(1, _env_int("LOCAL_WORLD_SIZE", world)))


def rank_device(device: str, dist: Dist | None = None) -> str:
    """The device this rank computes on: a bare ``cuda`` becomes ``cuda:LOCAL_RANK`` under torchrun."""
    dist = dist or context()
    if dist.active and str(device) == "cuda":
        return f"cuda:{dist.local_rank}"
    return str(device)


def backend_for(device: str) -> str:
    """The process-group backend for ``device``: nccl for CUDA, gloo otherwise."""
    return "nccl" if str(device).startswith("cuda") else "gloo"


def is_initialized() -> bool:
    import torch.distributed as td

    return td.is_available() and td.is_initialized()


def init(device: str = "cpu", timeout_s: float = TIMEOUT_S) -> Dist:
    """Join torchrun's process group (once; a no-op in one process); returns :func:`context`.

    The backend follows ``device`` (gloo on CPU, nccl on CUDA); a CUDA rank is pinned to its
    ``cuda:LOCAL_RANK`` first, as nccl needs. Log lines get a ``[rank R/N]`` prefix and ranks
    other than 0 log only warnings and errors.
    """
    dist = context()
    if not dist.active or is_initialized():
        return dist
    import torch
    import torch.distributed as td

    if not td.is_available():
        raise ConfigError("torchrun: this torch build has no torch.distributed; run the command in one process")
    import datetime

    backend = backend_for(device)
    if backend == "nccl":
        torch.cuda.set_device(torch.device(rank_device(device, dist)))
    td.init_process_group(backend=backend, timeout=datetime.timedelta(seconds=timeout_s))
    _rank_logging(dist)
    log.info("torchrun: rank %d of %d joined the %s process group", dist.rank, dist.world_size, backend)
    return dist


def _rank_logging(dist: Dist) -> None:
    # Every rank's log lines start with "[rank R/N]"; ranks other than 0 log warnings and errors only.
    root = logging.getLogger()
    for h in root.handlers:
        fmt = getattr(h.formatter, "_fmt", None) or "%(levelname)s %(name)s: %(message)s"
        if not fmt.startswith("[rank "):
            h.setFormatter(logging.Formatter(f"[rank {dist.rank}/{dist.world_size}] {fmt}"))
        if not dist.is_main:
            h.setLevel(max(h.level, logging.WARNING))


def barrier() -> None:
    """Wait for every rank (a no-op in one process)."""
    if is_initialized():
        import torch.distributed as td

        td.barrier()


def broadcast_object(obj, src: int = 0):
    """``obj`` of rank ``src`` on every rank (itself in one process)."""
    if not is_initialized():
        return obj
    import torch.distributed as td

    box = [obj]
    td.broadcast_object_list(box, src=src)
    return box[0]


def all_gather_object(obj) -> list:
    """Every rank's ``obj``, in rank order (``[obj]`` in one process)."""
    if not is_initialized():
        return [obj]
    import torch.distributed as td

    out: list = [None] * td.get_world_size()
    td.all_gather_object(out, obj)
    return out


# How long :func:`all_gather_when_done` waits: ranks that train for days apart (whole layers per
# rank) finish at very different times; NCCL's watchdog would end the job after TIMEOUT_S.
PATIENT_TIMEOUT_S = 30 * 24 * 3600.0


def all_gather_when_done(obj) -> list:
    """:func:`all_gather_object` through a gloo group with a timeout of :data:`PATIENT_TIMEOUT_S`:
    for ranks that finish their own work at very different times (a rank that dies is caught by
    torchrun, which stops the others). Every rank must call it (the group is made here)."""
    if not is_initialized():
        return [obj]
    import datetime

    import torch.distributed as td

    group = td.new_group(backend="gloo", timeout=datetime.timedelta(seconds=PATIENT_TIMEOUT_S))
    out: list = [None] * td.get_world_size()
    td.all_gather_object(out, obj, group=group)
    td.destroy_process_group(group)
    return out


def agree(ok: bool, message: str) -> None:
    """Raise on every rank if any rank is not ``ok`` (so no rank waits forever in a barrier)."""
    oks = all_gather_object(bool(ok))
    if not all(oks):
        bad = [i for i, o in enumerate(oks) if not o]
        raise ConfigError(f"{message} (rank(s) {', '.join(map(str, bad))})")


def gather_or_raise(fn, what: str = "the command"):
    """``fn()`` on every rank, its results gathered in rank order (``[fn()]`` in one process).

    If any rank raises, every rank raises: the failed rank its own error, the others
    :class:`RankFailed` naming it. So a failure on one rank never leaves the others waiting
    in a later collective.
    """
    if not is_initialized():
        return [fn()]
    err: BaseException | None = None
    try:
        mine = (True, fn())
    except Exception as exc:  # noqa: BLE001 - re-raised below, after the others have heard of it
        err = exc
        mine = (False, str(exc) if isinstance(exc, DsdError) else f"{type(exc).__name__}: {exc}")
    got = all_gather_object(mine)
    if err is not None:
        raise err
    bad = [(r, m) for r, (ok, m) in enumerate(got) if not ok]
    if bad:
        r, m = bad[0]
        raise RankFailed(f"{what}: rank {r} failed: {m}")
    return [m for _, m in got]


def destroy() -> None:
    """Leave the process group (at the end of a command under torchrun)."""
    if is_initialized():
        import torch.distributed as td

        with contextlib.suppress(Exception):
            td.destroy_process_group()


@contextlib.contextmanager
def session(device: str = "cpu"):
    """The process group for one command: :func:`init` on entry, :func:`destroy` on exit if it joined here.

    Yields :func:`context`. In one process it does nothing; a library call that already runs
    inside a joined group (a caller's session) leaves the group to that caller.
    """
    joined = not is_initialized()
    dist = init(device)
    try:
        yield dist
    finally:
        if joined:
            destroy()
