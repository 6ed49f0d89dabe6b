"""Bad inputs across every command: exit 2, one line naming the file or field and the fix, no
traceback, and every input file left byte-identical.

Each case is (id, argv template, regex the one line must match). ``{name}`` in a template is a
path from the ``inputs`` fixture (conftest.py), ``{out}`` a fresh output folder.
"""

from __future__ import annotations

import os
import re

import pytest
from typer.testing import CliRunner

from dsdtool.cli import app
from tests._helpers.files import tree_digest

FOLDER = ["--dataset", "folder", "--root", "{folder}", "-o", "fov_deg=60"]
EXTRACT = ["extract", *FOLDER, "--mde", "{weights}", "--out", "{out}/c"]
OOD = ["--id", "d:id", "--ood", "d:ood"]

CASES = [
    # --- dataset roots and images
    ("extract-root-missing", ["extract", "--dataset", "folder", "--root", "{out}/nope", "--mde", "{weights}", "--out", "{out}/c"], r"nope: dataset root not found"),
    ("extract-root-is-file", ["extract", "--dataset", "folder", "--root", "{a_file}", "--mde", "{weights}", "--out", "{out}/c"], r"a_file.txt: dataset root must be a folder"),
    ("extract-root-empty", ["extract", "--dataset", "folder", "--root", "{empty_dir}", "-o", "fov_deg=60", "--mde", "{weights}", "--out", "{out}/c"], r"empty_dir: no folder samples"),
    ("extract-zero-byte-image", ["extract", "--dataset", "folder", "--root", "{zero_img}", "-o", "fov_deg=60", "--mde", "{weights}", "--out", "{out}/c"], r"a.png: .*(empty|0 bytes)"),
    ("extract-truncated-image", ["extract", "--dataset", "folder", "--root", "{trunc_img}", "-o", "fov_deg=60", "--mde", "{weights}", "--out", "{out}/c"], r"a.png: .*truncated"),
    ("extract-wrong-format-image", ["extract", "--dataset", "folder", "--root", "{wrong_fmt}", "-o", "fov_deg=60", "--mde", "{weights}", "--out", "{out}/c"], r"a.png: cannot decode image"),
    ("inspect-root-missing", ["datasets", "inspect", "kitti", "{out}/nope"], r"nope: dataset root not found"),
    ("inspect-unknown-dataset", ["datasets", "inspect", "bogus", "{folder}"], r"unknown dataset 'bogus'"),
    ("inspect-zero-byte-image", ["datasets", "inspect", "folder", "{zero_img}", "-o", "fov_deg=60"], r"a.png: .*(empty|0 bytes)"),
    ("train-mde-root-missing", ["train-mde", "--dataset", "folder", "--root", "{out}/nope", "--out", "{out}/m"], r"nope: dataset root not found"),
    ("uav-scale-root-missing", ["uav", "scale", "--dataset", "midair", "--root", "{out}/nope", "--out", "{out}/u"], r"nope: dataset root not found"),
    ("uav-scale-empty-root", ["uav", "scale", "--dataset", "midair", "--root", "{empty_dir}", "--out", "{out}/u"], r"empty_dir: no sensor_records.hdf5"),
    ("eval-stereo-root-missing", ["eval", "stereo", "--root", "{out}/nope", "--out", "{out}/e"], r"nope: dataset root not found"),
    # --- split files
    ("extract-split-garbage", [*EXTRACT, "--split", "{split_garbage}"], r"garbage.txt: split file is not UTF-8 text; pass a text file"),
    ("extract-split-missing-frames", [*EXTRACT, "--split", "{split_missing_frames}"], r"missing.txt:2: image not found"),
    ("extract-split-empty", [*EXTRACT, "--split", "{split_empty}"], r"empty.txt: split file holds no entries .*add one entry per line"),
    ("extract-split-not-found", [*EXTRACT, "--split", "{out}/none.txt"], r"split '.*none.txt': no such file"),
    ("inspect-kitti-split-garbage", ["datasets", "inspect", "kitti", "{empty_dir}", "--split", "{split_kitti_garbage}"], r"kitti_garbage.txt:1: "),
    ("inspect-kitti-unknown-split", ["datasets", "inspect", "kitti", "{empty_dir}", "--split", "eigen_nope"], r"split 'eigen_nope': not a bundled KITTI split"),
    # --- checkpoints
    ("extract-ckpt-missing", ["extract", *FOLDER, "--mde", "{ckpt_missing}", "--out", "{out}/c"], r"no_weights: not found; pass a Monodepth2 weights folder"),
    ("extract-ckpt-text", ["extract", *FOLDER, "--mde", "{ckpt_text}", "--out", "{out}/c"], r"ckpt_text/encoder.pth: not a PyTorch state dict"),
    ("extract-ckpt-truncated", ["extract", *FOLDER, "--mde", "{ckpt_trunc}", "--out", "{out}/c"], r"ckpt_trunc/encoder.pth: not a PyTorch state dict"),
    ("extract-ckpt-wrong-shapes", ["extract", *FOLDER, "--mde", "{ckpt_shapes}", "--out", "{out}/c"], r"ckpt_shapes/encoder.pth: not a Monodepth2 encoder"),
    ("score-model-missing", ["score", "--cache", "{cache}", "--model", "{ckpt_missing}", "--out", "{out}/s.csv"], r"no_weights: no such model folder"),
    ("score-model-not-a-detector", ["score", "--cache", "{cache}", "--model", "{weights}", "--out", "{out}/s.csv"], r"weights: no detector.json in it .*pass the --out of `dsdtool fit i2i`"),
    ("score-model-text-file", ["score", "--cache", "{cache}", "--model", "{a_file}", "--detector", "vae", "--out", "{out}/s.csv"], r"a_file.txt: a file; --model takes"),
    ("baselines-score-model-missing", ["baselines", "score", "vae", "--model", "{ckpt_missing}", "--cache", "{cache}", "--out", "{out}/s.csv"], r"no_weights: no such model folder; fit one with `dsdtool fit vae"),
    ("stereo-msnet-weights-text", ["stereo", "--left", "{left}", "--right", "{right}", "--fx", "50", "--cx", "32", "--cy", "24", "--baseline", "0.5", "--matcher", "msnet2d", "--weights", "{a_file}", "--out", "{out}/st"], r"a_file.txt: cannot be read as a torch checkpoint .*--weights"),
    # --- caches
    ("score-cache-foreign", ["score", "--cache", "{cache_foreign}", "--model", "{weights}", "--out", "{out}/s.csv"], r"foreign.h5: not a dsdtool feature cache"),
    ("score-cache-truncated", ["score", "--cache", "{cache_trunc}", "--model", "{weights}", "--out", "{out}/s.csv"], r"trunc.h5: not a readable HDF5 file"),
    ("score-cache-text", ["score", "--cache", "{cache_text}", "--model", "{weights}", "--out", "{out}/s.csv"], r"text.h5: not a readable HDF5 file"),
    ("train-i2i-cache-missing", ["train-i2i", "--cache", "{cache_missing}", "--out", "{out}/i"], r"none.h5: no feature cache here"),
    ("train-i2i-cache-lacks-layer", ["train-i2i", "--cache", "{cache}", "--layer", "3", "--out", "{out}/i"], r"all.h5: has no layer X3"),
    ("baselines-fit-cache-foreign", ["baselines", "fit", "vae", "--cache", "{cache_foreign}", "--out", "{out}/b"], r"foreign.h5: not a dsdtool feature cache"),
    ("eval-depth-cache-text", ["eval", "depth", "--cache", "{cache_text}"], r"text.h5: not a readable HDF5 file"),
    ("eval-depth-cache-is-folder", ["eval", "depth", "--cache", "{folder}"], r"folder: is a folder"),
    # --- scores files
    ("eval-ood-scores-empty", ["eval", "ood", "--scores", "{scores_empty}", *OOD], r"empty.csv: not a readable CSV"),
    ("eval-ood-scores-header-only", ["eval", "ood", "--scores", "{scores_header}", *OOD], r"header.csv: no rows for d:id; the file holds nothing"),
    ("eval-ood-scores-binary", ["eval", "ood", "--scores", "{scores_binary}", *OOD], r"binary.csv: not a readable CSV"),
    ("eval-ood-scores-missing-column", ["eval", "ood", "--scores", "{scores_nocol}", *OOD], r"nocol.csv: missing column\(s\) variant"),
    ("eval-ood-scores-nan", ["eval", "ood", "--scores", "{scores_nan}", *OOD], r"nan.csv: line 10: score 'nan' is not a finite number"),
    ("eval-ood-scores-inf", ["eval", "ood", "--scores", "{scores_inf}", *OOD], r"inf.csv: line 10: score 'inf' is not a finite number"),
    ("eval-ood-scores-non-numeric", ["eval", "ood", "--scores", "{scores_text}", *OOD], r"text.csv: line 10: score 'high'"),
    ("eval-ood-scores-duplicates", ["eval", "ood", "--scores", "{scores_dup}", *OOD], r"dup.csv: 2 duplicate rows"),
    ("eval-ood-scores-lacks-split", ["eval", "ood", "--scores", "{scores_nosplit}", *OOD], r"nosplit.csv: no rows for d:ood"),
    ("eval-ood-scores-missing", ["eval", "ood", "--scores", "{out}/none.csv", *OOD], r"none.csv: scores file not found"),
    ("report-tables-scores-nan", ["report", "tables", "--scores", "{scores_nan}", *OOD, "--out", "{out}/t"], r"nan.csv: line 10"),
    ("report-plots-scores-empty", ["report", "plots", "--scores", "{scores_empty}", *OOD, "--out", "{out}/p"], r"empty.csv: not a readable CSV"),
    ("eval-ood-id-split-missing", ["eval", "ood", "--scores", "{scores}", "--id", "d:nosuch", "--ood", "d:ood"], r"good.csv: no rows for d:nosuch; the file holds d:id, d:ood"),
    ("eval-ood-id-not-dataset-split", ["eval", "ood", "--scores", "{scores}", "--id", "garbage", "--ood", "d:ood"], r"--id: expected DATASET:SPLIT"),
    ("report-tables-nothing-to-do", ["report", "tables", "--out", "{out}/t"], r"nothing to tabulate; give --scores"),
    ("uav-eval-scales-missing", ["uav", "eval", "--scales", "{out}/none", "--out", "{out}/ue"], r"none: no frames.csv found"),
    # --- unknown names
    ("eval-ood-unknown-convention", ["eval", "ood", "--scores", "{scores}", *OOD, "--convention", "bogus"], r"--convention.*'bogus' is not one of 'dsdtool'"),
    ("extract-unknown-dataset", ["extract", "--dataset", "bogus", "--root", "{folder}", "--mde", "{weights}", "--out", "{out}/c"], r"unknown dataset 'bogus'"),
    ("score-unknown-detector", ["score", "--cache", "{cache}", "--model", "{weights}", "--detector", "bogus", "--out", "{out}/s.csv"], r"--detector.*'bogus' is not one of"),
    ("synth-unknown-corruption", ["datasets", "synth", "--out", "{out}/s", "--conditions", "bogus", "--frames", "4"], r"--conditions: unknown condition 'bogus'"),
    ("synth-bad-severity", ["datasets", "synth", "--out", "{out}/s", "--conditions", "fog:9", "--frames", "4"], r"--conditions: severity of 'fog' must be in \(0, 1\]"),
    ("synth-unknown-format", ["datasets", "synth", "--out", "{out}/s", "--format", "bogus", "--frames", "4"], r"--format.*'bogus' is not one of 'kitti'"),
    ("extract-unknown-option", [*EXTRACT, "-o", "bogus=1"], r"unknown option.*bogus"),
    ("extract-unknown-layer-name", [*EXTRACT, "--layers", "X7"], r"--layers: expected a comma list .* got 'X7'"),
    ("stereo-unknown-matcher", ["stereo", "--left", "{left}", "--right", "{right}", "--fx", "50", "--cx", "32", "--cy", "24", "--baseline", "0.5", "--matcher", "bogus", "--out", "{out}/st"], r"--matcher.*'bogus' is not one of 'sgbm', 'msnet2d'"),
    ("eval-depth-unknown-crop", ["eval", "depth", "--cache", "{cache}", "--crop", "bogus"], r"--crop: expected garg or eigen, got 'bogus'"),
    ("eval-depth-unknown-scaling", ["eval", "depth", "--cache", "{cache}", "--scaling", "bogus"], r"--scaling: expected auto, median, affine, none, stereo or a positive number"),
    ("stereo-unknown-fill", ["stereo", "--left", "{left}", "--right", "{right}", "--fx", "50", "--cx", "32", "--cy", "24", "--baseline", "0.5", "--fill", "bogus", "--out", "{out}/st"], r"--fill.*is not one of 'none', 'background'"),
    ("train-mde-unknown-supervision", ["train-mde", "--dataset", "folder", "--root", "{folder}", "-o", "fov_deg=60", "--supervision", "bogus", "--out", "{out}/m"], r"--supervision.*is not one of 'depth', 'stereo'"),
    ("inspect-kitti2015-part-conflict", ["datasets", "inspect", "kitti2015", "{empty_dir}", "--split", "testing", "-o", "part=training"], r"split='testing' and part='training' disagree"),
    # --- impossible numbers
    ("train-mde-height-not-multiple-of-32", ["train-mde", "--dataset", "folder", "--root", "{folder}", "-o", "fov_deg=60", "--height", "100", "--out", "{out}/m"], r"--height/--width: expected multiples of 32"),
    ("score-tpr-above-1", ["score", "--cache", "{cache}", "--model", "{weights}", "--tpr", "2", "--out", "{out}/s.csv"], r"--tpr: expected \(0, 1\], got 2.0"),
    ("extract-batch-size-0", [*EXTRACT, "--batch-size", "0"], r"--batch-size: expected >= 1, got 0"),
    ("extract-batch-size-not-a-number", [*EXTRACT, "--batch-size", "many"], r"Invalid value for '--batch-size'"),
    ("extract-root-option-missing", ["extract", "--dataset", "folder", "--mde", "{weights}", "--out", "{out}/c"], r"Missing option '--root'"),
    ("baselines-fit-unknown-detector", ["baselines", "fit", "bogus", "--cache", "{cache}", "--out", "{out}/b"], r"'bogus' is not one of"),
    ("extract-shard-3-of-2", [*EXTRACT, "--shard", "3/2"], r"--shard: expected 1 <= K <= N, got '3/2'"),
    ("extract-dtype-bad", [*EXTRACT, "--dtype", "int8"], r"--dtype.*'int8' is not one of 'float16', 'float32'"),
    ("train-i2i-negative-epochs", ["train-i2i", "--cache", "{cache}", "--layer", "4", "--epochs", "-1", "--out", "{out}/i"], r"epochs: expected a positive value, got -1"),
    ("train-i2i-layer-9", ["train-i2i", "--cache", "{cache}", "--layer", "9", "--out", "{out}/i"], r"--layer: expected 0..4, .* got '9'"),
    ("uav-scale-limit-0", ["uav", "scale", "--dataset", "midair", "--root", "{empty_dir}", "--limit", "0", "--out", "{out}/u"], r"--limit: expected a number of frames >= 1, got 0"),
    ("eval-stereo-limit-0", ["eval", "stereo", "--root", "{empty_dir}", "--limit", "0", "--out", "{out}/e"], r"--limit: expected >= 1, got 0"),
    ("synth-negative-frames", ["datasets", "synth", "--out", "{out}/s", "--frames", "-1"], r"--frames: expected >= 0, got -1"),
    ("synth-zero-frames", ["datasets", "synth", "--out", "{out}/s", "--frames", "0"], r"--frames: 0 training frames"),
    ("eval-depth-min-above-max", ["eval", "depth", "--cache", "{cache}", "--min-depth", "90"], r"--min-depth/--max-depth: need 0 <= min < max"),
    ("stereo-negative-max-disp", ["stereo", "--left", "{left}", "--right", "{right}", "--fx", "50", "--cx", "32", "--cy", "24", "--baseline", "0.5", "--max-disp", "-16", "--out", "{out}/st"], r"--max-disp: expected at least 16 px, got -16"),
    # --- outputs
    ("extract-out-is-a-file", ["extract", *FOLDER, "--mde", "{weights}", "--out", "{a_file}"], r"--out .*a_file.txt: exists and is not a folder; give a folder path"),
    ("score-out-not-csv", ["score", "--cache", "{cache}", "--model", "{weights}", "--out", "{out}/s.txt"], r"--out .*s.txt: expected a scores .csv file"),
    ("stereo-out-is-a-file", ["stereo", "--left", "{left}", "--right", "{right}", "--fx", "50", "--cx", "32", "--cy", "24", "--baseline", "0.5", "--out", "{a_file}"], r"--out .*a_file.txt: exists and is not a folder"),
    ("report-tables-out-is-a-file", ["report", "tables", "--scores", "{scores}", *OOD, "--out", "{a_file}"], r"--out .*a_file.txt: exists and is not a folder"),
    ("train-i2i-out-is-a-file", ["train-i2i", "--cache", "{cache}", "--layer", "4", "--out", "{a_file}"], r"--out .*a_file.txt: exists and is not a folder"),
    ("eval-stereo-out-is-a-file", ["eval", "stereo", "--root", "{empty_dir}", "--out", "{a_file}"], r"--out .*a_file.txt: exists and is not a folder"),
    ("stereo-out-under-a-file", ["stereo", "--left", "{left}", "--right", "{right}", "--fx", "50", "--cx", "32", "--cy", "24", "--baseline", "0.5", "--out", "{a_file}/sub"], r"--out .*a_file.txt/sub: .*a_file.txt is a file, so it cannot hold folders"),
    # --- calibration and stereo pairs
    ("stereo-calib-missing", ["stereo", "--left", "{left}", "--right", "{right}", "--calib", "{calib_missing}", "--out", "{out}/st"], r"no_calib.txt: calibration file not found"),
    ("stereo-calib-corrupt", ["stereo", "--left", "{left}", "--right", "{right}", "--calib", "{calib_corrupt}", "--out", "{out}/st"], r"calib_corrupt.txt: entry 'P_rect_02' should hold 12 numbers"),
    ("stereo-pair-sizes-differ", ["stereo", "--left", "{left}", "--right", "{right_small}", "--fx", "50", "--cx", "32", "--cy", "24", "--baseline", "0.5", "--out", "{out}/st"], r"right_small.png: right image is 60x40"),
    ("stereo-left-missing", ["stereo", "--left", "{out}/none.png", "--right", "{right}", "--fx", "50", "--cx", "32", "--cy", "24", "--baseline", "0.5", "--out", "{out}/st"], r"none.png: image not found"),
    # --- monitor
    ("monitor-source-missing", ["monitor", "--source", "{out}/nope", "--mde", "{weights}", "--detector", "i2i", "--model", "{out}/m", "--out", "{out}/mon"], r"--source .*nope: no such folder, file or glob"),
    ("monitor-source-empty", ["monitor", "--source", "{empty_dir}", "--mde", "{weights}", "--detector", "i2i", "--model", "{out}/m", "--out", "{out}/mon"], r"empty_dir: the folder holds no images"),
    ("monitor-alarm-bad", ["monitor", "--source", "{folder}", "--mde", "{weights}", "--detector", "i2i", "--model", "{out}/m", "--alarm", "k-of-n:5/3", "--out", "{out}/mon"], r"--alarm k-of-n:5/3: need 1 <= K <= N"),
    ("monitor-model-missing", ["monitor", "--source", "{folder}", "--mde", "{weights}", "--detector", "i2i", "--model", "{out}/m", "--out", "{out}/mon"], r"m: no such model folder"),
    # --- devices
    ("extract-device-cuda", [*EXTRACT, "--device", "cuda"], r"--device cuda: CUDA is not available on this machine; use --device cpu"),
    ("train-i2i-device-cuda", ["train-i2i", "--cache", "{cache}", "--layer", "4", "--device", "cuda", "--out", "{out}/i"], r"--device cuda: CUDA is not available"),
    ("extract-device-bogus", [*EXTRACT, "--device", "tpu"], r"--device: 'tpu' is not a torch device"),
]

# Cases known to fail, each with the fix it needs (none at present).
XFAIL: dict[str, str] = {}


def _fill(template: list[str], inputs: dict, out) -> list[str]:
    names = {**{k: str(v) for k, v in inputs.items()}, "out": str(out)}
    return [a.format(**names) for a in template]


@pytest.fixture(scope="module")
def inputs_digest(inputs) -> dict[str, str]:
    """The inputs as written (each case's are compared with it after its run)."""
    return tree_digest(inputs["root"])


@pytest.mark.parametrize(("case", "argv", "pattern"), CASES, ids=[c[0] for c in CASES])
def test_bad_input_exits_2_with_one_line(case, argv, pattern, inputs, inputs_digest, out_dir, request):
    if case in XFAIL:
        request.applymarker(pytest.mark.xfail(strict=True, reason=XFAIL[case]))
    if case.endswith("-device-cuda"):
        import torch

        if torch.cuda.is_available():  # then the bad input is a device index this machine lacks
            argv = ["cuda:999" if a == "cuda" else a for a in argv]
            pattern = r"--device cuda:999: this machine has \d+ CUDA device"
    res = CliRunner().invoke(app, ["--quiet", *_fill(argv, inputs, out_dir)])
    err = res.stderr if res.stderr_bytes is not None else res.output
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert tree_digest(inputs["root"]) == inputs_digest, "an input file changed"
    assert res.exit_code == 2, f"exit {res.exit_code}: {err}"
    assert "Traceback" not in res.output and "Traceback" not in err
    assert len(lines) == 1, err
    assert re.search(pattern, lines[0]), lines[0]
    if os.environ.get("DSD_SHOW_MESSAGES"):
        print(f"\n[{case}] {lines[0]}")


def test_every_command_is_covered():
    commands = {" ".join(a for a in argv[:2] if not a.startswith("-") and "{" not in a) for _, argv, _ in CASES}
    heads = {c.split()[0] for c in commands}
    for cmd in ("extract", "train-i2i", "score", "stereo", "train-mde", "datasets", "baselines", "eval", "uav", "report"):
        assert cmd in heads, cmd
    assert len(CASES) >= 50
