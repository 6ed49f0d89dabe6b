"""`dsdtool demo`: the whole DSD evaluation on the built-in synthetic data, one command."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dsdtool.benchmark.demo import DEMO_SIZES, DEMO_WORLDS, DemoConfig, run_demo
from dsdtool.commands.common import (
    DEVICE_HELP,
    SEED_HELP,
    Quiet,
    build,
    choice,
    items_or_none,
    opt,
    quiet,
)
from dsdtool.models.train_mde import MDE_ARCHS

app = typer.Typer()  # demo: a top-level command

World = choice("DemoWorld", DEMO_WORLDS)
Size = choice("DemoSize", DEMO_SIZES)
MDEArch = choice("DemoMDEArch", MDE_ARCHS)


@app.command("demo")
def demo(
    out: Annotated[Path | None, opt(DemoConfig, "out", "--out", help="Output folder (everything lands here).")] = None,
    world: Annotated[World | None, opt(DemoConfig, "world", "--world", help="driving (KITTI-format data) or drone (Mid-Air format).")] = None,
    size: Annotated[Size | None, opt(DemoConfig, "size", "--size", help="small (the quick look: a smoke run, 6-8 min on 2 cores), bench (ranks detectors: 300 + 300 images per split, graded shifts, ~50 min per seed on 2 cores), paper (640x192, seed epochs, GPU) or tiny.")] = None,
    detectors: Annotated[str | None, opt(DemoConfig, "detectors", "--detectors", help="Comma list of detectors (the paper's set); imgdec, post, drop, log may be added (minutes each on a CPU).")] = None,
    layer: Annotated[int | None, opt(DemoConfig, "table_layer", "--layer", help="I2I layer shown in the per-method table.")] = None,
    device: Annotated[str | None, opt(DemoConfig, "device", "--device", help=DEVICE_HELP)] = None,
    seed: Annotated[int | None, opt(DemoConfig, "seed", "--seed", help=SEED_HELP)] = None,
    workers: Annotated[int | None, opt(DemoConfig, "workers", "--workers", help="Processes for rendering the synthetic data.")] = None,
    world_dir: Annotated[Path | None, opt(DemoConfig, "world_dir", "--world-dir", help="Keep the world's stages (data, MDE, calibration, caches) here, shared by runs of other --seed (default: in --out).")] = None,
    world_seed: Annotated[int | None, opt(DemoConfig, "world_seed", "--world-seed", help="Seed of the world and the MDE (default: --seed; then --seed seeds the detectors only).")] = None,
    mde_arch: Annotated[MDEArch | None, opt(DemoConfig, "mde_arch", "--mde-arch", help="The depth network train-mde trains: resnet (Monodepth2) or vit-dpt (a small ViT + DPT; the hf extra); a vit-dpt run keeps its MDE, calibration and caches under WORLD/vit-dpt.")] = None,
    plots: Annotated[bool | None, opt(DemoConfig, "plots", "--plots/--no-plots", help="Draw the report's figures (--no-plots: tables only; `dsdtool report plots` draws them later).")] = None,
    quiet_: Quiet = False,
):
    """The whole DSD evaluation on the built-in synthetic data, one command (resumes on rerun)."""
    cfg = build(DemoConfig, out=out, world=world, size=size, detectors=items_or_none(detectors), table_layer=layer,
                device=device, seed=seed, workers=workers, world_dir=world_dir, world_seed=world_seed, mde_arch=mde_arch,
                plots=plots)
    summary = run_demo(cfg, quiet=quiet(quiet_))
    md = summary["tables"]
    for name in sorted(md):
        if name.endswith(".md") and name != "tables.md" and ("layers" in name or "methods" in name):
            typer.echo(Path(md[name]).read_text())
    typer.echo(f"stage seconds: {summary['stage_seconds']} (total {sum(summary['stage_seconds'].values()) - summary['stage_seconds'].get('baselines', 0):.0f} s; "
               f"machine reference: bare ResNet-18 at 320x96 ran {' / '.join(map(str, summary['reference_images_per_s']))} images/s before / after)")
    if summary["stage_seconds"] != summary["stage_seconds_when_run"]:
        typer.echo(f"stage seconds when they ran (reused stages took no time now): {summary['stage_seconds_when_run']}")
    typer.echo(f"all outputs under {summary['out']} (tables/, plots/, scores.csv, models/, config.json)")
    mon = summary.get("monitor") or {}
    if "detection_delay" in mon:
        delay = mon["detection_delay"]
        typer.echo(f"monitor (i2i {mon['layer']}, k-of-n 3/5, threshold at 95 % ID TPR) on clear -> fog at frame "
                   f"{mon['onset']} -> clear at frame {mon['end']}: "
                   + (f"alarm {delay} frame(s) after the onset" if delay is not None else "the shift was not detected")
                   + (f", cleared {mon['clearing_delay']} frame(s) after it" if mon.get("clearing_delay") is not None else "")
                   + f"; {mon['false_alarms']} false alarm(s) on {2 * mon['onset']} ID frames; latency p50 "
                   f"{mon['latency_ms_p50']} ms ({mon['summary']})")
    if summary.get("notice"):
        typer.echo(summary["notice"])
