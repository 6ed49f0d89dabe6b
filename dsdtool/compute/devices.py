"""The ``--device`` check (a torch device that exists on this machine, or a ConfigError saying
so), ``--amp``, and the CUDA-only speed-ups the inference commands share: pinned host memory
with non-blocking copies, channels_last for the conv nets, ``cudnn.benchmark``. On CPU each
of them is a no-op."""

from __future__ import annotations

import contextlib

from dsdtool.compute import distributed
from dsdtool.core.errors import ConfigError


def require_device(device: str, flag: str = "--device"):
    """``torch.device(device)``; ConfigError naming ``flag`` if it is not a device or CUDA is absent.

    Under torchrun a bare ``cuda`` is each rank's ``cuda:LOCAL_RANK`` (which must exist); an
    index, ``cuda:K``, is refused: every rank on one GPU is what NCCL cannot run.
    """
    import torch  # lazily: importing this module stays cheap

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"{flag}: {device!r} is not a torch device ({exc}); use cpu or cuda") from None
    if dev.type == "cuda":
        dist = distributed.context()
        if dist.active and dev.index is not None:
            raise ConfigError(f"{flag} {device}: under torchrun every process would use that one GPU, which NCCL "
                              f"refuses; pass {flag} cuda: a bare cuda gives each rank its cuda:LOCAL_RANK "
                              "(choose the GPUs with CUDA_VISIBLE_DEVICES)")
        if not torch.cuda.is_available():
            raise ConfigError(f"{flag} {device}: CUDA is not available on this machine; use {flag} cpu")
        count = torch.cuda.device_count()
        if dev.index is not None and dev.index >= count:
            raise ConfigError(f"{flag} {device}: this machine has {count} CUDA device(s); "
                              f"use cuda:0..cuda:{count - 1}")
        if dist.active and dist.local_rank >= count:
            raise ConfigError(f"{flag} {device}: torchrun's LOCAL_RANK {dist.local_rank} has no GPU of its own "
                              f"(this process sees {count} CUDA device(s)); start at most {count} processes per "
                              "node (--nproc-per-node), or check CUDA_VISIBLE_DEVICES")
    return dev


def check_device(device: str, flag: str = "--device") -> str:
    """``device`` if :func:`require_device` accepts it; ``cpu`` passes without importing torch."""
    if str(device) != "cpu":
        require_device(str(device), flag)
    return str(device)


def is_cuda(device) -> bool:
    """True for ``cuda`` / ``cuda:K`` (a string or a torch.device)."""
    return str(device).startswith("cuda")


def setup_backends(device, cudnn_benchmark: bool = False) -> None:
    """``torch.backends.cudnn.benchmark`` on for a CUDA run that asks for it (fixed input sizes:
    cuDNN times its kernels once and keeps the fastest; results may differ in the last bits)."""
    if cudnn_benchmark and is_cuda(device):
        import torch

        torch.backends.cudnn.benchmark = True


@contextlib.contextmanager
def cudnn_benchmark(device, enabled: bool = False):
    """``torch.backends.cudnn.benchmark`` on for the block of a CUDA run that asks for it (restored
    after); nothing on CPU. :func:`setup_backends` is the same for the rest of a command."""
    if not (enabled and is_cuda(device)):
        yield
        return
    import torch

    was = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = True
    try:
        yield
    finally:
        torch.backends.cudnn.benchmark = was


# cuBLAS picks its reduction order per call unless its workspace is fixed (NVIDIA's cuBLAS
# documentation, "Results reproducibility"); read when the first cuBLAS handle is made.
CUBLAS_DETERMINISTIC = ":4096:8"


def deterministic_cuda_env() -> None:
    """``CUBLAS_WORKSPACE_CONFIG`` set for repeatable cuBLAS results (a value already set is kept).
    Call before any CUDA work of the process (``--deterministic`` does, in the command)."""
    import os

    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", CUBLAS_DETERMINISTIC)


@contextlib.contextmanager
def deterministic(device, strict: bool = False):
    """The block's determinism, restored after (docs/scale_out.md, "Repeatable runs").

    CPU: ``torch.use_deterministic_algorithms(True)``: a seeded fit repeats bit for bit on one
    machine and thread count. CUDA: nothing by default (cuDNN and atomics choose freely: repeatable
    statistically); ``strict`` (``--deterministic``) adds deterministic algorithms, deterministic
    cuDNN and no autotuner, slower. Ops without a deterministic CUDA kernel (bilinear upsampling's
    and reflection/replication padding's backward) still vary; their warnings are not repeated
    at every step (documented instead).
    """
    import warnings

    import torch

    cuda = is_cuda(device)
    if cuda and not strict:
        yield
        return
    was, was_warn = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    cudnn = torch.backends.cudnn
    was_cudnn = (cudnn.deterministic, cudnn.benchmark)
    torch.use_deterministic_algorithms(True, warn_only=True)
    if cuda:
        deterministic_cuda_env()
        cudnn.deterministic, cudnn.benchmark = True, False
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*does not have a deterministic implementation.*")
            yield
    finally:
        torch.use_deterministic_algorithms(was, warn_only=was_warn)
        if cuda:
            cudnn.deterministic, cudnn.benchmark = was_cudnn


MAX_DEFAULT_WORKERS = 8


def default_workers() -> int:
    """DataLoader worker processes for this machine: the CPUs this process may run on, shared by
    the ranks of the node, less one for the main process, at most :data:`MAX_DEFAULT_WORKERS`;
    0 (decoding in the main process, on a read-ahead thread) with 2 CPUs or fewer per rank,
    where one worker measured no faster than none (docs/scale_out.md, "Feeding a GPU")."""
    import os

    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    per_rank = cpus // distributed.context().local_world_size
    return 0 if per_rank <= 2 else min(MAX_DEFAULT_WORKERS, per_rank - 1)


def pin_memory(device) -> bool:
    """Whether DataLoaders feeding ``device`` should pin their batches (CUDA only)."""
    return is_cuda(device)


def to_device(x, device):
    """``x`` on ``device``: a non-blocking copy from pinned memory on CUDA, channels_last for 4-D
    images there (the layout the tensor cores' convolutions want); unchanged on CPU."""
    import torch

    if not is_cuda(device):
        return x
    x = x.to(device, non_blocking=True)
    return x.contiguous(memory_format=torch.channels_last) if x.ndim == 4 else x


def channels_last(module, device):
    """``module`` in channels_last memory format on CUDA (conv nets run faster); unchanged on CPU."""
    import torch

    return module.to(memory_format=torch.channels_last) if is_cuda(device) else module


AMP_CHOICES = ("off", "bf16", "fp16")


def check_amp(amp: str, device: str, flag: str = "--amp") -> str:
    """``amp`` if it is one of :data:`AMP_CHOICES` and works on ``device``; ConfigError otherwise.

    fp16 autocast is for CUDA (on CPU it is slow or unsupported); bf16 works on both.
    """
    if amp not in AMP_CHOICES:
        raise ConfigError(f"{flag}: expected one of {', '.join(AMP_CHOICES)}, got {amp!r}")
    if amp == "fp16" and not str(device).startswith("cuda"):
        raise ConfigError(f"{flag} fp16 needs a CUDA device (got --device {device}); use {flag} bf16 or off on CPU")
    return amp


def autocast(device, amp: str = "off"):
    """The autocast context for ``amp`` on ``device`` (a null context when ``amp`` is off).

    Only the compute dtype changes: what the commands store (the float16 cache, float32
    checkpoints and scores) does not.
    """

    import torch

    if amp == "off":
        return contextlib.nullcontext()
    dev = torch.device(device)
    dtype = torch.bfloat16 if amp == "bf16" else torch.float16
    return torch.autocast(device_type=dev.type, dtype=dtype)


def full_precision(device):
    """A block that computes in float32 whatever ``--amp`` set around it (autocast disabled): for
    the computations whose result a half-precision rounding would change (likelihood regret's
    per-image optimisation, SSD's Gaussian features, the NT-Xent similarities)."""
    import torch

    return torch.autocast(device_type=torch.device(device).type, enabled=False)


def grad_scaler(device, amp: str = "off"):
    """A GradScaler for fp16 training on CUDA; a disabled one (a pass-through) otherwise."""
    import torch

    dev = torch.device(device)
    return torch.amp.GradScaler(dev.type, enabled=(amp == "fp16" and dev.type == "cuda"))
