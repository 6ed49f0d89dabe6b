"""Networks: the Monodepth2 depth network (ResNet encoder + decoder) and the detectors' models.

``load_mde(path, device)`` is the public entry point for depth weights (SPEC Python API).

The names below are read from :mod:`dsdtool.models.monodepth2` on first use (PEP 562), so
importing a torch-free submodule such as :mod:`dsdtool.models.train_mde` (for its config)
does not import torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dsdtool.models.monodepth2 import (
        FEATURE_NAMES,
        MDE,
        DepthDecoder,
        Monodepth2,
        ResnetEncoder,
        disp_to_depth,
        load_mde,
        save_monodepth2,
    )

__all__ = [
    "FEATURE_NAMES",
    "MDE",
    "DepthDecoder",
    "Monodepth2",
    "ResnetEncoder",
    "disp_to_depth",
    "load_mde",
    "save_monodepth2",
]


def __getattr__(name: str):
    if name in __all__:
        from dsdtool.models import monodepth2

        return getattr(monodepth2, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
