"""typer's ``CliRunner.invoke`` builds the click command from the app at every call (every option
of every command: a tenth of a second or more, in hundreds of tests). The tests build it once per
state of what it is built from, as one ``dsdtool`` process does: the app, and the detector and
dataset registries (a detector's flags are generated from its class when the command is built).
"""

from __future__ import annotations

import typer.testing

_BUILD = typer.testing._get_command
_BUILT: dict[tuple, tuple[object, object]] = {}


def _state(app) -> tuple:
    from dsdtool.data.base import DATASETS
    from dsdtool.detectors.registry import DETECTORS, get_detector

    # each detector by the class its "module:Class" line resolves to now, and that class's flags
    detectors = tuple((k, id(cls := get_detector(k)), id(cls.cli_flags)) for k in DETECTORS)
    return id(app), detectors, tuple((k, id(c)) for k, c in DATASETS.items())


def built_command(app):
    """The click command of ``app``, built again only when the app or a registry changed."""
    key = _state(app)
    hit = _BUILT.get(key)
    if hit is None or hit[0] is not app:  # an id reused by another app after the first was freed
        hit = _BUILT[key] = (app, _BUILD(app))
    return hit[1]


def build_once(monkeypatch) -> None:
    monkeypatch.setattr(typer.testing, "_get_command", built_command)
