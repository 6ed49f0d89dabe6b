"""What the command modules share: options whose help shows the config's default, choices
generated from the tuples and registries that own them, configs built from the options the
user gave (None = not given, the config's default applies), and the root options' state.

Detector-specific flags are declared by the detector classes (``cli_flags``, see
:class:`dsdtool.detectors.flags.CliFlag`); :func:`with_detector_flags` turns the registry's
flags into command parameters when the command line is built, so a detector registered later
still gets its flags.
"""

from __future__ import annotations

import dataclasses
import enum
import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer

from dsdtool.compute import distributed
from dsdtool.compute.devices import AMP_CHOICES, check_device
from dsdtool.core.config import parse_value
from dsdtool.detectors import flags, registry

# Set by the root callback (dsdtool.cli.root) on every invocation: the CLI's per-process state.
ROOT = {"quiet": False, "debug": False}

DEVICE_HELP = "cpu, cuda or cuda:K (under torchrun: cuda, which gives each rank its cuda:LOCAL_RANK; cuda:K is refused)."
AMP_HELP = ("Mixed precision (autocast): off, bf16 (CPU or CUDA) or fp16 (CUDA; training adds a GradScaler); "
            "what is stored keeps its dtype (float16 cache, float32 checkpoints, float64 scores).")
CUDNN_HELP = "CUDA: let cuDNN time its convolution kernels and keep the fastest (fixed input sizes)."
SEED_HELP = "Random seed."
BATCH_HELP = "Samples per batch."
TRAIN_BATCH_HELP = "Samples per batch; under torchrun the GLOBAL batch, split evenly among the processes."
WORKERS_HELP = "Decoding worker processes."
OPTION_HELP = "Loader option KEY=VALUE (repeatable), e.g. -o gt=velodyne."
VAL_CACHE_HELP = "ID validation cache: scored after fitting; its 95 %-TPR thresholds go to thresholds.json."
TPR_HELP = "ID true-positive rate of the operating point (thresholds)."
RESTART_HELP = "Ignore a finished fit or a resume checkpoint in --out and fit again."
THRESHOLD_FROM_HELP = "ID validation scores.csv or thresholds.json: flag OOD at its 95 %-TPR threshold."
MDE_HELP = ("Depth network: a Monodepth2 folder (encoder.pth + depth.pth) or train-mde output, a transformers "
            "save_pretrained folder (Depth Anything, DPT, ZoeDepth, ...), a released Depth Anything V2 .pth, "
            "or py:MODULE:FACTORY (docs/mde_and_cache.md).")
MDE_FORMAT_HELP = "Force the network family: monodepth2, transformers, depth-anything-v2 or py (default: from what --mde holds)."
TAPS_HELP = ("X1..X4 from four dotted submodule names, shallow to deep (NAME1,NAME2,NAME3,NAME4; "
             "required for py:, replaces a transformers model's neck inputs).")
MDE_SIZE_HELP = "Input size HxW of a transformers/Depth Anything/py: network (multiples of its patch size, e.g. 182x616)."
MDE_OUTPUT_HELP = "What the network predicts: disparity, depth (metres) or inverse-depth (relative); required for py:."
MDE_NORMALIZE_HELP = "Input normalisation: imagenet, none or MEAN,STD (default: the family's or the folder's preprocessor)."
THRESHOLD_SPLIT_HELP = "DATASET:SPLIT of the validation rows when the file holds several."

# The panels of --help. Every command files a shared option (--device, --out, ...) in the same
# panel, by its flag (PANELS); a command's own options stay in the first panel, "Options".
DATA, MODEL, COMPUTE, OUTPUT, DETECTOR = "Data", "Model", "Compute", "Output", "Detector options"
PANELS = {
    **dict.fromkeys(("--dataset", "--root", "--split", "--val-split", "--option", "--cache", "--val-cache",
                     "--scores", "--id", "--ood", "--gt", "--gt-root", "--limit", "--max-samples"), DATA),
    **dict.fromkeys(("--mde", "--mde-format", "--taps", "--mde-size", "--mde-output", "--mde-normalize", "--model",
                     "--opt", "--init-from", "--weights"), MODEL),
    **dict.fromkeys(("--device", "--batch-size", "--workers", "--threads", "--amp", "--cudnn-benchmark", "--seed",
                     "--shard", "--split-layers"), COMPUTE),
    **dict.fromkeys(("--out", "--quiet", "--restart", "--overwrite", "--maps", "--maps-png", "--maps-vmax"), OUTPUT),
}


def option(*decls: str, help: str, panel: str | None = None, **kwargs) -> typer.models.OptionInfo:
    """A ``typer.Option`` in its --help panel: ``panel``, or the shared one of its flag (PANELS)."""
    return typer.Option(*decls, help=help, rich_help_panel=panel or PANELS.get(decls[0]), **kwargs)


Quiet = Annotated[bool, option("--quiet", "-q", help="No progress bars.")]
DatasetOption = Annotated[list[str] | None, option("--option", "-o", help=OPTION_HELP)]
Opt = Annotated[list[str] | None, option("--opt", help="Any config field as KEY=VALUE (repeatable), e.g. --opt ngf=32.")]


def quiet(local: bool) -> bool:
    """The command's ``--quiet`` or the root's."""
    return bool(local or ROOT["quiet"])


def default_of(cls: type, field: str):
    """The default of dataclass field ``field`` of ``cls`` (``dataclasses.MISSING`` if required)."""
    f = {f.name: f for f in dataclasses.fields(cls)}[field]  # KeyError: a command names a wrong field
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def show(value) -> str | None:
    """A default as the command line writes it; None where there is nothing to show."""
    if value is dataclasses.MISSING or value is None or value == ():
        return None
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, enum.Enum):
        return str(value.value)
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def with_default(help: str, value) -> str:
    text = show(value)
    return help if text is None else f"{help.rstrip('.')} (default: {text})."


def opt(cls: type, field: str, *decls: str, help: str, panel: str | None = None, **kwargs) -> typer.models.OptionInfo:
    """An :func:`option` for config field ``cls.field``; its help ends with the field's default.

    Use it with a ``None`` default (``Annotated[int | None, opt(...)] = None``): an option left
    out stays None and :func:`build` leaves the config's default in place.
    """
    return option(*decls, help=with_default(help, default_of(cls, field)), panel=panel, **kwargs)


def choice(name: str, values) -> type[enum.Enum]:
    """A str Enum of ``values`` (the tuple or registry that owns them) for Typer's choices."""
    return enum.Enum(name, {str(v): str(v) for v in values}, type=str)


Amp = choice("Amp", AMP_CHOICES)  # --amp of every command that computes


@dataclasses.dataclass(frozen=True)
class Given:
    """A value the user gave that may itself be None (``--crop none``): kept by :func:`given`."""

    value: object


def given(**values) -> dict:
    """The options the user gave (not None), Enum members as their values, :class:`Given` unwrapped."""
    out = {}
    for k, v in values.items():
        if v is not None:
            out[k] = v.value if isinstance(v, Given | enum.Enum) else v
    return out


def alias_args(params: dict) -> dict:
    """An alias command's parameters (its ``locals()``) as keyword arguments of the command it
    calls: the detector flags of its ``**flags`` beside the others."""
    args = dict(params)
    args.update(args.pop("flags", {}))
    return args


def build(cls: type, **values):
    """``cls(**values)`` without the options left out: their defaults are the config's.

    A ``device`` is checked first, for every command alike: ``--device cuda`` on a machine
    without CUDA is a usage error (exit 2, naming the fix) before any slow step.
    """
    values = given(**values)
    if "device" in values:
        check_device(values["device"])
    return cls(**values)


def split_items(values) -> list[str]:
    """Items of a comma-separated option, or of a repeatable one whose values may be comma lists."""
    if isinstance(values, str):
        values = [values]
    return [x.strip() for item in values or () for x in str(item).split(",") if x.strip()]


def items_or_none(values) -> tuple[str, ...] | None:
    """:func:`split_items` as a tuple, None when the option was left out."""
    return None if values is None else tuple(split_items(values))


def paths_or_none(values) -> tuple[Path, ...] | None:
    return None if values is None else tuple(Path(p) for p in split_items(values))


def echo_main(text: str) -> None:
    """``typer.echo(text)`` on rank 0 only: under torchrun one line for the job, not one per rank."""
    if distributed.context().is_main:
        typer.echo(text)


def echo_score(summary: dict) -> None:
    """The lines `score NAME` (and its alias `baselines score NAME`) print for a run_score summary (rank 0 only)."""
    if not distributed.context().is_main:
        return
    variants = ", ".join(f"{v} {m:.4g}" for v, m in summary["variants"].items())
    typer.echo(f"scored {summary['n']} samples with {summary['detector']} in {summary['seconds']:.2f} s "
               f"({summary['images_per_s']} images/s); mean score: {variants}; appended to {summary['out']}")
    for v, f in summary.get("flagged_percent", {}).items():
        typer.echo(f"  {v}: {f:.1f} % flagged OOD at the validation threshold")


# --- detector flags from the registry -------------------------------------------------------


class GeneratedParams:
    """A command callback whose parameters are completed when the command line is built.

    ``make()`` returns ``inspect.Parameter`` objects: one named like a parameter of ``fn``
    replaces it (e.g. the NAME argument with registry choices), the others take the place of
    ``fn``'s ``**kwargs``. Typer reads ``inspect.signature`` each time it builds the command.
    A parameter of ``fn`` named with a leading underscore is no option: an alias that calls
    the command sets it (``_among``).
    """

    __annotations__ = {}  # noqa: RUF012 - typer reads the annotations from __signature__

    def __init__(self, fn: Callable, make: Callable[[], list[inspect.Parameter]]):
        self._fn, self._make = fn, make
        self.__name__, self.__qualname__ = fn.__name__, fn.__qualname__
        self.__doc__, self.__module__ = fn.__doc__, fn.__module__

    @property
    def __signature__(self) -> inspect.Signature:
        sig = inspect.signature(self._fn, eval_str=True)
        made = {p.name: p for p in self._make()}
        params = [made.pop(p.name, p) for p in sig.parameters.values()
                  if p.kind is not p.VAR_KEYWORD and not p.name.startswith("_")]
        return sig.replace(parameters=params + list(made.values()))

    def __call__(self, *args, **kwargs):
        return self._fn(*args, **kwargs)


def flag_params(names: Callable[[], tuple[str, ...]], when: str) -> list[inspect.Parameter]:
    """One keyword parameter per detector flag (``when`` = fit or score) of the detectors ``names()``,
    in the "Detector options" panel (``--batch-size`` in its shared one)."""
    out = []
    for flag, entries in flags.registry_flags(names(), when).items():
        kind = entries[0][1].type
        out.append(inspect.Parameter(
            entries[0][1].param, inspect.Parameter.KEYWORD_ONLY, default=None,
            annotation=Annotated[kind | None, option(flag, help=flags.flag_help(entries),
                                                     panel=PANELS.get(flag, DETECTOR))]))
    return out


def with_detector_flags(names: Callable[[], tuple[str, ...]], when: str, *,
                        choose: dict[str, Callable[[], typer.models.ParameterInfo]] | None = None
                        ) -> Callable[[Callable], GeneratedParams]:
    """Decorator: the command gets the ``when`` flags of the detectors ``names()`` as ``**flags``;
    each parameter of ``choose`` (an Argument or an Option made by its function) takes one of
    those names, optional where the command's own parameter defaults to None."""

    def decorate(fn: Callable) -> GeneratedParams:
        own = inspect.signature(fn).parameters

        def make() -> list[inspect.Parameter]:
            params = flag_params(names, when)
            kind = choice("DetectorName", names())
            for param, info in (choose or {}).items():
                optional = own[param].default is None
                params.append(inspect.Parameter(
                    param, inspect.Parameter.POSITIONAL_OR_KEYWORD,
                    default=None if optional else inspect.Parameter.empty,
                    annotation=Annotated[kind | None if optional else kind, info()]))
            return params

        return GeneratedParams(fn, make)

    return decorate


def baseline_names() -> tuple[str, ...]:
    return registry.baseline_names()


def detector_names() -> tuple[str, ...]:
    return tuple(registry.DETECTORS)


def field_value(cls: type, field: str, text: str | None, flag: str):
    """Command-line ``text`` typed as config field ``cls.field`` (the one parse_value rule: none,
    on/off, numbers, tuples), as :class:`Given` (``none`` is a value); None (not given) stays None."""
    if text is None:
        return None
    f = next(f for f in dataclasses.fields(cls) if f.name == field)
    return Given(parse_value(text, default_of(cls, field), flag, str(f.type)))
