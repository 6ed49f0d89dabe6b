"""EpochBatches: one DataLoader for every epoch (persistent workers) draws, epoch by epoch, the
batches of the fresh shuffled DataLoader it replaces; the machine's default worker count."""

from __future__ import annotations

import os

import pytest
import torch

from dsdtool.compute import devices, distributed
from dsdtool.compute.parallel import EpochBatches, RankBatches


class _Keys:
    def __len__(self):
        return 10

    def __getitem__(self, key):
        return torch.tensor(key)


def _fresh(n, bs, rank, world, seed):
    """What train-mde's loader drew before: a new DataLoader per epoch, its generator seeded."""
    gen = torch.Generator()
    gen.manual_seed(seed)
    if world == 1:
        loader = torch.utils.data.DataLoader(range(n), batch_size=bs, shuffle=True, drop_last=n >= bs, generator=gen)
    else:
        loader = torch.utils.data.DataLoader(range(n), batch_sampler=RankBatches(n, bs, rank, world, gen), generator=gen)
    return [b.tolist() for b in loader]


@pytest.mark.parametrize("n,bs,rank,world", [(10, 4, 0, 1), (3, 4, 0, 1), (10, 4, 1, 2), (3, 4, 0, 2)])
def test_each_epoch_draws_the_fresh_loaders_batches(n, bs, rank, world):
    batches = EpochBatches(n, bs, rank, world, lambda e: 7 * 1000003 + e)
    loader = torch.utils.data.DataLoader(_Keys(), batch_sampler=batches, generator=torch.Generator())
    orders = []
    for epoch in (0, 1, 2):
        batches.epoch = epoch
        got = [b.tolist() for b in loader]
        assert all(e == epoch for batch in got for e, _ in batch)  # every key carries its epoch
        orders.append([[j for _, j in batch] for batch in got])
        assert orders[-1] == _fresh(n, bs, rank, world, 7 * 1000003 + epoch)
    assert len(loader) == len(orders[0]) and orders[0] != orders[1]


@pytest.mark.parametrize("cpus,ranks,want", [(1, 1, 0), (2, 1, 0), (3, 1, 2), (16, 1, 8), (64, 1, 8), (16, 4, 3), (8, 4, 0), (12, 4, 2)])
def test_default_workers_follow_the_cpus_per_rank(monkeypatch, cpus, ranks, want):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(cpus)), raising=False)
    monkeypatch.setattr(distributed, "context", lambda: distributed.Dist(0, ranks, 0, ranks))
    assert devices.default_workers() == want
