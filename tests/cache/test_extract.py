"""`dsdtool extract` and `dsdtool eval depth`: content, resume after SIGKILL, shards, memory, errors."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from dsdtool.cache.extract import write_features
from dsdtool.cache.reader import FeatureCache
from dsdtool.cache.shards import cache_path
from dsdtool.cache.spec import CacheSpec
from dsdtool.cache.writer import CacheWriter
from dsdtool.cli import app
from dsdtool.core.errors import CacheError
from dsdtool.data.base import split_name
from dsdtool.evaluation.depth import EvalDepthConfig, depth_table
from dsdtool.metrics.depth import DepthAccumulator
from dsdtool.models import Monodepth2, load_mde, save_monodepth2
from dsdtool.models.monodepth2 import disp_to_depth, disp_to_native_depth, resize_gt
from tests._helpers import datasets as mem_dataset
from tests._helpers.datasets import make_root

RUNNER = Path(mem_dataset.__file__)  # `dsdtool` with the in-memory test dataset registered
H, W = 64, 96


@pytest.fixture(scope="module", autouse=True)
def _registered():
    mem_dataset.register()


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("w")
    net = Monodepth2(18)
    # non-trivial BatchNorm statistics so every tap carries signal
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    save_monodepth2(net, folder, height=H, width=W, use_stereo=False)
    return folder


def run_cli(*args):
    res = CliRunner().invoke(app, ["--quiet", *map(str, args)])
    return res.exit_code, res.output


def contents(path: Path) -> dict:
    with FeatureCache.open(path) as c:
        out = {name: c.read(name, slice(None)) for name in c.names}
        out["keys"] = c.keys
        out["attrs"] = {k: v for k, v in c.attrs.items() if k != "model"}
    return out


def assert_same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for k in a:
        if isinstance(a[k], np.ndarray):
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            assert a[k] == b[k], k


def test_extract_content_matches_the_model(tmp_path, weights):
    root = make_root(tmp_path / "data", 6)
    code, out = run_cli("extract", "--dataset", "memtest", "--root", root, "--mde", weights,
                        "--layers", "0,stem,3", "--batch-size", 4, "--out", tmp_path / "cache")
    assert code == 0, out
    path = cache_path(tmp_path / "cache", "memtest", "all")
    assert out.strip().endswith(str(path))
    c = FeatureCache.open(path)
    assert c.layers == ("X0", "stem", "X3") and c.n == 6 and c.has_gt
    assert c.attrs["dataset"] == "memtest" and c.attrs["split"] == "all" and c.attrs["dtype"] == "float16"
    mde = load_mde(weights)
    assert c.attrs["model_sha256"] == mde.sha256 and (c.height, c.width) == (H, W)
    ds = mem_dataset.MemDataset(root)
    x = np.stack([mde.prepare(ds[i].image) for i in range(6)])
    f = mde.features(torch.from_numpy(x))
    np.testing.assert_array_equal(c.read("X0", slice(None)), f["X0"].numpy().astype(np.float16).astype(np.float32))
    np.testing.assert_array_equal(c.read("X3", slice(None)), f["X3"].half().float().numpy())
    np.testing.assert_allclose(c.read("disp", slice(None)), f["disp"].numpy(), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(c.read("gt_depth", 2)[0], resize_gt(ds[2].depth_m, H, W))
    np.testing.assert_array_equal(c.read("native_hw", 0), [70, 100])
    np.testing.assert_allclose(c.read("K", 0)[0, 0], 0.58 * 100 * W / 100)
    assert c.keys == ds.keys
    # a rerun is a no-op that leaves the file as it is
    before = contents(path)
    code, _ = run_cli("extract", "--dataset", "memtest", "--root", root, "--mde", weights,
                      "--layers", "X0,stem,X3", "--batch-size", 4, "--out", tmp_path / "cache")
    assert code == 0
    assert_same(before, contents(path))


def test_mismatched_cache_is_refused(tmp_path, weights):
    root = make_root(tmp_path / "data", 3)
    args = ["extract", "--dataset", "memtest", "--root", root, "--mde", weights, "--out", tmp_path / "c"]
    assert run_cli(*args, "--layers", "3")[0] == 0
    code, out = run_cli(*args, "--layers", "2,3")
    assert code == 2 and "all.h5" in out and "layers 'X3' vs 'X2,X3'" in out and "--overwrite" in out
    assert len(out.strip().splitlines()) == 1
    code, out = run_cli(*args, "--layers", "3", "--dtype", "float32")
    assert code == 2 and "dtype" in out
    assert run_cli(*args, "--layers", "2,3", "--overwrite")[0] == 0
    assert FeatureCache.open(cache_path(tmp_path / "c", "memtest", "all")).layers == ("X2", "X3")


def _extract_cmd(root, weights, out, *extra):
    return [sys.executable, str(RUNNER), "--quiet", "extract", "--dataset", "memtest", "--root", str(root),
            "--mde", str(weights), "--layers", "0,1,2,3,4", "--batch-size", "2", "--out", str(out), *extra]


def _clean_extract(root, weights, out) -> None:
    """The uninterrupted reference cache of the child-process extracts below, made in this process
    (the same command; no child start-up)."""
    code, output = run_cli(*_extract_cmd(root, weights, out)[3:])
    assert code == 0, output


@pytest.mark.slow
def test_sigkill_and_resume_is_bit_identical(tmp_path, weights):
    root = make_root(tmp_path / "data", 30, seed=3)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).parents[2])}
    clean = tmp_path / "clean"
    _clean_extract(root, weights, clean)
    out = tmp_path / "killed"
    final = cache_path(out, "memtest", "all")
    partial = Path(str(final) + ".partial")
    done_file = Path(str(final) + ".partial.done")
    rng = np.random.default_rng(0)
    kills = 0
    for _ in range(3):
        proc = subprocess.Popen(_extract_cmd(root, weights, out), env=env)
        deadline = time.time() + 60
        while not partial.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.01)
        time.sleep(float(rng.uniform(0.0, 0.4)))
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait(timeout=60)
        assert not final.exists() or proc.returncode == 0
        if final.exists():
            break
    assert kills >= 2
    if done_file.exists():
        assert 0 <= int(re.search(r'"done": (\d+)', done_file.read_text()).group(1)) <= 30
    subprocess.run(_extract_cmd(root, weights, out), env=env, check=True, timeout=120)
    assert not partial.exists() and not done_file.exists()
    assert_same(contents(cache_path(clean, "memtest", "all")), contents(final))


@pytest.mark.slow  # three extract processes, one after two racing
def test_two_concurrent_extracts_make_one_complete_cache(tmp_path, weights):
    root = make_root(tmp_path / "data", 16, seed=4)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).parents[2])}
    clean = tmp_path / "clean"
    _clean_extract(root, weights, clean)
    out = tmp_path / "both"
    final = cache_path(out, "memtest", "all")
    for _ in range(2):  # twice: once racing from the start, once with the file already there
        procs = [subprocess.Popen(_extract_cmd(root, weights, out), env=env, stderr=subprocess.PIPE, text=True)
                 for _ in range(2)]
        results = [(p.wait(timeout=180), p.stderr.read()) for p in procs]
        for code, err in results:
            assert code in (0, 2), err
            if code == 2:  # the loser names the winner's pid and the file, in one line
                assert re.search(r"all\.h5: process \d+", err) and len(err.strip().splitlines()) == 1, err
                assert "Traceback" not in err
        assert any(code == 0 for code, _ in results)
        assert sorted(p.name for p in final.parent.iterdir()) == ["all.h5"]  # no partial, lock or tmp left
        assert_same(contents(cache_path(clean, "memtest", "all")), contents(final))


_HOLD = """
import sys, time
from dsdtool.core.lock import OutputLock
lock = OutputLock(sys.argv[1]).acquire()
print("held", flush=True)
time.sleep(120)
"""


def _holder(target: Path, env: dict) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(target)], env=env, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_live_writer_is_never_clobbered_and_a_killed_one_is_taken_over(tmp_path, weights):
    from dsdtool.core.errors import BusyError

    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[2])}
    final = tmp_path / "c" / "memtest" / "all.h5"
    final.parent.mkdir(parents=True)
    partial = Path(str(final) + ".partial")
    partial.write_bytes(b"the live writer's bytes")  # unreadable as HDF5: would have been restarted
    spec = CacheSpec(dataset="memtest", split="all", model="m", model_sha256="0" * 64, height=8, width=8,
                     layer_shapes={"X4": (2, 1, 1)}, has_gt=False, row_start=0, row_stop=2, n_total=2)
    proc = _holder(final, env)
    try:
        for overwrite in (False, True):
            with pytest.raises(BusyError, match=rf"all\.h5: process {proc.pid} .*is writing"):
                CacheWriter.open(final, spec, ["a", "b"], overwrite=overwrite)
        assert partial.read_bytes() == b"the live writer's bytes"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    w = CacheWriter.open(final, spec, ["a", "b"])  # the dead holder's lock is taken over
    assert w.done == 0 and not w.complete
    w.close()
    # a waiting writer gets the lock once the holder finishes
    proc = _holder(final, env)
    threading_timer = __import__("threading").Timer(0.5, lambda: proc.send_signal(signal.SIGTERM))
    threading_timer.start()
    try:
        w = CacheWriter.open(final, spec, ["a", "b"], wait_s=60)
        w.close()
    finally:
        proc.wait()


def test_shards_merge_to_the_unsharded_cache(tmp_path, weights):
    root = make_root(tmp_path / "data", 9, seed=5)
    base = ["extract", "--dataset", "memtest", "--root", root, "--mde", weights, "--layers", "1,4", "--batch-size", 2]
    assert run_cli(*base, "--out", tmp_path / "whole")[0] == 0
    out = tmp_path / "sharded"
    for k in (3, 1):
        code, msg = run_cli(*base, "--out", out, "--shard", f"{k}/3")
        assert code == 0, msg
        assert msg.strip().endswith(f"all.shard-{k}-of-3.h5")
    code, msg = run_cli(*base, "--out", out, "--merge")
    assert code == 2 and "shards [2] of 3" in msg
    code, msg = run_cli(*base, "--out", out, "--shard", "2/3")  # the last shard merges
    assert code == 0 and msg.strip().endswith("all.h5")
    assert sorted(p.name for p in (out / "memtest").iterdir()) == ["all.h5"]  # no shard, lock or partial left
    assert_same(contents(cache_path(tmp_path / "whole", "memtest", "all")), contents(cache_path(out, "memtest", "all")))
    # rerunning a shard after the merge is a no-op
    assert run_cli(*base, "--out", out, "--shard", "1/3")[0] == 0


def _vm_hwm_kb() -> int:
    return int(re.search(r"VmHWM:\s+(\d+)", Path("/proc/self/status").read_text()).group(1))


def _vm_rss_kb() -> int:
    return int(re.search(r"VmRSS:\s+(\d+)", Path("/proc/self/status").read_text()).group(1))


class _CheapMDE:
    """Stands in for the network (same taps and shapes, almost no compute): this test is about the pipeline."""

    pred_key = "disp"

    def __init__(self, mde):
        self.height, self.width, self.shapes = mde.height, mde.width, mde.layer_shapes()
        self.device = mde.device

    def features(self, x):
        b = x.shape[0]
        out = {name: torch.full((b, *shape), 0.5) + x.mean() for name, shape in self.shapes.items()}
        out["X0"] = x
        out["disp"] = x[:, :1] * 0.5
        return out


def test_memory_is_bounded_by_the_batch(tmp_path, weights):
    n = 400
    root = make_root(tmp_path / "data", n, seed=7, hw=(64, 96))
    ds = mem_dataset.MemDataset(root)
    mde = _CheapMDE(load_mde(weights))
    layers = ("X0", "stem", "X1", "X2", "X3", "X4")

    def run(name, rows):
        spec = CacheSpec(dataset="memtest", split="all", model="cheap", model_sha256="0" * 64, height=H, width=W,
                         layer_shapes={k: mde.shapes[k] for k in layers}, has_gt=True, dtype="float32",
                         row_start=0, row_stop=rows, n_total=rows)
        writer = CacheWriter.open(tmp_path / f"{name}.h5", spec, ds.keys[:rows])
        write_features(ds, mde, writer, layers, batch_size=4, dtype="float32", quiet=True)
        writer.finalize()
        return writer.path

    run("warm", 8)  # warm up the allocator and the libraries
    Path("/proc/self/clear_refs").write_text("5")  # reset the peak-RSS mark
    base = _vm_rss_kb()
    path = run("big", n)
    peak_mb = (_vm_hwm_kb() - base) / 1024
    with FeatureCache.open(path) as c:
        stored_mb = sum(np.prod((c.n, *c.shape(k))) * 4 for k in c.names) / 2**20
        np.testing.assert_array_equal(c.read("X0", n - 1), mem_dataset.MemDataset(root)[n - 1].image.transpose(2, 0, 1) / np.float32(255))
    assert stored_mb > 250  # holding the split in memory would show
    assert peak_mb < 40, f"peak RSS grew by {peak_mb:.0f} MB while writing {stored_mb:.0f} MB"


def test_eval_depth_cache_and_native(tmp_path, weights):
    root = make_root(tmp_path / "data", 5, seed=2)
    assert run_cli("extract", "--dataset", "memtest", "--root", root, "--mde", weights, "--layers", "4",
                   "--out", tmp_path / "c")[0] == 0
    path = cache_path(tmp_path / "c", "memtest", "all")
    csv = tmp_path / "depth.csv"
    code, out = run_cli("eval", "depth", "--cache", path, "--scaling", "median", "--out", csv)
    assert code == 0, out and "abs_rel" in out
    df = pd.read_csv(csv)
    assert list(df["key"][:-1]) == FeatureCache.open(path).keys and df["key"].iloc[-1] == "mean"
    assert set(df["scaling"]) == {"median"} and df["gt"].iloc[0].startswith("cache 64x96")
    c = FeatureCache.open(path)
    acc = DepthAccumulator(options={"median_scaling": True})
    for i in range(5):
        acc.update(c.read("gt_depth", i)[0], disp_to_depth(c.read("disp", i)[0])[1])
    np.testing.assert_allclose(df.iloc[-1][["abs_rel", "rmse", "a1"]].astype(float),
                               [acc.compute()[k] for k in ("abs_rel", "rmse", "a1")], rtol=1e-5)
    # native-resolution ground truth, Monodepth2's order (resize the disparity, then invert)
    table = depth_table(EvalDepthConfig(cache=path, scaling="none", gt="native", gt_root=root, crop="garg"))
    ds = mem_dataset.MemDataset(root)
    acc = DepthAccumulator(options={"crop": "garg"})
    for i in range(5):
        gt = ds[i].depth_m
        acc.update(gt, disp_to_native_depth(c.read("disp", i)[0], gt.shape))
    np.testing.assert_allclose(table.iloc[-1]["abs_rel"], acc.compute()["abs_rel"], rtol=1e-6)
    assert table["crop"].iloc[0] == "garg" and table["scaling"].iloc[0] == "none"
    fixed = depth_table(EvalDepthConfig(cache=path, scaling="factor", factor=2.0))
    assert fixed["scale"].iloc[0] == 2.0 and fixed["scaling"].iloc[0] == "factor x2"


def test_cli_error_paths(tmp_path, weights):
    root = make_root(tmp_path / "data", 2, gt=False)
    base = ["extract", "--dataset", "memtest", "--root", root, "--out", tmp_path / "c"]
    for args, needle in [
        (base, "--mde: required"),
        ([*base, "--mde", tmp_path / "nowhere"], "nowhere: not found"),
        ([*base, "--mde", weights, "--layers", "7"], "--layers"),
        ([*base, "--mde", weights, "--dtype", "int8"], "--dtype"),
        ([*base, "--mde", weights, "--shard", "3/2"], "--shard"),
        (["extract", "--dataset", "nosuch", "--root", root, "--mde", weights], "unknown dataset"),
        (["eval", "depth", "--cache", tmp_path / "none.h5"], "none.h5: no feature cache here"),
        (["eval", "depth", "--cache", tmp_path / "none.h5", "--scaling", "abc"], "--scaling"),
        (["eval", "depth", "--cache", tmp_path / "none.h5", "--gt", "native"], "--gt-root"),
    ]:
        code, out = run_cli(*args)
        assert code == 2, (args, out)
        assert needle in out and len(out.strip().splitlines()) == 1, (args, out)
    assert run_cli(*base, "--mde", weights, "--layers", "4")[0] == 0
    code, out = run_cli("eval", "depth", "--cache", cache_path(tmp_path / "c", "memtest", "all"))
    assert code == 2 and "no ground truth" in out


def test_split_name():
    assert split_name("eigen") == "eigen" and split_name(None) == "all"
    assert split_name("/data/splits/my_test_files.txt") == "my_test_files"
    with pytest.raises(CacheError):
        from dsdtool.cache.shards import shard_rows

        shard_rows(10, 2, 0, 2)


def test_extract_and_eval_on_synthetic_kitti(tmp_path, weights, synth_kitti):
    split = synth_kitti["splits"]["test_clear"]
    code, out = run_cli("extract", "--dataset", "kitti", "--root", synth_kitti["root"], "--split", split,
                        "--mde", weights, "--layers", "3", "--out", tmp_path / "c")
    assert code == 0, out
    path = cache_path(tmp_path / "c", "kitti", Path(split).stem)
    c = FeatureCache.open(path)
    assert c.n == synth_kitti["frames"]["test_clear"] and c.has_gt
    assert tuple(c.read("native_hw", 0)) == (64, 208)
    csv = tmp_path / "d.csv"
    code, out = run_cli("eval", "depth", "--cache", path, "--gt", "native", "--gt-root", synth_kitti["root"],
                        "--crop", "garg", "--out", csv)
    assert code == 0, out
    df = pd.read_csv(csv)
    assert len(df) == c.n + 1 and df["gt"].iloc[0].startswith("native")


def test_a_folder_without_intrinsics_is_extracted_with_a_nan_K(tmp_path, weights):
    import cv2

    root = tmp_path / "imgs"
    root.mkdir()
    rng = np.random.default_rng(1)
    for i in range(3):
        cv2.imwrite(str(root / f"{i}.png"), rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    code, out = run_cli("extract", "--dataset", "folder", "--root", root, "--mde", weights, "--layers", "4",
                        "--out", tmp_path / "c")
    assert code == 0, out
    with FeatureCache.open(cache_path(tmp_path / "c", "folder", "all")) as c:
        assert c.n == 3 and np.isnan(c.read("K", slice(None))).all()


def test_merge_while_another_process_merges_names_it(tmp_path, weights):
    root = make_root(tmp_path / "data", 4, seed=2)
    base = ["extract", "--dataset", "memtest", "--root", root, "--mde", weights, "--layers", "4", "--batch-size", 2,
            "--out", tmp_path / "o"]
    assert run_cli(*base, "--shard", "1/2")[0] == 0
    final = cache_path(tmp_path / "o", "memtest", "all")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[2])}
    proc = _holder(final, env)
    try:
        assert run_cli(*base, "--shard", "2/2")[0] == 0  # the last shard finds the merge taken: its shard is done
        code, out = run_cli(*base, "--merge")
        assert code == 2 and f"process {proc.pid} is merging" in out, out
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    code, out = run_cli(*base, "--merge")
    assert code == 0 and out.strip().endswith("all.h5")
