"""Networks: the Monodepth2 depth network (ResNet encoder + decoder) and the detectors' models.

``load_mde(path, device)`` is the public entry point for depth weights (SPEC Python API).
"""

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
