"""`dsdtool export`: the depth network and one fitted detector as one ONNX / TorchScript module
(library side: dsdtool.monitor.export; the options are fields of ExportConfig)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dsdtool.commands.common import (
    MDE_FORMAT_HELP,
    MDE_HELP,
    MDE_NORMALIZE_HELP,
    MDE_OUTPUT_HELP,
    MDE_SIZE_HELP,
    SEED_HELP,
    TAPS_HELP,
    Quiet,
    build,
    choice,
    opt,
    option,
    quiet,
)
from dsdtool.monitor.export import FORMATS, ONNX_EXPORTERS, ExportConfig, export

app = typer.Typer()  # export: a top-level command

C = ExportConfig
Format = choice("Format", FORMATS)
Exporter = choice("OnnxExporter", ONNX_EXPORTERS)


@app.command("export")
def export_cmd(
    mde: Annotated[Path, option("--mde", help=MDE_HELP)],
    detector: Annotated[str, option("--detector", help="The detector the model is (i2i, vae, ssd, ts, imgdec, post, drop, log; lr cannot be exported).")],
    model: Annotated[Path, option("--model", help="The fitted detector folder (the --out of `dsdtool fit NAME`).")],
    format: Annotated[Format, option("--format", help="onnx (run by onnxruntime, dsdtool monitor --model FILE.onnx) or torchscript (torch.jit.load).")],
    out: Annotated[Path, option("--out", help="The file to write: FILE.onnx or FILE.pt.")],
    layer: Annotated[str | None, opt(C, "layer", "--layer", help="The layer, where the model folder holds one detector per layer (i2i: X0..X4).")] = None,
    variant: Annotated[str | None, opt(C, "variant", "--variant", help="The score variant the file computes (default: the detector's first, e.g. X3-mean).")] = None,
    threshold: Annotated[float | None, opt(C, "threshold", "--threshold", help="The threshold stored in the file.")] = None,
    threshold_from: Annotated[str | None, opt(C, "threshold_from", "--threshold-from", help="'val' (the model's own val_scores.csv) or an ID validation scores.csv: the score at --tpr ID acceptance (default: val when the model has it).")] = None,
    tpr: Annotated[float | None, opt(C, "tpr", "--tpr", help="ID acceptance of the threshold, in percent.")] = None,
    alarm: Annotated[str | None, opt(C, "alarm", "--alarm", help="The alarm rule stored in the file: k-of-n:K/N or cusum:H[,K].")] = None,
    onnx_exporter: Annotated[Exporter | None, opt(C, "onnx_exporter", "--onnx-exporter", help="torch's ONNX exporter: dynamo (torch.export, needs onnxscript) or legacy (TorchScript-based, deprecated by torch).")] = None,
    opset: Annotated[int | None, opt(C, "opset", "--opset", help="ONNX opset (17 or later).")] = None,
    verify: Annotated[bool | None, opt(C, "verify", "--verify/--no-verify", help="Run the written file on a probe frame and compare its score with the PyTorch path's.")] = None,
    seed: Annotated[int | None, opt(C, "seed", "--seed", help=SEED_HELP + " drop: its fixed masks are the draw of stream row 0 with this seed.")] = None,
    mde_format: Annotated[str | None, opt(C, "mde_format", "--mde-format", help=MDE_FORMAT_HELP)] = None,
    taps: Annotated[str | None, opt(C, "taps", "--taps", help=TAPS_HELP)] = None,
    mde_size: Annotated[str | None, opt(C, "mde_size", "--mde-size", help=MDE_SIZE_HELP)] = None,
    mde_output: Annotated[str | None, opt(C, "mde_output", "--mde-output", help=MDE_OUTPUT_HELP)] = None,
    mde_normalize: Annotated[str | None, opt(C, "mde_normalize", "--mde-normalize", help=MDE_NORMALIZE_HELP)] = None,
    quiet_: Quiet = False,
):
    """Export the network and a fitted detector as one module: image (1, 3, H, W) in [0, 1] -> (score, depth, map).

    The threshold (ID validation data only), the alarm rule and the network are in the file's
    metadata; `dsdtool monitor --model FILE.onnx` runs it through onnxruntime (docs/deployment.md).
    """
    cfg = build(ExportConfig, mde=mde, detector=detector, model=model, out=out, format=format, layer=layer,
                variant=variant, threshold=threshold, threshold_from=threshold_from, tpr=tpr, alarm=alarm,
                onnx_exporter=onnx_exporter, opset=opset, verify=verify, seed=seed, mde_format=mde_format, taps=taps,
                mde_size=mde_size, mde_output=mde_output, mde_normalize=mde_normalize)
    s = export(cfg, quiet=quiet(quiet_))
    typer.echo(f"wrote {s['out']} ({s['format']}, {s['bytes'] / 2**20:.1f} MiB, {s['seconds']:.1f} s): "
               f"{s['detector']}/{s['variant']}, threshold {s['threshold']:.6g} ({s['threshold_origin']}), alarm {s['alarm']}")
    c = s.get("check")
    if c:
        typer.echo(f"  check on a probe frame: exported {c['exported']:.9g} vs PyTorch path {c['pytorch']:.9g} "
                   f"(relative {c['relative']:.2g}; depth max |diff| {c['depth_max_abs']:.2g})"
                   + ("" if c["ok"] else " - OVER the 1e-4 tolerance"))
