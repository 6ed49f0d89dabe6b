"""Frozen configuration dataclasses, one per command: the only place defaults live.

The CLI builds one of these from its options and hands it to ONE library function. Every
output folder gets the resolved config as ``config.json`` (:func:`write_config`), and every
checkpoint stores the config that made it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from dsdtool.errors import ConfigError


def to_dict(cfg) -> dict:
    """A JSON-ready dict of a config dataclass (paths as strings)."""

    def conv(v):
        if isinstance(v, Path):
            return str(v)
        if isinstance(v, tuple | list):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v

    return {f.name: conv(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}


def write_config(cfg, folder: Path, name: str = "config.json") -> Path:
    """Write the resolved ``cfg`` as JSON into ``folder`` (atomically) and return the path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    tmp = path.with_suffix(path.suffix + ".tmp")
    payload = {"command": type(cfg).__name__, **to_dict(cfg)}
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
    return path


def parse_split_ref(text: str, field: str) -> tuple[str, str]:
    """Parse ``DATASET:SPLIT`` (e.g. ``kitti:eigen``) into its two parts."""
    parts = text.split(":")
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"{field}: expected DATASET:SPLIT (e.g. synth_kitti:test_clear), got {text!r}")
    return parts[0], parts[1]


# --- eval ood -----------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalOODConfig:
    """`dsdtool eval ood`: OOD metrics per (detector, variant) from a scores file."""

    scores: Path
    id_ref: tuple[str, str]
    ood_refs: tuple[tuple[str, str], ...]
    convention: str = "dsdtool"
    out: Path | None = None
    detector: str | None = None
