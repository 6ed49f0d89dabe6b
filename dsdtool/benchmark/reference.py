"""The machine's reference speed: a bare ResNet-18 encoder forward at 320x96, batch 8 (images/s).

Printed beside every absolute time (the demo's stages, ``make bench``, docs/measurements.md),
so that times from machines of different speed can be read against each other.
"""

from __future__ import annotations

from dsdtool.core.provenance import cpu_model


def reference_speed(batch: int = 8, iters: int = 10, warmup: int = 3) -> float:
    """The machine's reference speed (images/s): a bare ResNet-18 encoder forward at 320x96.

    Printed beside every absolute time (the demo's stages, ``make bench``), so that times from
    machines of different speed can be read against each other (they differ about 2x): ``warmup``
    untimed forwards, then ``iters`` timed ones (fewer where the figure is only printed, as in the
    test suite).
    """
    import time

    import torch

    from dsdtool.models.monodepth2 import ResnetEncoder

    net = ResnetEncoder(18).eval()
    x = torch.rand(batch, 3, 96, 320)
    with torch.no_grad():
        for _ in range(warmup):
            net(x)
        t0 = time.perf_counter()
        for _ in range(iters):
            net(x)
    return batch * iters / (time.perf_counter() - t0)


def reference_text(rate: float) -> str:
    """One line naming the reference speed ``rate`` and the threads it ran on."""
    import torch

    return (f"machine reference: bare ResNet-18 forward at 320x96, batch 8: {rate:.1f} images/s "
            f"({torch.get_num_threads()} torch threads, {cpu_model()})")


def best_of(fn, repeat: int = 3, clock=None) -> float:
    """The shortest of ``repeat`` timings (s) of ``fn`` by ``clock`` (default: wall time,
    ``time.perf_counter``)."""
    import time

    clock = clock or time.perf_counter
    times = []
    for _ in range(repeat):
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return min(times)


def interleaved(base, ours, repeat: int = 5, *, warmup: bool = False, sync=None) -> tuple[float, float]:
    """Best-of wall times (s) of two functions run alternately, so that a change of the host's
    speed between minutes hits both alike (a ratio measured side by side); ``warmup`` runs each
    once untimed first, ``sync`` (e.g. ``torch.cuda.synchronize``) after every call."""
    import time

    calls = ((base, []), (ours, []))
    if warmup:
        for fn, _ in calls:
            fn()
            if sync is not None:
                sync()
    for _ in range(repeat):
        for fn, acc in calls:
            t0 = time.perf_counter()
            fn()
            if sync is not None:
                sync()
            acc.append(time.perf_counter() - t0)
    return min(calls[0][1]), min(calls[1][1])
