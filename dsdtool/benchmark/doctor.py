"""`dsdtool doctor`: what this machine runs dsdtool with, and (``--run``) whether every stage works
on it and how fast.

:func:`environment` lists the versions (dsdtool, Python, torch and its CUDA, cuDNN and NCCL),
the GPUs and their memory, the CPU and threads, h5py/HDF5 and the optional extras present.
:func:`run_doctor` runs the pipeline end to end on ``--device`` on a tiny synthetic world (the
demo's renderer, a few dozen frames at 64x96): train-mde for one epoch and the same command
again (a finished run: nothing to do), the bare MDE forward (the reference rate), extract, then
each detector fitted and its scores written, without and with ``--amp``, and on a machine with
several GPUs the DDP fits under torchrun on all of them. Each check gives one line: ``ok`` with
its images/s beside the bare forward's and its peak GPU memory, or ``FAIL`` with the error and
its fix. The figures are this machine's; docs/scale_out.md asks for them with a bug report.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import logging
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from dsdtool.benchmark.presets import detector_preset
from dsdtool.compute.devices import check_amp, check_device, is_cuda
from dsdtool.core.errors import ConfigError, DsdError
from dsdtool.core.provenance import cpu_model, git_commit
from dsdtool.data.base import DatasetRef
from dsdtool.detectors.registry import DETECTORS, get_detector

HEIGHT, WIDTH = 64, 96  # the world's frames: the smallest size every detector takes (ts: >= 64)
EXTRAS = ("transformers", "safetensors", "matplotlib", "hypothesis")  # optional packages worth naming
GIB = 2 ** 30


@dataclass(frozen=True)
class DoctorConfig:
    """`dsdtool doctor`: print the environment; ``run``: the end-to-end check on ``device``
    (None: cuda when this machine has it, else cpu). ``frames``: training frames of the tiny
    world (the time the check takes grows with them); ``amp``: the ``--amp`` of the second pass
    (None: bf16 on CPU, fp16 on CUDA; ``off`` skips that pass); ``torchrun``: processes for the
    DDP checks (None: the GPU count when it is > 1, else none; on CPU they are gloo processes);
    ``work_dir``: where the world and the models go (None: a temporary folder, removed after);
    ``detectors``: the ones fitted and scored (default: every registered detector)."""

    run: bool = False
    device: str | None = None
    frames: int = 16
    amp: str | None = None
    torchrun: int | None = None
    work_dir: Path | None = None
    detectors: tuple[str, ...] = tuple(DETECTORS)

    def __post_init__(self):
        for name in self.detectors:
            get_detector(name)  # ConfigError naming the registered ones
        if self.device is not None:
            check_device(self.device)
        if self.frames < 8:
            raise ConfigError(f"--frames: expected >= 8 (one batch of every detector), got {self.frames}")
        if self.amp is not None:
            check_amp(self.amp, self.resolved_device)
        if self.torchrun is not None and self.torchrun not in (0,) and self.torchrun < 2:
            raise ConfigError(f"--torchrun: expected 0 (none) or >= 2 processes, got {self.torchrun}")

    @property
    def resolved_device(self) -> str:
        if self.device is not None:
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    @property
    def resolved_amp(self) -> str:
        return self.amp if self.amp is not None else ("fp16" if is_cuda(self.resolved_device) else "bf16")

    @property
    def resolved_torchrun(self) -> int:
        if self.torchrun is not None:
            return self.torchrun
        if not is_cuda(self.resolved_device):
            return 0
        import torch

        n = torch.cuda.device_count()
        return n if n > 1 else 0


# --- the environment ---------------------------------------------------------------------------


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def environment() -> list[tuple[str, str]]:
    """(label, value) rows: versions, GPUs, CPU, threads, HDF5 and the optional extras."""
    import platform

    import torch

    from dsdtool import __version__
    from dsdtool.cache.reader import hdf5_versions

    rows = [("dsdtool", f"{__version__} (commit {git_commit() or 'unknown: not a checkout'})"),
            ("python", f"{platform.python_version()} ({sys.executable})"), ("platform", platform.platform()),
            ("torch", torch.__version__)]
    cuda = torch.cuda.is_available()
    rows.append(("CUDA", f"built with {torch.version.cuda}; " + ("available" if cuda else "not available")
                 if torch.version.cuda else "none (a CPU build of torch)"))
    cudnn = torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None
    rows.append(("cuDNN", str(cudnn) if cudnn else "none"))
    rows.append(("NCCL", _nccl_version()))
    import torch.distributed as td

    backends = [b for b, ok in (("gloo", td.is_available() and td.is_gloo_available()),
                                ("nccl", td.is_available() and td.is_nccl_available())) if ok]
    rows.append(("torch.distributed", ", ".join(backends) or "not available"))
    for i in range(torch.cuda.device_count() if cuda else 0):
        p = torch.cuda.get_device_properties(i)
        rows.append((f"GPU cuda:{i}", f"{p.name}, {p.total_memory / GIB:.1f} GiB, compute capability "
                     f"{p.major}.{p.minor}, bf16 {'yes' if torch.cuda.is_bf16_supported() else 'no'}"))
    if not cuda:
        rows.append(("GPUs", "none visible" + (f" (CUDA_VISIBLE_DEVICES={os.environ['CUDA_VISIBLE_DEVICES']})"
                                                if "CUDA_VISIBLE_DEVICES" in os.environ else "")))
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    rows.append(("CPU", f"{cpu_model()}: {os.cpu_count()} logical cores, {usable} usable by this process"))
    env = ", ".join(f"{k}={os.environ[k]}" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS") if k in os.environ)
    rows.append(("threads", f"torch {torch.get_num_threads()} intra-op, {torch.get_num_interop_threads()} inter-op"
                 + (f" ({env})" if env else "")))
    h5 = hdf5_versions()
    rows.append(("h5py / HDF5", f"{h5['h5py']} / {h5['hdf5']}"))
    rows += [("numpy", _version("numpy") or "missing"),
             ("opencv", next(filter(None, map(_version, ("opencv-python-headless", "opencv-python"))), "missing"))]
    extras = [f"{name} {_version(name)}" for name in EXTRAS if _version(name)]
    missing = [name for name in EXTRAS if not _version(name)]
    rows.append(("extras", ", ".join(extras) + (f"; not installed: {', '.join(missing)}" if missing else "")))
    return rows


def _nccl_version() -> str:
    import torch

    try:
        v = torch.cuda.nccl.version()
    except Exception:  # noqa: BLE001 - a CPU build has no NCCL; any error means none usable
        return "none"
    return ".".join(map(str, v)) if isinstance(v, tuple) else str(v)


# --- the checks --------------------------------------------------------------------------------


@dataclass
class Check:
    """One line of ``doctor --run``: a stage on this machine, ok or failed (with the fix)."""

    name: str
    ok: bool
    seconds: float = 0.0
    images: int = 0  # images the stage processed (for images/s)
    peak_gib: float | None = None
    error: str = ""
    fix: str = ""

    @property
    def images_per_s(self) -> float | None:
        return self.images / self.seconds if self.ok and self.images and self.seconds > 0 else None


@dataclass
class DoctorReport:
    device: str
    checks: list[Check] = field(default_factory=list)
    bare_images_per_s: float | None = None

    @property
    def ok(self) -> bool:
        return bool(self.checks) and all(c.ok for c in self.checks)


# error text -> the fix to print (the first match wins)
FIXES = (
    ("out of memory", "free the GPU (nvidia-smi) or run doctor with fewer --frames; for real runs lower --batch-size"),
    ("Expected to have finished reduction", "a model keeps parameters its loss never reaches (DDP): report it with "
                                            "this output"),
    ("NCCL", "rerun with NCCL_DEBUG=INFO and send the output; check that each rank sees its own GPU"),
    ("CUDA error", "rerun with CUDA_LAUNCH_BLOCKING=1 --debug and send the output with a bug report"),
    ("torchrun", "install torch with torch.distributed, or run without --torchrun"),
)


def fix_for(exc: BaseException) -> str:
    """The fix printed beside a failed check."""
    if isinstance(exc, DsdError):
        return "the message says what to change"
    text = f"{type(exc).__name__}: {exc}"
    for needle, fix in FIXES:
        if needle in text:
            return fix
    return "rerun `dsdtool --debug doctor --run` and send its output with a bug report"


def check_line(c: Check, bare: float | None) -> str:
    """How ``doctor --run`` prints one check."""
    if not c.ok:
        return f"FAIL  {c.name}: {c.error} -- fix: {c.fix}"
    rate = c.images_per_s
    parts = [f"{c.seconds:6.2f} s"]
    if rate is not None:
        parts.append(f"{rate:8.1f} images/s" + (f" ({rate / bare:.2f}x the bare forward)" if bare else ""))
    if c.peak_gib is not None:
        parts.append(f"peak GPU memory {c.peak_gib:.2f} GiB")
    return f"ok    {c.name:<38} " + ", ".join(parts)


class _Runner:
    """Runs the checks in order, each timed, its peak GPU memory kept and its line emitted."""

    def __init__(self, device: str, emit: Callable[[str], None]):
        self.device, self.emit = device, emit
        self.report = DoctorReport(device)

    def __call__(self, name: str, fn: Callable, images: int = 0, needs=()):
        import torch

        missing = [n for n in needs if n is None]
        if missing:
            self._done(Check(name, False, error="not run: an earlier check it needs failed",
                             fix="fix the first FAIL above"))
            return None
        cuda = is_cuda(self.device)
        if cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        try:
            result = fn()
            if cuda:
                torch.cuda.synchronize()
            check = Check(name, True, time.perf_counter() - t0, images)
        except Exception as exc:  # noqa: BLE001 - every failure becomes a FAIL line with its fix
            result = None
            check = Check(name, False, time.perf_counter() - t0, error=f"{type(exc).__name__}: {exc}".splitlines()[0],
                          fix=fix_for(exc))
        if cuda:
            check.peak_gib = torch.cuda.max_memory_allocated() / GIB
        self._done(check)
        return result if check.ok else None

    def _done(self, check: Check) -> None:
        self.report.checks.append(check)
        self.emit(check_line(check, self.report.bare_images_per_s))


def run_doctor(cfg: DoctorConfig, emit: Callable[[str], None]) -> DoctorReport:
    """The end-to-end check of ``cfg`` (module docstring); each line is passed to ``emit``.

    dsdtool's own warnings are held back meanwhile: at this size every detector is undertrained
    and says so, which is expected here (a failure is a FAIL line, not a warning).
    """
    device = cfg.resolved_device
    check_device(device)
    logger = logging.getLogger("dsdtool")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        if cfg.work_dir is not None:
            Path(cfg.work_dir).mkdir(parents=True, exist_ok=True)
            return _run_all(cfg, device, Path(cfg.work_dir), emit)
        with tempfile.TemporaryDirectory(prefix="dsdtool-doctor.") as tmp:
            return _run_all(cfg, device, Path(tmp), emit)
    finally:
        logger.setLevel(level)


def _run_all(cfg: DoctorConfig, device: str, work: Path, emit) -> DoctorReport:
    run = _Runner(device, emit)
    n = cfg.frames
    world = run("synthetic world", lambda: _world(work / "world", n), images=n + 3)
    mde = run("train-mde (1 epoch)", lambda: _train_mde(world, work / "mde", device), images=n, needs=(world,))
    run("train-mde again (finished: no-op)", lambda: _train_mde(world, work / "mde", device), needs=(mde,))
    bare = run("bare MDE forward (batch 8)", lambda: _bare_forward(work / "mde", device), needs=(mde,))
    if bare:
        run.report.bare_images_per_s = bare
        emit(f"      (the rates below compare with this bare forward: {bare:.1f} images/s)")
    amps = ["off"] + ([cfg.resolved_amp] if cfg.resolved_amp != "off" else [])
    caches = {}
    for amp in amps:
        tag = f"--amp {amp}"
        cache = caches[amp] = run(f"extract ({tag})", lambda a=amp: _extract(world, work / f"cache_{a}", work / "mde",
                                                                             device, a), images=n, needs=(mde,))
        for name in cfg.detectors:
            folder = work / f"models_{amp}" / name
            fitted = run(f"fit {name} ({tag})", lambda nm=name, f=folder, c=cache, a=amp: _fit(nm, c, f, device, a),
                         images=n * _epochs(name), needs=(cache,))
            run(f"score {name} ({tag})", lambda nm=name, f=folder, c=cache, a=amp: _score(nm, c, f, work, device, a),
                images=n, needs=(fitted,))
    procs = cfg.resolved_torchrun
    if procs:
        for name in [d for d in ("ts", "ssd", "i2i") if d in cfg.detectors]:
            run(f"fit {name} under torchrun ({procs} processes)",
                lambda nm=name: _torchrun_fit(nm, caches["off"], work / "torchrun" / nm, device, procs),
                images=n * _epochs(name), needs=(caches["off"],))
    elif is_cuda(device):
        emit("      torchrun: skipped (one GPU; DDP needs several)")
    return run.report


# --- the stages ----------------------------------------------------------------------------


def _world(root: Path, frames: int) -> dict:
    from dsdtool.data.synth.build import SynthConfig, synthesize

    m = synthesize(SynthConfig(out=root, world="driving", fmt="kitti", frames=frames, val_frames=3, test_frames=1,
                               seq_frames=max(8, frames // 2), height=HEIGHT, width=WIDTH, conditions=("clear",),
                               stereo=False, quiet=True))
    return {"root": Path(m["root"]), "train": str(m["splits"]["train"])}


def _train_mde(world: dict, out: Path, device: str) -> dict:
    from dsdtool.models.train_mde import TrainMDEConfig, train_mde

    return train_mde(TrainMDEConfig(data=DatasetRef("kitti", world["root"], world["train"]), out=out, epochs=1,
                                    lr=1e-3, height=HEIGHT, width=WIDTH, batch_size=8, device=device, seed=0),
                     quiet=True)


def _bare_forward(mde_dir: Path, device: str, batch: int = 8, iters: int = 5) -> float:
    import torch

    from dsdtool.models import load_mde

    mde = load_mde(mde_dir, device=device)
    x = torch.rand(batch, 3, HEIGHT, WIDTH, device=device)
    with torch.no_grad():
        mde.predict_disp(x)
        if is_cuda(device):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(iters):
            mde.predict_disp(x)
        if is_cuda(device):
            torch.cuda.synchronize()
    return batch * iters / (time.perf_counter() - t0)


def _extract(world: dict, out: Path, mde_dir: Path, device: str, amp: str) -> Path:
    from dsdtool.cache.extract import ExtractConfig, extract

    path = extract(ExtractConfig(data=DatasetRef("kitti", world["root"], world["train"]), out=out, mde=mde_dir,
                                 layers=("X0", "stem", "X1", "X2", "X3", "X4"), batch_size=8, device=device,
                                 amp=amp), quiet=True)
    return Path(path)


def _epochs(name: str) -> int:
    return int(_preset(name).get("epochs", 0))


def _preset(name: str) -> dict:
    p = detector_preset(name, "tiny")
    if name == "i2i":
        p["layer"] = "X3"
    return p


def _fit(name: str, cache: Path, folder: Path, device: str, amp: str) -> dict:
    from dsdtool.detectors.fitting import BaselineFitConfig, TrainI2IConfig, fit_baseline, train_i2i

    base = get_detector(name)().cfg
    det_cfg = dataclasses.replace(base, **_preset(name))
    if name == "i2i":
        return train_i2i(TrainI2IConfig(cache=cache, out=folder, layers=("X3",), i2i=det_cfg, device=device, amp=amp),
                         quiet=True)[0]
    return fit_baseline(BaselineFitConfig(name=name, cache=cache, out=folder, detector=det_cfg, device=device, amp=amp),
                        quiet=True)


def _score(name: str, cache: Path, folder: Path, work: Path, device: str, amp: str) -> dict:
    from dsdtool.scoring.run import ScoreConfig, run_score

    return run_score(ScoreConfig(cache=cache, model=folder, detector=name, out=work / f"scores_{amp}.csv",
                                 device=device, amp=amp, batch_size=8), quiet=True)


def _torchrun_fit(name: str, cache: Path, out: Path, device: str, procs: int) -> None:
    """``fit NAME`` under ``torchrun --nproc-per-node procs`` (a bare cuda: one GPU per rank)."""
    preset = _preset(name)
    batch = int(preset.get("batch_size", 8))
    batch -= batch % procs
    opts = [a for k, v in preset.items() if k not in ("batch_size", "layer")
            for a in ("--opt", f"{k}={','.join(map(str, v)) if isinstance(v, tuple) else v}")]
    layer = ["--layer", "3"] if name == "i2i" else []
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(procs), "-m",
           "dsdtool", "--quiet", "fit", name, "--cache", str(cache), *layer, "--batch-size", str(max(batch, procs)),
           *opts, "--device", "cuda" if is_cuda(device) else "cpu", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    if proc.returncode != 0:
        tail = [ln for ln in proc.stderr.splitlines() if "error" in ln.lower()] or proc.stderr.splitlines()[-1:]
        raise RuntimeError(f"torchrun fit {name} exited {proc.returncode}: {tail[0] if tail else ''}")


def verdict(report) -> str:
    """The closing line of a doctor run; ChecksFailed (exit 1) with that line when a check failed."""
    from dsdtool.core.errors import ChecksFailed

    failed = [c for c in report.checks if not c.ok]
    line = (f"{len(report.checks) - len(failed)} of {len(report.checks)} checks passed"
            + (f"; first failure: {failed[0].name}" if failed else ""))
    if failed:
        raise ChecksFailed(line)
    return line
