"""Per-frame ground-truth depth for the safety figures (``dsdtool monitor --gt``).

``--gt`` is either a feature cache with ``gt_depth`` (an ``.h5`` from ``dsdtool extract`` of the
same frames: row k is frame k), or a folder of depth maps named as the frames (``<stem>.npy`` in
metres, or ``<stem>.png`` 16-bit with metres x 256, KITTI's convention; 0 = no measurement).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dsdtool.core.errors import ConfigError


class GroundTruth:
    """``gt(frame_index, frame_name) -> (h, w) float32 metres or None``."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.cache = None
        if self.path.suffix.lower() in (".h5", ".hdf5"):
            from dsdtool.cache.reader import FeatureCache

            self.cache = FeatureCache.open(self.path)
            if not self.cache.has_gt:
                raise ConfigError(f"--gt {self.path}: the cache holds no gt_depth; extract it from a dataset with ground truth")
        elif not self.path.is_dir():
            raise ConfigError(f"--gt {self.path}: neither a cache .h5 with gt_depth nor a folder of depth maps "
                              "(<frame stem>.npy in metres or .png x256)")

    def __call__(self, index: int, name: str) -> np.ndarray | None:
        if self.cache is not None:
            if index >= self.cache.n:
                return None
            return self.cache.read("gt_depth", index)[0]
        stem = Path(name.split("#")[0]).stem if "#" not in name else f"{int(name.rsplit('#', 1)[1]):06d}"
        npy, png = self.path / f"{stem}.npy", self.path / f"{stem}.png"
        if npy.is_file():
            d = np.load(npy)
            return np.asarray(d, dtype=np.float32).squeeze()
        if png.is_file():
            import cv2

            raw = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
            if raw is None or raw.dtype != np.uint16:
                raise ConfigError(f"{png}: not a 16-bit depth PNG (metres x 256); write the depth as uint16 PNG or .npy")
            return raw.astype(np.float32) / 256.0
        return None
