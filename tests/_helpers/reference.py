"""The machine's reference speed, measured briefly in the tests.

Every demo run measures it before and after its stages (:func:`dsdtool.benchmark.reference.reference_speed`:
3 untimed and 10 timed ResNet-18 forwards, about 5 s per run at 38 images/s); the tests only print
the figure, so in them it times one forward after one warm-up. tests/conftest.py sets this up for
the test session, the memtest CLI (tests/_helpers/datasets.py run as a script) for its children.
"""

from __future__ import annotations

import functools

WARMUP, ITERS = 1, 1


def shorten_reference_speed(monkeypatch=None) -> None:
    """Point ``dsdtool.benchmark.reference.reference_speed`` at one warm-up and one timed forward
    (through ``monkeypatch`` when given, so that it is undone with it)."""
    from dsdtool.benchmark import reference

    if isinstance(reference.reference_speed, functools.partial):
        return
    short = functools.partial(reference.reference_speed, warmup=WARMUP, iters=ITERS)
    if monkeypatch is None:
        reference.reference_speed = short
    else:
        monkeypatch.setattr(reference, "reference_speed", short)
