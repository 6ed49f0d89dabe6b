"""The synthetic world and its writers in real dataset formats.

Rendering: :func:`render_frame` (one view with exact z-depth and extras),
:func:`render_conditions` (one camera under several paired conditions), :func:`render_stereo`
(a rectified pair with exact disparity), on a :class:`DrivingWorld` or a :class:`DroneWorld`.
Writing: :func:`write_synthetic` (KITTI raw, KITTI 2015, Cityscapes, DDAD, Mid-Air). See
docs/synthetic.md.
"""

from dsdtool.data.synth.build import FORMATS, synthesize, write_synthetic
from dsdtool.data.synth.frame import (
    FrameTruth,
    render_conditions,
    render_frame,
    render_stereo,
    right_pose,
)
from dsdtool.data.synth.shifts import Condition, parse_condition, parse_conditions
from dsdtool.data.synth.world_driving import (
    CITYSCAPES_RIG,
    DDAD_RIG,
    DOMAIN_RIG,
    KITTI_RIG,
    RIGS,
    CameraRig,
    DrivingWorld,
)
from dsdtool.data.synth.world_drone import DroneWorld, Flight

__all__ = [
    "FORMATS", "synthesize", "write_synthetic", "FrameTruth", "render_conditions", "render_frame", "render_stereo",
    "right_pose", "Condition", "parse_condition", "parse_conditions", "DroneWorld", "Flight", "CITYSCAPES_RIG",
    "DDAD_RIG", "DOMAIN_RIG", "KITTI_RIG", "RIGS", "CameraRig", "DrivingWorld",
]
