"""The command line walked: every command that has an option, and an argv that reaches its config
(for the tests that try one flag on every command: --device, --amp)."""

from __future__ import annotations

import enum
from pathlib import Path

import typer
import typer.core

from dsdtool.cli import app

ROOT = typer.main.get_command(app)


def commands_with(option: str) -> list[tuple[tuple[str, ...], object]]:
    """(command path, command) of every command of the CLI that has ``option``."""
    out = []

    def walk(cmd, path: tuple[str, ...]):
        if hasattr(cmd, "commands"):
            for name, sub in sorted(cmd.commands.items()):
                walk(sub, (*path, name))
        elif any(option in getattr(p, "opts", ()) for p in cmd.params):
            out.append((path, cmd))

    walk(ROOT, ())
    return out


DEVICE_COMMANDS = commands_with("--device")
# values for required parameters: enough to reach the config (the device is checked first)
REQUIRED = {"--dataset": "folder", "--scores": "{tmp}/scores.csv", "--id": "d:id", "--ood": "d:ood"}
# optional ones some commands need before they build their config
ALSO = {"--root": "{tmp}", "--mde": "{tmp}/x"}


def argv_for(path: tuple[str, ...], cmd, tmp: Path, device: str) -> list[str]:
    argv = list(path)
    for p in cmd.params:
        if not p.required:
            if p.opts and p.opts[0] in ALSO:
                argv += [p.opts[0], ALSO[p.opts[0]].format(tmp=tmp)]
            continue
        kind = getattr(getattr(p, "type_descriptor", None), "annotation", None)
        if isinstance(kind, type) and issubclass(kind, enum.Enum):
            value = str(next(iter(kind)).value)
        else:
            value = REQUIRED.get(p.opts[0], "{tmp}/x").format(tmp=tmp)
        argv += [value] if isinstance(p, typer.core.TyperArgument) else [p.opts[0], value]
    return [*argv, "--device", device]
