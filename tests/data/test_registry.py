"""Every registered dataset, whatever it is: a tiny instance opens, reads, inspects and is offered
by the CLI. Parametrised over the registry, so a new dataset module needs no test list edited:
it gets a writer in ``dsdtool.data.synth`` or a ``write_example(root)`` classmethod."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from dsdtool.cli import app
from dsdtool.data.base import (
    DATASETS,
    Sample,
    _format_modules,
    _load_registry,
    dataset_class,
    open_dataset,
)
from dsdtool.data.inspect import inspect_dataset
from dsdtool.data.synth.build import FORMATS, SynthConfig, synthesize

_load_registry()
# The project's own datasets (tests may register more, e.g. in-memory ones, at run time).
NAMES = sorted(n for n, cls in DATASETS.items() if cls.__module__ in _format_modules())


def write_example(name: str, root) -> str | None:
    """A tiny instance of dataset ``name`` under ``root``; returns the split to open."""
    if name in FORMATS:
        world = "drone" if name == "midair" else "driving"
        m = synthesize(SynthConfig(out=root, world=world, fmt=name, frames=3, val_frames=3, test_frames=1,
                                   seq_frames=3, conditions=("clear",), height=64, width=96 if world == "driving" else 64,
                                   quiet=True))
        return str(m["splits"]["train"])
    cls = dataset_class(name)
    if not hasattr(cls, "write_example"):
        pytest.fail(f"dataset {name}: give it a writer in dsdtool.data.synth.build.FORMATS or a "
                    "write_example(root) classmethod, so the registry tests can build a tiny instance")
    return cls.write_example(root)


@pytest.fixture(scope="module", params=NAMES)
def example(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(request.param)
    return request.param, root, write_example(request.param, root)


def test_the_registry_holds_the_published_formats():
    assert {"kitti", "kitti2015", "cityscapes", "ddad", "midair", "folder"} <= set(NAMES)


def test_opens_and_reads_samples(example):
    name, root, split = example
    ds = open_dataset(name, root, split)
    assert len(ds) >= 1 and len(ds.keys) == len(ds)
    s = ds[0]
    assert isinstance(s, Sample) and s.key == ds.keys[0]
    assert s.image.dtype == np.uint8 and s.image.ndim == 3 and s.image.shape[2] == 3
    assert s.K.shape == (3, 3)
    if s.depth_m is not None:
        assert s.depth_m.shape == s.image.shape[:2] and s.depth_m.dtype == np.float32


def test_inspects_cleanly(example):
    name, root, split = example
    rep = inspect_dataset(name, root, split, samples=1)
    assert rep.ok and rep.n >= 1 and rep.read == 1


def test_has_its_evaluation_facts(example):
    cls = dataset_class(example[0])
    assert cls.max_depth_m > 0 and cls.eval_crop in (None, "garg", "eigen")


def test_offered_by_the_cli(example):
    name = example[0]
    for cmd in (["datasets", "inspect", "--help"], ["extract", "--help"]):
        out = CliRunner().invoke(app, cmd, terminal_width=200).output
        assert name in out, f"`dsdtool {' '.join(cmd)}` does not list dataset {name}"
