"""`dsdtool doctor`: this machine's environment, and with --run a short end-to-end check of every
stage on --device (one line per check: ok with images/s and peak GPU memory, or FAIL with the fix)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dsdtool.benchmark.doctor import DoctorConfig, environment, run_doctor, verdict
from dsdtool.commands.common import build, items_or_none, opt

app = typer.Typer()  # doctor: a top-level command


@app.command("doctor")
def doctor(
    run: Annotated[bool | None, opt(DoctorConfig, "run", "--run", help="Also run every stage end to end on a tiny "
                                    "synthetic world (minutes on a CPU, less on a GPU).")] = None,
    device: Annotated[str | None, opt(DoctorConfig, "device", "--device", help="cpu, cuda or cuda:K (default: cuda "
                                       "when this machine has it, else cpu).")] = None,
    frames: Annotated[int | None, opt(DoctorConfig, "frames", "--frames", help="Training frames of the tiny world.")] = None,
    amp: Annotated[str | None, opt(DoctorConfig, "amp", "--amp", help="The second pass's --amp (default: bf16 on "
                                    "CPU, fp16 on CUDA; off: one pass).")] = None,
    torchrun: Annotated[int | None, opt(DoctorConfig, "torchrun", "--torchrun", help="Processes for the DDP checks "
                                         "under torchrun (default: the GPU count when > 1, else none; 0: none).")] = None,
    work_dir: Annotated[Path | None, opt(DoctorConfig, "work_dir", "--work-dir", help="Keep the world and models "
                                          "here (default: a temporary folder, removed).")] = None,
    detectors: Annotated[str | None, opt(DoctorConfig, "detectors", "--detectors", help="Comma list of the "
                                          "detectors to fit and score (default: all).")] = None,
):
    """What dsdtool runs with here; --run: does every stage work on --device, and how fast.

    Exit 0 when every check passes, 1 when one fails (its line says the fix). Send the whole
    output with a bug report.
    """
    cfg = build(DoctorConfig, run=run, device=device, frames=frames, amp=amp, torchrun=torchrun, work_dir=work_dir,
                detectors=items_or_none(detectors))
    for label, value in environment():
        typer.echo(f"{label + ':':<20} {value}")
    if not cfg.run:
        return
    typer.echo(f"\nend-to-end check on {cfg.resolved_device} ({cfg.frames} frames at 64x96):")
    report = run_doctor(cfg, typer.echo)
    typer.echo("")
    typer.echo(verdict(report))  # a failed check: ChecksFailed, exit 1, the same line on stderr
