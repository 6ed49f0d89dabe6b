"""The dsdtool command line (Typer): the root app joining the command modules of
``dsdtool.commands``, its ``--quiet``/``--debug``/``--version`` options and the error handler.

A DsdError becomes one line on stderr and its exit code (2: bad usage or input); any other
error exits 1 with a one-line message (the traceback only under ``--debug``). No logic lives here.
"""

from __future__ import annotations

import functools
import logging
import sys
import traceback
from typing import Annotated

import typer
from typer.core import TyperGroup

from dsdtool import __version__
from dsdtool.commands import (
    baselines,
    datasets,
    demo,
    doctor,
    evaluate,
    export,
    fit,
    mde,
    monitor,
    report,
    score,
    stereo,
    uav,
)
from dsdtool.commands.common import ROOT
from dsdtool.core.errors import DsdError


def handled(fn):
    """Turn library errors into the CLI's exit codes and one-line messages."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except typer.BadParameter as exc:  # a value outside an option's choices or type: one line too
            typer.echo(f"error: {exc.format_message()}", err=True)
            raise typer.Exit(exc.exit_code) from None
        except (typer.Exit, typer.Abort, typer.TyperException):  # other usage errors, --help: click's own
            raise
        except DsdError as exc:
            if ROOT["debug"]:
                traceback.print_exc()
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(exc.exit_code) from None
        except KeyboardInterrupt as exc:  # Ctrl-C, or a command's own stop signal (128 + its number)
            typer.echo("interrupted: rerun the same command to resume", err=True)
            raise typer.Exit(128 + int(getattr(exc, "signum", 2))) from None
        except Exception as exc:  # noqa: BLE001 - the last line of defence, by design
            if ROOT["debug"]:
                traceback.print_exc()
            else:
                typer.echo(
                    f"internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)",
                    err=True,
                )
            raise typer.Exit(1) from None

    return wrapper


class HandledGroup(TyperGroup):
    """The root group: every command below it runs inside :func:`handled`."""

    def invoke(self, ctx):
        return handled(super().invoke)(ctx)


app = typer.Typer(
    cls=HandledGroup,
    help="Distribution-shift detection for monocular depth estimation.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
app.add_typer(datasets.app, name="datasets")
app.add_typer(mde.app)
app.add_typer(fit.app)  # fit and score first: the detector commands; then their aliases
app.add_typer(score.app)
app.add_typer(fit.aliases)
app.add_typer(baselines.app, name="baselines")
app.add_typer(evaluate.app, name="eval")
app.add_typer(stereo.app)
app.add_typer(uav.app, name="uav")
app.add_typer(report.app, name="report")
app.add_typer(demo.app)
app.add_typer(doctor.app)
app.add_typer(export.app)
app.add_typer(monitor.app)


@app.callback(invoke_without_command=True)
def root(
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars.")] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks on errors.")] = False,
    version: Annotated[bool, typer.Option("--version", help="Print the version and exit.")] = False,
):
    """Distribution-shift detection for monocular depth estimation."""
    ROOT.update(quiet=quiet, debug=debug)
    logging.basicConfig(
        level=logging.DEBUG if debug else logging.WARNING if quiet else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if version:
        typer.echo(f"dsdtool {__version__}")
        raise typer.Exit(0)


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
