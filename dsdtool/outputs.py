"""Output folders: the one check every command's ``--out`` folder goes through."""

from __future__ import annotations

from pathlib import Path

from dsdtool.errors import ConfigError


def ensure_out_dir(path, flag: str = "--out", *, create: bool = True) -> Path:
    """Create output folder ``path`` (with parents); ConfigError naming ``flag`` if a file is in the way.

    ``create=False`` only checks (for commands that create the folder once they have work for it).
    """
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir() and p == path:
                raise ConfigError(f"{flag} {path}: exists and is not a folder; give a folder path")
            if not p.is_dir():
                raise ConfigError(f"{flag} {path}: {p} is a file, so it cannot hold folders; give another folder path")
            break
    if create:
        path.mkdir(parents=True, exist_ok=True)
    return path
