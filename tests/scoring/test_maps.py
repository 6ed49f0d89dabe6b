"""The maps writer: files written in the background are the synchronous ones, byte for byte; a
failure in the writer thread is raised in the scoring thread; nothing handed over is lost."""

from __future__ import annotations

import io
import threading
import time
import types

import numpy as np
import pandas as pd
import pytest

from dsdtool.scoring import maps as maps_mod
from dsdtool.scoring.maps import MAP_INDEX, MapWriter
from dsdtool.scoring.run import _score_rows_and_maps

KEYS = [f"k{i}" for i in range(10)]


def _batches():
    rng = np.random.default_rng(0)
    return [(np.arange(s, s + 4)[: 10 - s], rng.random((min(4, 10 - s), 6, 9), dtype=np.float32) * 3)
            for s in range(0, 10, 4)]


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def _writer_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("maps ")]


def test_background_maps_are_the_synchronous_files_byte_for_byte(tmp_path):
    w = MapWriter(tmp_path, KEYS, n_png=1).child("X3")
    for rows, m in _batches():
        w.write(rows, m, m * 2)
        m[:] = -1.0  # the caller may reuse its buffer at once: copies were queued
    w.close()
    assert _writer_threads() == []
    index = pd.read_csv(tmp_path / "X3" / MAP_INDEX)
    assert list(index["row"]) == list(range(10)) and list(index["key"]) == KEYS
    for rows, m in _batches():
        for r, one in zip(rows, m, strict=True):
            assert (tmp_path / "X3" / f"{r:06d}.npy").read_bytes() == _npy_bytes(one.astype(np.float16))
            assert (tmp_path / "X3" / f"{r:06d}_pred.npy").read_bytes() == _npy_bytes((one * 2).astype(np.float16))
    assert (tmp_path / "X3" / "000000.png").exists()


def _failing_on(n: int, monkeypatch, delay: float = 0.0):
    calls = []
    real = maps_mod.atomic_write_npy

    def write(path, array):
        calls.append(path.name)
        time.sleep(delay)
        if len(calls) == n:
            raise OSError(f"disk full at {path.name}")
        real(path, array)

    monkeypatch.setattr(maps_mod, "atomic_write_npy", write)
    return calls


def test_a_failure_in_the_writer_thread_is_raised_in_the_scoring_thread(tmp_path, monkeypatch):
    _failing_on(3, monkeypatch)
    w = MapWriter(tmp_path, KEYS, n_png=0).child("sigma")
    with pytest.raises(OSError, match="disk full at 000002.npy"):  # at a later write or at close
        for rows, m in _batches():
            w.write(rows, m)
        w.close()
    w.close()  # the thread is gone: closing again neither hangs nor writes an index
    assert _writer_threads() == []
    assert not (tmp_path / "sigma" / MAP_INDEX).exists()
    assert sorted(p.name for p in (tmp_path / "sigma").iterdir()) == ["000000.npy", "000001.npy"]


class _Interrupted:
    """A detector whose scoring hands 3 batches of maps over, then is interrupted."""

    name = "stub"
    cfg = types.SimpleNamespace()

    def score(self, cache, *, maps, **_):
        w = maps.child("u")
        for rows, m in _batches():
            w.write(rows, m)
        raise KeyboardInterrupt


def test_an_interrupted_score_still_writes_every_map_handed_over(tmp_path, monkeypatch):
    calls = _failing_on(0, monkeypatch, delay=0.02)  # a slow disk: the queue is still full at the interrupt
    cfg = types.SimpleNamespace(amp="off", batch_size=4, seed=0)
    with pytest.raises(KeyboardInterrupt):
        _score_rows_and_maps(_Interrupted(), types.SimpleNamespace(n=10), cfg, "cpu", MapWriter(tmp_path, KEYS),
                             True, types.SimpleNamespace(active=False))
    assert len(calls) == 10 and _writer_threads() == []
    assert sorted(p.name for p in (tmp_path / "u").iterdir()) == [f"{r:06d}.npy" for r in range(10)]


def test_a_writer_failure_does_not_hide_the_scoring_error(tmp_path, monkeypatch, caplog):
    _failing_on(10, monkeypatch, delay=0.02)  # the last file fails after the interrupt
    cfg = types.SimpleNamespace(amp="off", batch_size=4, seed=0)
    with pytest.raises(KeyboardInterrupt):
        _score_rows_and_maps(_Interrupted(), types.SimpleNamespace(n=10), cfg, "cpu", MapWriter(tmp_path, KEYS),
                             True, types.SimpleNamespace(active=False))
    assert _writer_threads() == []
    assert "writing maps failed: disk full at 000009.npy" in caplog.text
