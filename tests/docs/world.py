"""The tiny world the docs' blocks run on, written with the project's own writers.

``build_world(root)`` writes, once per session:

- ``data/kitti_raw`` (KITTI raw drives), ``data/ddad`` (DDAD / DGP), ``data/kitti2015`` (KITTI
  2015 training scenes) and ``data/midair`` (Mid-Air flights of the drone world) by
  ``dsdtool.data.synth.write_synthetic``: 64x96 (Mid-Air 64x64) images, a few frames per split,
  test splits clear, fog and night;
- ``splits/``: the bundled KITTI split names (eigen, eigen_zhou_train, ...) as lists of the
  synthetic drives' frames; ``bin/dsdtool`` (first on the blocks' PATH) is the CLI with the
  bundled split folder pointed here, and :func:`bundled_splits_here` does the same in-process
  (the library itself reads no environment variable);
- ``weights/mono_640x192``: a randomly initialised (seed 0) Monodepth2 in the released folder
  format (``encoder.pth`` with height/width, ``depth.pth``), at 64x96.

``prepare_page(dir, world)`` makes one page's working directory: ``data/*`` and ``weights/*``
linked to the world, ``datasets/`` linked to the repo's, plus what that page's prose says the
reader already has (``PAGE_INPUTS``).
"""

from __future__ import annotations

import contextlib
import shutil
from pathlib import Path

H, W = 64, 96
SYNTH = dict(frames=4, val_frames=3, test_frames=3, seq_frames=4, height=H, width=W,
             conditions=("clear", "fog", "night"), seed=0)
# the bundled KITTI split files (dsdtool.data.kitti.KITTI_SPLITS) and the synthetic split each stands for
KITTI_SPLIT_STANDINS = {
    "eigen/test_files.txt": "test_clear",
    "eigen_benchmark/test_files.txt": "test_clear",
    "eigen_zhou/train_files.txt": "train",
    "eigen_zhou/val_files.txt": "val",
    "eigen_full/train_files.txt": "train",
    "eigen_full/val_files.txt": "val",
}


def build_world(root: Path) -> Path:
    import torch

    from dsdtool.data.synth import write_synthetic
    from dsdtool.models import Monodepth2, save_monodepth2

    root = Path(root)
    data = root / "data"
    kitti = write_synthetic(data / "kitti_raw", world="driving", fmt="kitti", **SYNTH)
    write_synthetic(data / "ddad", world="driving", fmt="ddad", **SYNTH)
    write_synthetic(data / "kitti2015", world="driving", fmt="kitti2015", **SYNTH)
    write_synthetic(data / "midair", world="drone", fmt="midair", **{**SYNTH, "frames": 4, "val_frames": 4,
                    "test_frames": 4, "width": H, "stereo": False})
    for rel, split in KITTI_SPLIT_STANDINS.items():
        dst = root / "splits" / "kitti" / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(kitti["splits"][split], dst)
    torch.manual_seed(0)
    net = Monodepth2(18)
    for m in net.modules():  # non-trivial BatchNorm statistics so every tap carries signal
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    save_monodepth2(net, root / "weights" / "mono_640x192", height=H, width=W, use_stereo=False)
    _write_cli(root)
    return root


def _write_cli(root: Path) -> None:
    """``bin/dsdtool``: the CLI of this interpreter, with the bundled KITTI split names read from
    ``root/splits``, each call forked from the world's CLI server where it runs (:func:`cli_server`)."""
    from tests.docs.forkserver import client_source

    script = root / "bin" / "dsdtool"
    script.parent.mkdir(parents=True, exist_ok=True)
    script.write_text(client_source(server_socket(root), root / "splits"))
    script.chmod(0o755)


def server_socket(root: Path) -> Path:
    """Where the world's CLI server listens (a short path: unix sockets take about 100 bytes)."""
    import hashlib
    import tempfile

    return Path(tempfile.gettempdir()) / f"dsd-docs-{hashlib.sha1(str(root).encode()).hexdigest()[:12]}.sock"


@contextlib.contextmanager
def cli_server(root: Path, env: dict):
    """The world's CLI server (tests/docs/forkserver.py) running while the block is open."""
    import subprocess
    import sys
    import time

    sock = server_socket(root)
    proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("forkserver.py")), str(sock),
                             str(root / "splits")], env=env)
    try:
        deadline = time.monotonic() + 120
        while not sock.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        yield proc
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        sock.unlink(missing_ok=True)


@contextlib.contextmanager
def bundled_splits_here(world: Path):
    """In this process, the bundled KITTI split names read from ``world/splits`` (restored after)."""
    import dsdtool.data.base as base
    import dsdtool.data.kitti as kitti

    saved = base.bundled_splits_dir, kitti.bundled_splits_dir
    base.bundled_splits_dir = kitti.bundled_splits_dir = lambda: Path(world) / "splits"
    try:
        yield
    finally:
        base.bundled_splits_dir, kitti.bundled_splits_dir = saved


def _stereo_inputs(page: Path, world: Path) -> None:
    """docs/stereo.md: a rectified pair with its KITTI raw calibration, the same pair as L/R, and
    a MobileStereoNet-2D checkpoint in the released layout (random weights)."""
    drive = sorted((world / "data" / "kitti_raw").glob("*/*_sync"))[0]
    left = sorted((drive / "image_02" / "data").glob("*.png"))[0]
    right = drive / "image_03" / "data" / left.name
    for name, src in (("0000000005_l.png", left), ("0000000005_r.png", right), ("L.png", left), ("R.png", right)):
        shutil.copyfile(src, page / name)
    (page / "2011_09_26").mkdir()
    shutil.copyfile(drive.parent / "calib_cam_to_cam.txt", page / "2011_09_26" / "calib_cam_to_cam.txt")
    shutil.copyfile(drive.parent / "calib_cam_to_cam.txt", page / "calib.txt")
    import torch

    from dsdtool.models.msnet2d import MSNet2D

    torch.manual_seed(0)  # MobileStereoNet's train.py layout, random weights: no weights ship
    state = {f"module.{k}": v for k, v in MSNet2D(192).state_dict().items()}
    torch.save({"epoch": 0, "model": state}, page / "MSNet2D_SF_DS_KITTI2015.ckpt")


def _scores_inputs(page: Path, world: Path) -> None:
    """docs/report.md: a demo run's scores.csv (ID kitti:test_clear; OOD kitti:test_fog, test_night),
    stood in for by the report's golden scores under the demo's dataset name, and three runs of it
    (scores_seed0..2.csv: the same rows, each score moved by its own small noise), and per-image
    depth CSVs of the three splits (depth/SPLIT.csv) for --risk."""
    import numpy as np
    import pandas as pd

    golden = pd.read_csv(Path(__file__).resolve().parents[1] / "report" / "golden" / "scores.csv")
    golden["dataset"] = "kitti"
    golden.to_csv(page / "scores.csv", index=False)
    for seed in range(3):
        run = golden.copy()
        run["score"] += np.random.default_rng(seed).normal(0, 0.05, len(run))
        run.to_csv(page / f"scores_seed{seed}.csv", index=False)
    for world_dir, fog in (("w0", "test_fog_s0.32"), ("w1", "test_fog_s0.26")):  # worlds of their own
        (page / world_dir).mkdir()
        golden.replace({"split": {"test_fog": fog}}).to_csv(page / world_dir / "scores.csv", index=False)
    # `eval depth`'s per-image CSVs of the three splits (one row per image, then the mean row): --risk's Abs Rel
    (page / "depth").mkdir()
    rng = np.random.default_rng(7)
    for split, keys in golden.groupby("split")["key"]:
        keys = sorted(set(keys))
        abs_rel = rng.uniform(0.05, 0.4, len(keys))
        rows = pd.DataFrame({"dataset": "kitti", "split": split, "key": [*keys, "mean"],
                             "abs_rel": [*abs_rel, float(abs_rel.mean())]})
        rows.to_csv(page / "depth" / f"{split}.csv", index=False)


def _uav_inputs(page: Path, world: Path) -> None:
    """docs/uav.md: a Mid-Air test split file and a depth network at weights/sc_depth_midair."""
    (page / "splits").mkdir()
    shutil.copyfile(world / "data" / "midair" / "splits" / "test_clear.txt", page / "splits" / "midair_test.txt")
    (page / "weights" / "sc_depth_midair").symlink_to(world / "weights" / "mono_640x192", target_is_directory=True)


def _network_inputs(page: Path, world: Path) -> None:
    """docs/mde_and_cache.md: Depth Anything V2 in the two forms a user has (random, tiny):
    the model hub's folder, at hub/depth-anything/Depth-Anything-V2-Small-hf (the page's first
    block saves it to weights/Depth-Anything-V2-Small-hf as a user would from the hub), and a
    released-layout checkpoint at weights/depth_anything_v2_vits.pth; and the reader's own module
    of the plug-in recipe, mynets/litemono.py."""
    import json

    import torch

    from tests._helpers.networks import DEPTH_TAPS, released_layout, tiny_depth_anything

    folder = page / "hub" / "depth-anything" / "Depth-Anything-V2-Small-hf"
    tiny_depth_anything(seed=0).save_pretrained(folder)
    (folder / "preprocessor_config.json").write_text(json.dumps({
        "image_processor_type": "DPTImageProcessor", "do_normalize": True, "image_mean": [0.485, 0.456, 0.406],
        "image_std": [0.229, 0.224, 0.225], "size": {"height": 518, "width": 518}, "keep_aspect_ratio": True,
        "ensure_multiple_of": 14}))
    model = tiny_depth_anything(width=64, depth=12, heads=1, seed=1, out_indices=[b + 1 for b in DEPTH_TAPS[12]])
    torch.save(released_layout(model), page / "weights" / "depth_anything_v2_vits.pth")
    # the reader's own network of the plug-in recipe: four encoder stages and a sigmoid disparity
    (page / "mynets").mkdir()
    (page / "mynets" / "litemono.py").write_text(LITEMONO)


LITEMONO = """import torch
from torch import nn


class Encoder(nn.Module):
    def __init__(self):
        super().__init__()
        self.stages = nn.ModuleList([nn.Conv2d(3 if i == 0 else 8, 8, 3, stride=4 if i == 0 else 2, padding=1)
                                     for i in range(4)])

    def forward(self, x):
        for s in self.stages:
            x = torch.relu(s(x))
        return x


class LiteMono(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder = Encoder()
        self.head = nn.Conv2d(8, 1, 1)

    def forward(self, x):
        d = torch.sigmoid(self.head(self.encoder(x)))
        return torch.nn.functional.interpolate(d, size=x.shape[-2:], mode="bilinear", align_corners=False)


def build():
    torch.manual_seed(0)
    return LiteMono().eval()
"""


PAGE_INPUTS = {"docs/stereo.md": _stereo_inputs, "docs/report.md": _scores_inputs, "docs/uav.md": _uav_inputs,
               "docs/mde_and_cache.md": _network_inputs}


def prepare_page(page_dir: Path, world: Path, page: str, repo: Path) -> Path:
    page_dir = Path(page_dir)
    for top in ("data", "weights"):
        (page_dir / top).mkdir(parents=True, exist_ok=True)
        for src in sorted((world / top).iterdir()):
            (page_dir / top / src.name).symlink_to(src, target_is_directory=src.is_dir())
    (page_dir / "datasets").symlink_to(repo / "datasets", target_is_directory=True)
    if page in PAGE_INPUTS:
        PAGE_INPUTS[page](page_dir, world)
    return page_dir
