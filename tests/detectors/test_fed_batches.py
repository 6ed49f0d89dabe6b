"""The detectors' training feed: streamed batches (the cache over its memory budget), read ahead or
not, equal the preloaded ones; the logged losses are read every LOG_EVERY steps, not at each step,
with the same values; a fit streamed from the file equals the fit from memory bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dsdtool.detectors import training
from dsdtool.detectors.training import CacheBatches, TrainTask, run_training
from tests._helpers.caches import open_cache, write_test_cache


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    rng = np.random.default_rng(0)
    n = 14
    path = write_test_cache(tmp_path_factory.mktemp("fed") / "train.h5",
                            {"X0": rng.random((n, 3, 16, 32), dtype=np.float32),
                             "X3": rng.standard_normal((n, 4, 2, 4)).astype(np.float32)},
                            rng.random((n, 1, 16, 32), dtype=np.float32))
    return open_cache(path)


def test_streamed_batches_equal_preloaded(cache):
    ref = list(CacheBatches(cache, ("X3", "disp"), 4).epoch(5))
    assert not CacheBatches(cache, ("X3",), 4).streams
    for ahead in (0, 2):
        feed = CacheBatches(cache, ("X3", "disp"), 4, preload_max_bytes=0, read_ahead=ahead)
        assert feed.streams
        got = list(feed.epoch(5))
        assert len(got) == len(ref)
        for a, b in zip(got, ref, strict=True):
            assert all(torch.equal(a[k], b[k]) and a[k].dtype == torch.float32 for k in b)


def _task(as_tensors: bool):
    torch.manual_seed(0)
    net = torch.nn.Linear(32, 1)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)

    def step(batch):
        loss = net(batch["X3"].flatten(1)).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        return {"loss": loss.detach() if as_tensors else loss.item(), "const": 1.5}

    return TrainTask(modules={"net": net}, optimizers={"opt": opt}, step=step, lr_of="opt")


def test_losses_are_read_every_log_every_steps_with_the_same_values(cache, monkeypatch):
    batches = CacheBatches(cache, ("X3",), 2)  # 7 steps an epoch
    floats = run_training(_task(False), batches, epochs=2, seed=0)
    reads = []
    real = training._read_losses
    monkeypatch.setattr(training, "_read_losses", lambda pending, *a: reads.append(len(pending)) or real(pending, *a))
    monkeypatch.setattr(training, "LOG_EVERY", 3)
    tensors = run_training(_task(True), batches, epochs=2, seed=0)
    assert reads == [3, 3, 1] * 2  # per epoch: every 3 steps and the rest at its end, never per step
    assert [list(r) for r in tensors.steps] == [list(r) for r in floats.steps]  # same columns, same order
    for a, b in zip(tensors.steps, floats.steps, strict=True):
        assert {k: v for k, v in a.items() if k != "seconds"} == {k: v for k, v in b.items() if k != "seconds"}
    assert [r["loss"] for r in tensors] == [r["loss"] for r in floats]


def test_a_fit_streamed_from_the_file_equals_the_fit_from_memory(cache, tmp_path, monkeypatch):
    from dsdtool.detectors.vae import VAEConfig, VAEDetector

    def fit(budget):
        monkeypatch.setattr(training, "PRELOAD_MAX_BYTES", budget)
        det = VAEDetector(VAEConfig(epochs=2, batch_size=4, image_height=16, image_width=32, hidden=16))
        det.fit(cache, seed=1, work_dir=tmp_path / str(budget))
        return det

    mem, streamed = fit(2 << 30), fit(0)
    a, b = mem.model.state_dict(), streamed.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert [r["mse"] for r in mem.train_log] == [r["mse"] for r in streamed.train_log]


def test_scoring_reads_ahead_the_same_batches(cache):
    import threading

    plain = list(cache.iter_batches(["X3", "disp"], 4, read_ahead=0))
    threads = set()
    real = cache.read

    def spy(*a, **k):
        threads.add(threading.current_thread().name)
        return real(*a, **k)

    cache.read = spy
    try:
        ahead = list(cache.iter_batches(["X3", "disp"], 4))  # the default: READ_AHEAD batches ahead
        first = next(iter(cache.iter_batches("X3", 4)))  # leaving early stops the reader
    finally:
        del cache.read
    assert threads == {"dsdtool-prefetch"}
    assert len(ahead) == len(plain) and np.array_equal(first[1], plain[0][1]["X3"])
    for (ia, da), (ib, db) in zip(ahead, plain, strict=True):
        assert np.array_equal(ia, ib) and all(np.array_equal(da[k], db[k]) for k in db)


def test_vae_criterion_reuses_the_training_scores_of_its_fit(cache, monkeypatch):
    from dsdtool.detectors.vae import VAEConfig, VAEDetector

    calls = []
    real = VAEDetector._l2
    monkeypatch.setattr(VAEDetector, "_l2", lambda self, c, **kw: calls.append(kw["device"]) or real(self, c, **kw))
    det = VAEDetector(VAEConfig(epochs=1, batch_size=4, image_height=16, image_width=32, hidden=16)).fit(cache)
    assert calls == ["cpu"]  # one pass over the training cache (the Gamma thresholds'), not a second on the CPU
    l2 = real(det, cache, device="cpu", batch_size=64, quiet=True)
    assert det.fit_info["train_recon_mse"] == float(np.mean(l2 ** 2)) / (3 * 16 * 32)
