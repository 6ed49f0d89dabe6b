"""dsdtool: distribution-shift detection for monocular depth estimation."""

__version__ = "0.1.0"
