"""`dsdtool monitor`: a depth network and a fitted detector on a live stream, with an alarm
(library side: dsdtool.monitor.run; the options are fields of MonitorConfig)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from dsdtool.commands.common import (
    DEVICE_HELP,
    MDE_FORMAT_HELP,
    MDE_HELP,
    MDE_NORMALIZE_HELP,
    MDE_OUTPUT_HELP,
    MDE_SIZE_HELP,
    SEED_HELP,
    TAPS_HELP,
    Quiet,
    build,
    opt,
    option,
    quiet,
)
from dsdtool.monitor.run import MonitorConfig, run_monitor

app = typer.Typer()  # monitor: a top-level command

C = MonitorConfig


@app.command("monitor")
def monitor(
    source: Annotated[str, option("--source", help="A folder of frames (sorted by name), a quoted glob, a video file, or a camera index.")],
    model: Annotated[Path, option("--model", help="The fitted detector folder (the --out of `dsdtool fit NAME`), or an exported FILE.onnx.")],
    out: Annotated[Path, option("--out", help="Folder for frames.csv, events.csv, summary.json (a rerun continues there).")],
    mde: Annotated[Path | None, opt(C, "mde", "--mde", help=MDE_HELP)] = None,
    detector: Annotated[str | None, opt(C, "detector", "--detector", help="The detector the model is (i2i, vae, ssd, ts, lr, imgdec, post, drop, log).")] = None,
    layer: Annotated[str | None, opt(C, "layer", "--layer", help="The layer, where the model folder holds one detector per layer (i2i: X0..X4).")] = None,
    variant: Annotated[str | None, opt(C, "variant", "--variant", help="The score variant to decide on (default: the detector's first, e.g. X3-mean).")] = None,
    threshold: Annotated[float | None, opt(C, "threshold", "--threshold", help="The score above which a frame is flagged.")] = None,
    threshold_from: Annotated[str | None, opt(C, "threshold_from", "--threshold-from", help="'val' (the model's own val_scores.csv) or an ID validation scores.csv: the score at --tpr ID acceptance (default: val when the model has it).")] = None,
    tpr: Annotated[float | None, opt(C, "tpr", "--tpr", help="ID acceptance of the threshold: 95 (percent) or 0.95 (the tables' FPR95 point).")] = None,
    alarm: Annotated[str | None, opt(C, "alarm", "--alarm", help="k-of-n:K/N (K of the last N frames above) or cusum:H[,K[,CAP]] (CUSUM of the standardised score; CAP bounds how long it stays on after a shift).")] = None,
    gt: Annotated[Path | None, opt(C, "gt", "--gt", help="Ground truth: a cache .h5 with gt_depth (row k = frame k) or a folder of <frame>.npy / 16-bit .png depth maps.")] = None,
    hazard: Annotated[str | None, opt(C, "hazard", "--hazard", help="When a frame is hazardous (with --gt): METRIC>VALUE or METRIC<VALUE.")] = None,
    onsets: Annotated[str | None, opt(C, "onsets", "--onsets", help="Known shifts START[:END],... (frame numbers): detection delay and false alarms.")] = None,
    overlay: Annotated[bool | None, opt(C, "overlay", "--overlay", help="Write overlay/<frame>.png strips: image | depth | map | alarm.")] = None,
    strict: Annotated[bool | None, opt(C, "strict", "--strict", help="Refuse a frame of another size than the first (default: resized, with a warning).")] = None,
    limit: Annotated[int | None, opt(C, "limit", "--limit", help="Stop after this many frames (counted from frame 0).")] = None,
    device: Annotated[str | None, opt(C, "device", "--device", help=DEVICE_HELP)] = None,
    seed: Annotated[int | None, opt(C, "seed", "--seed", help=SEED_HELP)] = None,
    overwrite: Annotated[bool | None, opt(C, "overwrite", "--overwrite", help="Start again in --out instead of continuing a run there.")] = None,
    mde_format: Annotated[str | None, opt(C, "mde_format", "--mde-format", help=MDE_FORMAT_HELP)] = None,
    taps: Annotated[str | None, opt(C, "taps", "--taps", help=TAPS_HELP)] = None,
    mde_size: Annotated[str | None, opt(C, "mde_size", "--mde-size", help=MDE_SIZE_HELP)] = None,
    mde_output: Annotated[str | None, opt(C, "mde_output", "--mde-output", help=MDE_OUTPUT_HELP)] = None,
    mde_normalize: Annotated[str | None, opt(C, "mde_normalize", "--mde-normalize", help=MDE_NORMALIZE_HELP)] = None,
    quiet_: Quiet = False,
):
    """Monitor a stream: per frame the depth, the detector's score and an alarm (docs/deployment.md).

    The threshold comes from ID validation data only (the model's val_scores.csv at --tpr, or
    --threshold). Writes OUT/frames.csv row by row (a killed run keeps every finished frame; a
    rerun continues), OUT/events.csv and OUT/summary.json; Ctrl-C stops with everything written.
    """
    cfg = build(MonitorConfig, source=source, model=model, out=out, mde=mde, detector=detector, layer=layer,
                variant=variant, threshold=threshold, threshold_from=threshold_from, tpr=tpr, alarm=alarm, gt=gt,
                hazard=hazard, onsets=onsets, overlay=overlay, strict=strict, limit=limit, device=device, seed=seed,
                overwrite=overwrite, mde_format=mde_format, taps=taps, mde_size=mde_size, mde_output=mde_output,
                mde_normalize=mde_normalize)
    s = run_monitor(cfg, quiet=quiet(quiet_))
    lat = s["latency_ms"]
    line = (f"{cfg.out}: {s['frames']} frames ({s['errors']} unreadable), {s['alarms_raised']} alarm(s) raised, "
            f"{100 * (s['fraction_above'] or 0):.1f} % above the threshold {s['threshold']:.6g} ({s['variant']}); "
            f"latency p50 {lat['p50']} ms, p99 {lat['p99']} ms on {s['device']} ({s['path']})")
    typer.echo(line)
    st = s.get("stream")
    if st:
        for sh in st["shifts"]:
            d = sh.get("detection_delay")
            typer.echo(f"  shift at frame {sh['onset']}: " + (f"alarm after {d} frame(s)" if d is not None else "not detected")
                       + (f", cleared {sh['clearing_delay']} frame(s) after its end" if sh.get("clearing_delay") is not None else ""))
        fa = st["false_alarms_per_1000_id_frames"]
        typer.echo(f"  false alarms: {st['false_alarms']} on {st['id_frames']} ID frames"
                   + (f" ({fa:.1f} per 1,000)" if fa is not None else ""))
    if s.get("safety"):
        typer.echo("  safety: " + json.dumps({k: s["safety"][k] for k in ("safety_gain", "residual_hazard", "availability_cost")
                                              if k in s["safety"]}))
