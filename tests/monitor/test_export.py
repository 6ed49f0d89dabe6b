"""dsdtool export: the exported module (ONNX through onnxruntime, TorchScript through torch.jit)
gives the PyTorch path's score (FrameScorer, the detector's own ``score`` on a one-row cache) to
1e-4 relative and the network's prediction as ``depth``, for every exportable detector; lr is
refused (exit 2), an ONNX file without dsdtool's metadata is refused, and the ONNX engine of
``dsdtool monitor`` reads its threshold back from the file.

The export_world (built once per module): the detector tests' random Monodepth2 at 64x64, caches of
its own features of the synthetic scenes, each detector fit for one epoch (a latency-free,
equality-only test: what the detector learnt does not matter)."""

from __future__ import annotations

import copy
import dataclasses
import json
import sys

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from tests._helpers.detectors import H, W, mde_net, scenes, tiny_configs, write_mde_cache

# onnx and onnxruntime come with the deploy extra, which `make test` installs: the ONNX cases run, never skip
EXPORTABLE = ("i2i", "vae", "ssd", "ts", "imgdec", "post", "drop", "log")
ONE_EPOCH = {"i2i": {"epochs": 1, "decay_epochs": 0}, "vae": {"epochs": 1}, "ssd": {"epochs": 1}, "ts": {"epochs": 1},
             "imgdec": {"epochs": 1}, "drop": {"epochs": 1}, "log": {"epochs": 1}, "post": {}}
RTOL = 1e-4
# the random network's disparity varies by ~0.3 % between images; SSD standardises features by their
# ID spread (+1e-10), which would turn float32 rounding into whole units: x40 gives it a spread
DISP_GAIN = 40.0
runner = CliRunner()


@pytest.fixture(scope="module")
def export_world(tmp_path_factory):
    """{"root", "mde_dir", "models": name -> folder, "frames": [uint8 (H, W, 3)]}."""
    from dsdtool.detectors import get_detector
    from dsdtool.detectors.fitting import fit_detector
    from dsdtool.models.monodepth2 import load_mde, save_monodepth2

    root = tmp_path_factory.mktemp("export")
    net = copy.deepcopy(mde_net())
    with torch.no_grad():  # a prediction that varies with the image, as a trained network's does
        for s in net.depth.scales:
            net.depth.conv("dispconv", s).conv.weight.mul_(DISP_GAIN)
    mde_dir = save_monodepth2(net, root / "mde", height=H, width=W, use_stereo=False)
    sha = load_mde(mde_dir).sha256
    tr, _ = scenes(16, 1)
    va, _ = scenes(8, 2)
    train = write_mde_cache(root / "train.h5", net, sha, str(mde_dir), tr, split="train")
    val = write_mde_cache(root / "val.h5", net, sha, str(mde_dir), va, split="val")
    models = {}
    for name in EXPORTABLE:
        cfg, _ = tiny_configs()[name]
        det = get_detector(name)(dataclasses.replace(cfg, **ONE_EPOCH[name]))
        fit_detector(det, train, root / "models" / name, val=val, seed=0)
        models[name] = root / "models" / name
    te, _ = scenes(3, 3)
    frames = [np.ascontiguousarray((255 * f.transpose(1, 2, 0)).round().astype(np.uint8)) for f in te]
    return {"root": root, "mde_dir": mde_dir, "models": models, "frames": frames}


def _export(export_world, name, fmt, *, variant=None, exporter="legacy", **kw):
    from dsdtool.monitor.export import ExportConfig, export

    suffix = ".onnx" if fmt == "onnx" else ".pt"
    out = export_world["root"] / f"{name}-{variant or 'first'}-{fmt}-{exporter}{suffix}"
    if not out.is_file():
        export(ExportConfig(mde=export_world["mde_dir"], detector=name, model=export_world["models"][name], out=out, format=fmt,
                            variant=variant, onnx_exporter=exporter, verify=False, **kw))
    return out


def _pytorch_path(export_world, name):
    from dsdtool.models import load_mde
    from dsdtool.monitor.model import load_detector
    from dsdtool.monitor.scorer import FrameScorer

    mde = load_mde(export_world["mde_dir"])
    det, _ = load_detector(export_world["models"][name], name, None)
    return FrameScorer(mde, det, want_map=True)


# every exportable detector in both formats, and the other variants of four of them in ONNX
CASES = ([(n, None, f) for n in EXPORTABLE for f in ("torchscript", "onnx")]
         + [("ssd", "pooled", "onnx"), ("i2i", "X3-p95", "onnx"), ("imgdec", "minmax-mean", "onnx"),
            ("ts", "sigma-rel", "onnx")])
# i2i's ONNX file through torch's default exporter (torch.export + onnxscript), the others through
# the TorchScript-based one (several times faster to export): both are what `--onnx-exporter` offers
DYNAMO_CASE = ("i2i", None, "onnx")
# `make test-quick` keeps one case per format (vae in ONNX, i2i in TorchScript); `make test` runs them all
QUICK = {("vae", None, "onnx"), ("i2i", None, "torchscript")}
PARAMS = [pytest.param(*c, marks=[] if c in QUICK else [pytest.mark.slow],
                       id=f"{c[0]}-{c[1] or 'first'}-{c[2]}") for c in CASES]


@pytest.mark.parametrize("name, variant, fmt", PARAMS)
def test_exported_score_equals_the_pytorch_path(export_world, name, variant, fmt):
    from dsdtool.models.monodepth2 import image_to_input
    from dsdtool.monitor.exported_file import load_file, read_metadata

    exporter = "dynamo" if (name, variant, fmt) == DYNAMO_CASE else "legacy"
    path = _export(export_world, name, fmt, variant=variant, exporter=exporter)
    meta = read_metadata(path)
    assert meta["onnx_exporter"] == (exporter if fmt == "onnx" else None)
    scorer, run = _pytorch_path(export_world, name), load_file(path)
    scores = []
    for frame in export_world["frames"]:
        ref = scorer(frame, 0, "f")  # row 0: drop's fixed masks are the PyTorch path's draw for row 0
        v = variant or next(iter(ref.scores))
        assert meta["variant"] == v
        score, depth, m = run(image_to_input(frame, H, W)[None])
        assert score.shape == (1,) and depth.shape == (1, 1, H, W)
        scores.append(float(score[0]))
        np.testing.assert_allclose(score[0], ref.scores[v], rtol=RTOL, atol=0)
        np.testing.assert_allclose(depth[0, 0], ref.prediction, rtol=0, atol=1e-5)
        if ref.map is None:
            assert m.shape == (1, 1, 1, 1) and not m.any()
        else:
            np.testing.assert_allclose(m[0, 0], ref.map, rtol=1e-3, atol=1e-5)
    assert len(set(scores)) == len(scores)  # frames differ, so do their scores: the file is not a constant


def test_metadata_carries_the_threshold_the_alarm_and_the_network(export_world):
    from dsdtool.models import load_mde
    from dsdtool.monitor.export import ExportConfig, export
    from dsdtool.monitor.exported_file import read_metadata
    from dsdtool.monitor.model import operating_point

    out = export_world["root"] / "meta.pt"
    summary = export(ExportConfig(mde=export_world["mde_dir"], detector="log", model=export_world["models"]["log"], out=out,
                                  format="torchscript", alarm="cusum:4,0.25", tpr=90.0))
    meta = read_metadata(out)
    op = operating_point(export_world["models"]["log"], "log", "mean", threshold=None, threshold_from=None, tpr=90.0)
    mde = load_mde(export_world["mde_dir"])
    assert (meta["detector"], meta["variant"], meta["alarm"]) == ("log", "mean", "cusum:4,0.25")
    assert meta["threshold"] == op.threshold and meta["tpr"] == pytest.approx(0.9)
    assert meta["val_mean"] == op.val_mean and meta["val_std"] == op.val_std
    assert meta["threshold_origin"].endswith("val_scores.csv") and "S_t > 4" in meta["alarm_rule"]
    assert meta["network"] == {"family": "monodepth2", "source": str(mde.source), "sha256": mde.sha256,
                               "output_kind": "disparity", "input": f"{H}x{W}", "height": H, "width": W}
    assert meta["map"] == "b" and meta["seed"] == 0
    assert meta["dsdtool_version"] and summary["check"]["ok"] and summary["check"]["relative"] <= RTOL


def test_the_onnx_engine_reads_its_threshold_from_the_file(export_world, tmp_path):
    from dsdtool.core.errors import ConfigError
    from dsdtool.monitor.exported_file import read_metadata
    from dsdtool.monitor.onnx_engine import OnnxEngine
    from dsdtool.monitor.run import MonitorConfig

    path = _export(export_world, "drop", "onnx")
    meta = read_metadata(path)
    eng = OnnxEngine(MonitorConfig(source=".", out=tmp_path, model=path))
    assert (eng.op.variant, eng.op.threshold, eng.op.val_std) == (meta["variant"], meta["threshold"], meta["val_std"])
    assert eng.path == "onnxruntime" and eng.detector_name == "drop" and eng.network["sha256"] == meta["network"]["sha256"]
    ref = _pytorch_path(export_world, "drop")(export_world["frames"][1], 0, "f")
    res = eng(export_world["frames"][1], 5, "f")  # any row: the masks are fixed in the file
    assert res.detector_ms == 0.0 and res.mde_ms > 0 and res.map.shape == (H, W)
    np.testing.assert_allclose(res.scores[meta["variant"]], ref.scores[meta["variant"]], rtol=RTOL)
    assert OnnxEngine(MonitorConfig(source=".", out=tmp_path, model=path, threshold=0.125)).op.threshold == 0.125
    with pytest.raises(ConfigError, match="--variant minmax-mean"):
        OnnxEngine(MonitorConfig(source=".", out=tmp_path, model=path, variant="minmax-mean"))
    # --mde is optional with a file; given, it must be the network inside it
    assert OnnxEngine(MonitorConfig(source=".", out=tmp_path, model=path, mde=export_world["mde_dir"])).op
    import torch

    from dsdtool.models.monodepth2 import Monodepth2, save_monodepth2

    torch.manual_seed(7)
    other = save_monodepth2(Monodepth2(18), tmp_path / "other", height=H, width=W, use_stereo=False)
    with pytest.raises(ConfigError, match="--mde .*other.*leave --mde out"):
        OnnxEngine(MonitorConfig(source=".", out=tmp_path, model=path, mde=other))


def test_an_onnx_file_without_dsdtool_metadata_is_refused(export_world, tmp_path):
    import onnx

    from dsdtool.core.errors import ConfigError
    from dsdtool.monitor.onnx_engine import OnnxEngine
    from dsdtool.monitor.run import MonitorConfig

    proto = onnx.load(str(_export(export_world, "vae", "onnx")))
    del proto.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save_model(proto, str(bare))
    with pytest.raises(ConfigError, match=r"bare\.onnx: has no dsdtool metadata.*dsdtool export") as err:
        OnnxEngine(MonitorConfig(source=".", out=tmp_path, model=bare))
    assert "\n" not in str(err.value)


def test_without_onnxruntime_the_engine_names_the_extra(export_world, tmp_path, monkeypatch):
    from dsdtool.core.errors import ConfigError
    from dsdtool.monitor.onnx_engine import OnnxEngine
    from dsdtool.monitor.run import MonitorConfig

    path = _export(export_world, "vae", "onnx")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime raises ImportError
    with pytest.raises(ConfigError, match=r'needs onnxruntime; pip install "dsdtool\[deploy\]"'):
        OnnxEngine(MonitorConfig(source=".", out=tmp_path, model=path))


def test_lr_is_refused_with_the_reason_through_the_cli(export_world, tmp_path):
    from dsdtool.cli import app

    out = tmp_path / "lr.onnx"
    res = runner.invoke(app, ["export", "--mde", str(export_world["mde_dir"]), "--detector", "lr", "--model",
                              str(export_world["models"]["i2i"]), "--format", "onnx", "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert "--detector lr: cannot be exported" in res.output and "per image" in res.output
    assert not out.exists()


def test_the_cli_exports_and_prints_the_check(export_world, tmp_path):
    from dsdtool.cli import app
    from dsdtool.monitor.exported_file import read_metadata

    out = tmp_path / "ts.pt"
    res = runner.invoke(app, ["export", "--mde", str(export_world["mde_dir"]), "--detector", "ts", "--model",
                              str(export_world["models"]["ts"]), "--format", "torchscript", "--threshold", "0.5",
                              "--alarm", "k-of-n:2/4", "--out", str(out)])
    assert res.exit_code == 0, res.output
    meta = read_metadata(out)
    assert (meta["threshold"], meta["threshold_origin"], meta["alarm"]) == (0.5, "value", "k-of-n:2/4")
    assert "sigma-mean" in res.output and "PyTorch path" in res.output
    assert json.loads(json.dumps(meta)) == meta
