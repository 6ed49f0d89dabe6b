"""Shared test fixtures. Everything runs on CPU with tiny data the project makes itself."""

from __future__ import annotations

import os

# Two cores are shared by the whole suite: keep every library single-threaded in tests.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import pytest  # noqa: E402


def pytest_addoption(parser):
    parser.addoption("--device", action="store", default="cpu", help="torch device for model tests")


# `make test` runs two xdist workers that take whole modules (--dist loadscope) in collection
# order (--no-loadscope-reorder). The longest modules go first, so that the short ones fill in
# at the end instead of a long one running alone while the other worker waits; re-rank them
# from `make test`'s --durations when a module grows. A module not listed keeps its place after
# these; the order within a module never changes.
LONGEST_FIRST = (
    "tests/benchmark/test_demo.py",  # builds the session's tiny demo run first (conftest)
    "tests/benchmark/test_demo_bench.py",
    "tests/reliability/test_kill9.py",
    "tests/benchmark/test_reproduction.py",  # reads that demo run: by now it is built
    "tests/distributed/test_train_torchrun.py",
    "tests/distributed/test_fit_torchrun.py",
    "tests/monitor/test_export.py",
    "tests/monitor/test_interrupts.py",
    "tests/detectors/test_cli.py",
    "tests/distributed/test_infer_torchrun.py",
    "tests/cache/test_extract.py",
    "tests/docs/test_doc_blocks.py",
    "tests/detectors/test_golden.py",
    "tests/detectors/test_wider.py",
    "tests/uav/test_pipeline.py",
    "tests/models/test_train_mde.py",
    "tests/detectors/test_conformance.py",
    "tests/detectors/test_repeat.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {module: i for i, module in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))  # stable: in-module order kept


@pytest.fixture(scope="session", autouse=True)
def _session_shortcuts():
    """What only saves the suite time: demo runs time the machine's reference speed in one
    forward instead of ten (tests/_helpers/reference.py), and CliRunner builds the click command
    once per app and registry state instead of at every invoke (tests/_helpers/cli_command.py)."""
    from tests._helpers.cli_command import build_once
    from tests._helpers.reference import shorten_reference_speed

    mp = pytest.MonkeyPatch()
    shorten_reference_speed(mp)
    build_once(mp)
    yield
    mp.undo()


@pytest.fixture
def device(request) -> str:
    return request.config.getoption("--device")


# --- synthetic datasets in the real formats (dsdtool.data.synth) ---------------------------
# Session-scoped and tiny: each is written once per test session into a temporary folder and
# returned as the writer's manifest: {"root": Path, "splits": {name: split file}, "frames":
# {name: count}, "format", "world", "height", "width", ...}. Splits: train, val, test_clear,
# test_fog, test_night (paired with test_clear: same scenes, only the shift differs).

_SYNTH_SMALL = dict(frames=4, val_frames=3, test_frames=2, seq_frames=4, conditions=("clear", "fog", "night"), seed=0)


def _synth(tmp_path_factory, name, **kw):
    from dsdtool.data.synth import write_synthetic

    return write_synthetic(tmp_path_factory.mktemp(name), **{**_SYNTH_SMALL, **kw})


@pytest.fixture(scope="session")
def synth_kitti(tmp_path_factory) -> dict:
    """KITTI raw drives (64x208, stereo, Velodyne, OXTS, proj_depth) of the driving world."""
    return _synth(tmp_path_factory, "synth_kitti", fmt="kitti", height=64, width=208)


@pytest.fixture(scope="session")
def synth_kitti2015(tmp_path_factory) -> dict:
    """KITTI 2015 training/ scenes (64x208): image_2/3 (_10, _11), disp_occ_0, disp_noc_0, obj_map, calib."""
    return _synth(tmp_path_factory, "synth_kitti2015", fmt="kitti2015", height=64, width=208)


@pytest.fixture(scope="session")
def synth_cityscapes(tmp_path_factory) -> dict:
    """Cityscapes left/right images, disparity and camera JSON (64x128)."""
    return _synth(tmp_path_factory, "synth_cityscapes", fmt="cityscapes", height=64, width=128)


@pytest.fixture(scope="session")
def synth_ddad(tmp_path_factory) -> dict:
    """DDAD / DGP scenes of CAMERA_01 + LIDAR (64x102)."""
    return _synth(tmp_path_factory, "synth_ddad", fmt="ddad", height=64, width=102)


@pytest.fixture(scope="session")
def synth_midair(tmp_path_factory) -> dict:
    """Mid-Air climates (drone world, 64x64, 8-frame flights): sunny, foggy, night."""
    return _synth(tmp_path_factory, "synth_midair", world="drone", fmt="midair", height=64, width=64,
                  frames=8, val_frames=8, test_frames=8, seq_frames=8, stereo=False)
