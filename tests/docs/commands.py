"""The commands of a doc block that cannot run here (``doc-test: check (REASON)``), checked
against the project instead of run, so that such a block rots no more than a run one:

- ``dsdtool ...`` (also as ``python -m dsdtool`` and under ``torchrun ... -m dsdtool``): the
  subcommand exists, every option is one of its options, every value converts to the option's
  type (a choice, an int, ...; paths are not looked up), no required option is missing, and a
  detector's own flag is given to that detector only (as the command checks when it runs);
- ``torchrun``'s own options parse with torch's launcher parser;
- ``python -m dsdtool.benchmark.reproduction``: its options parse with the command's parser;
- ``make TARGET``: the Makefile has the target;
- ``pip install``: an extra (``.[hf]``, ``dsdtool[deploy]``) is one of pyproject.toml's, and a
  pinned version (``torch==2.13.0``) is the one constraints.txt pins;
- any other command must be a known tool outside the project (:data:`EXTERNAL`): an unknown one
  fails, so that a new kind of command gets a check (or its block runs).

:func:`check_block` returns the problems found, one line each (empty: the block is sound).
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
# tools outside the project a block may show (nothing of theirs to check against the project)
EXTERNAL = frozenset({"curl", "unzip", "md5sum", "echo", "source", "scontrol", "head", "export", "cd", "mkdir"})
WRAPPERS = frozenset({"srun"})  # run the command that follows
_ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")
_SEPARATOR_CHARS = set("&|;()`$")  # &&, ||, |, ;, &, $( and ) of a substitution, backquotes


def commands(code: str) -> list[list[str]]:
    """The simple commands of a shell block: continuations joined, comments dropped, split at
    ``&&``, ``|``, ``;`` and command substitutions; leading ``VAR=value`` words removed."""
    out = []
    for line in code.replace("\\\n", " ").splitlines():
        lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
        lexer.whitespace_split = True
        current: list[str] = []
        for tok in lexer:
            if set(tok) <= _SEPARATOR_CHARS:
                out.append(current)
                current = []
            elif not current and _ASSIGNMENT.match(tok):
                continue
            else:
                current.append(tok)
        out.append(current)
    return [c for c in out if c]


def check_block(code: str) -> list[str]:
    problems = []
    for argv in commands(code):
        problems += [f"`{shlex.join(argv)}`: {p}" for p in check_command(argv)]
    return problems


def check_command(argv: list[str]) -> list[str]:
    while argv and argv[0] in WRAPPERS:  # the wrapper and its options
        argv = argv[1:]
        while argv and argv[0].startswith("-"):
            argv = argv[1:]
    if not argv:
        return []
    tool, args = Path(argv[0]).name, argv[1:]
    if tool == "dsdtool":
        return check_dsdtool(args)
    if tool == "torchrun":
        return check_torchrun(args)
    if tool == "pip" or (tool in ("python", "python3") and args[:2] == ["-m", "pip"]):
        return check_pip(args if tool == "pip" else args[2:])
    if tool in ("python", "python3") and args[:1] == ["-m"] and len(args) > 1:
        return check_module(args[1], args[2:])
    if tool == "make":
        return check_make(args)
    if tool in EXTERNAL:
        return []
    return [f"no check for {tool!r} (tests/docs/commands.py): add one, or let the block run"]


def check_module(module: str, args: list[str]) -> list[str]:
    if module == "dsdtool":
        return check_dsdtool(args)
    if module == "dsdtool.benchmark.reproduction":
        from dsdtool.benchmark.reproduction import parser

        return _argparse(parser(), args)
    if module == "venv":
        return []
    return [f"no check for python -m {module} (tests/docs/commands.py): add one, or let the block run"]


def _argparse(p, args: list[str]) -> list[str]:
    import contextlib
    import io

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            p.parse_args(args)
    except SystemExit:
        return [err.getvalue().strip().splitlines()[-1] if err.getvalue().strip() else "does not parse"]
    return []


def check_torchrun(args: list[str]) -> list[str]:
    from torch.distributed.run import get_args_parser

    problems = _argparse(get_args_parser(), args)
    if "-m" not in args and "--module" not in args:
        return problems + ["a torchrun without -m MODULE (the docs launch dsdtool as a module)"]
    i = args.index("-m") if "-m" in args else args.index("--module")
    return problems + check_module(args[i + 1], args[i + 2:])


def check_make(args: list[str]) -> list[str]:
    text = (REPO / "Makefile").read_text(encoding="utf-8")
    targets = set(re.findall(r"^([A-Za-z0-9_.-]+)\s*:(?!=)", text, flags=re.M))
    return [f"make: no target {t!r} in the Makefile" for t in args if not t.startswith("-") and "=" not in t
            and t not in targets]


def check_pip(args: list[str]) -> list[str]:
    if args[:1] != ["install"]:
        return [f"pip {' '.join(args[:1])}: only pip install is checked"]
    toml = (REPO / "pyproject.toml").read_text(encoding="utf-8")  # read by hand: tomllib is 3.11+
    project = re.search(r'^name\s*=\s*"([^"]+)"', toml, re.M).group(1)
    section = toml.split("[project.optional-dependencies]", 1)[1].split("\n[", 1)[0]
    extras = set(re.findall(r"^([A-Za-z0-9_-]+)\s*=", section, re.M))
    pins = dict(re.findall(r"^([A-Za-z0-9_.-]+)==(\S+)", (REPO / "constraints.txt").read_text(encoding="utf-8"), re.M))
    problems, words = [], iter(args[1:])
    for w in words:
        if w in ("--index-url", "--extra-index-url", "-c", "-r", "--constraint"):
            next(words, None)
            continue
        if w.startswith("-"):
            continue
        m = re.fullmatch(r"([A-Za-z0-9_.-]+)(?:\[([^\]]*)\])?(?:==(\S+))?", w)
        if not m:
            problems.append(f"pip install {w!r}: not a requirement this check reads")
            continue
        name, wanted, version = m.groups()
        if name in (".", project):
            problems += [f"no extra {e!r} in pyproject.toml (it has {sorted(extras)})"
                         for e in (wanted or "").split(",") if e and e not in extras]
        elif version is not None and pins.get(name) != version:
            problems.append(f"{name}=={version}: constraints.txt pins {name}=={pins.get(name)}")
    return problems


def check_dsdtool(args: list[str]) -> list[str]:
    """The argv of ``dsdtool`` parsed against the CLI as typer would, without running anything."""
    import typer
    from typer._click.core import Context
    from typer._click.exceptions import UsageError

    from dsdtool.cli import app

    cmd, name, parent, args = typer.main.get_command(app), "dsdtool", None, list(args)
    while True:
        ctx = Context(cmd, info_name=name, parent=parent)
        try:
            opts, rest, _ = cmd.make_parser(ctx).parse_args(args=list(args))
        except UsageError as e:
            return [f"{ctx.command_path}: {e.format_message()}"]
        if opts.get("help"):  # --help: what follows is not parsed
            return []
        if not hasattr(cmd, "commands"):
            break
        if not rest:
            return [f"{ctx.command_path}: no subcommand"]
        sub = cmd.get_command(ctx, rest[0])
        if sub is None:
            return [f"{ctx.command_path}: no command {rest[0]!r} (it has {sorted(cmd.list_commands(ctx))})"]
        cmd, name, parent, args = sub, rest[0], ctx, rest[1:]
    problems = [f"{ctx.command_path}: unexpected arguments {rest}"] if rest else []
    by_name = {p.name: p for p in cmd.params}
    for key, value in opts.items():
        p = by_name[key]
        if p.type_descriptor.annotation is Path:  # a path is not looked up: the block's files are not here
            continue
        try:
            p.get_runtime_param().coerce(value, param=p, ctx=ctx)
        except UsageError as e:
            problems.append(f"{ctx.command_path} {p.opts[0] if p.opts else p.name}: {e.format_message()}")
    problems += [f"{ctx.command_path}: missing {p.opts[0] if p.opts else p.name}" for p in cmd.params
                 if p.required and p.name not in opts]
    return problems + _detector_flags(ctx.command_path.split()[1:], opts)


def _detector_flags(path: list[str], opts: dict) -> list[str]:
    """A detector's own flag given to another detector (``fit vae --decay-epochs 2``) is refused
    when the command runs: refused here too, with the command's own message."""
    from dsdtool.core.errors import ConfigError
    from dsdtool.detectors.flags import detector_options, registry_flags
    from dsdtool.detectors.registry import DETECTORS

    when = path[-1] if path and path[-1] in ("fit", "score") else "fit" if path == ["train-i2i"] else None
    name = opts.get("name") or ("i2i" if path == ["train-i2i"] else None)
    if when is None or name is None:
        return []
    among = tuple(DETECTORS)
    params = {f.param for entries in registry_flags(among, when).values() for _, f in entries}
    try:
        detector_options(str(name), {k: v for k, v in opts.items() if k in params}, when, among)
    except ConfigError as e:
        return [f"dsdtool {' '.join(path)} {name}: {e}"]
    return []
