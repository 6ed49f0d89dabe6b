"""One frame through the depth network and one fitted detector: the PyTorch path of
``dsdtool monitor``.

A frame is prepared exactly as ``dsdtool extract`` prepares a dataset image (PIL LANCZOS to the
network's input size, RGB in [0, 1]), its taps are rounded to the cache's float16 and its
prediction kept in float32, and the detector scores it through its own ``score`` on a cache of
one row (:class:`FrameCache`): a frame scores what it would score in a feature cache, by the
same code. Per-pixel maps are caught in memory (:class:`MapCatch`) for the overlay.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dsdtool.cache.spec import FEATURE_NAMES
from dsdtool.core.errors import CacheError


class FrameCache:
    """Frames held in memory with the read interface of :class:`dsdtool.cache.FeatureCache`.

    ``row`` is the number the frame has in the stream: detectors that draw random numbers seed
    them by row, as in a cache of the whole stream. ``loaded_mde`` is the network already in
    memory, which detectors that rerun it (post) use instead of loading it again.
    """

    def __init__(self, arrays: dict[str, np.ndarray], attrs: dict, keys: list[str], *, row: int = 0,
                 name: str = "stream", loaded_mde=None):
        self._a = arrays
        self.attrs = attrs
        self.keys = list(keys)
        self.n = len(self.keys)
        self.row0 = int(row)
        self.path = Path(name)
        self.height, self.width = int(attrs["height"]), int(attrs["width"])
        self.layers = tuple(k for k in FEATURE_NAMES if k in arrays)
        self.has_gt = "gt_depth" in arrays
        self.dtype, self.compression = "float16", "none"
        self.loaded_mde = loaded_mde

    def __len__(self) -> int:
        return self.n

    def __contains__(self, name: str) -> bool:
        return name in self._a

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._a)

    def _array(self, name: str) -> np.ndarray:
        if name not in self._a:
            raise CacheError(f"{self.path}: the monitored network gives no {name!r} (it gives {', '.join(self._a)})")
        return self._a[name]

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self._array(name).shape[1:])

    def read(self, name: str, rows) -> np.ndarray:
        a = self._array(name)
        out = a.astype(np.float32) if a.dtype.kind == "f" and a.dtype.itemsize <= 4 else a
        if isinstance(rows, int | np.integer):
            return out[int(rows) - self.row0]
        if isinstance(rows, slice):
            start = (rows.start or self.row0) - self.row0
            stop = (self.row0 + self.n if rows.stop is None else rows.stop) - self.row0
            return out[start:stop]
        return out[np.asarray(rows, dtype=np.int64).reshape(-1) - self.row0]

    def iter_batches(self, names, batch_size: int = 32, *, rows=None):
        single = isinstance(names, str)
        wanted = [names] if single else list(names)
        order = np.arange(self.row0, self.row0 + self.n) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
        for s in range(0, order.size, max(int(batch_size), 1)):
            idx = order[s:s + batch_size]
            data = {k: self.read(k, idx) for k in wanted}
            yield idx, (data[wanted[0]] if single else data)

    def rows(self, start: int, stop: int):
        raise CacheError(f"{self.path}: a monitored stream is scored in one process")

    def close(self) -> None:
        pass


class MapCatch:
    """A stand-in for :class:`dsdtool.scoring.maps.MapWriter` that keeps the last map in memory."""

    def __init__(self):
        self.map: np.ndarray | None = None
        self.name = ""

    def child(self, name: str) -> MapCatch:
        self.name = name
        return self

    def write(self, rows, maps: np.ndarray, pred: np.ndarray | None = None) -> None:
        self.map = np.asarray(maps[-1], dtype=np.float32)

    def close(self) -> None:
        pass


def stream_attrs(mde, load_record_json: str) -> dict:
    """The cache attributes a detector reads of a cache of ``mde``'s frames."""
    desc = mde.describe()
    return {"dataset": "stream", "split": "monitor", "model": str(mde.source), "model_sha256": mde.sha256,
            "height": mde.height, "width": mde.width, "mde_family": mde.family,
            "mde_output_kind": mde.output_kind, "mde_load": load_record_json,
            "mde_tap_sources": ",".join(desc.get("tap_sources", [])), "complete": True}


@dataclass
class FrameResult:
    """What one frame gave: every variant's score, the prediction, the map, the times."""

    scores: dict[str, float]
    prediction: np.ndarray            # (H, W) the network's output (the cache's disp)
    map: np.ndarray | None = None     # (H, W) the detector's per-pixel map, if it has one
    mde_ms: float = 0.0
    detector_ms: float = 0.0
    extra: dict = field(default_factory=dict)


class FrameScorer:
    """``scorer(image, row) -> FrameResult`` for RGB uint8 frames of any size."""

    def __init__(self, mde, det, *, device: str = "cpu", load_record_json: str = "", seed: int = 0,
                 want_map: bool = False):
        self.mde, self.det, self.device, self.seed = mde, det, device, int(seed)
        self.attrs = stream_attrs(mde, load_record_json)
        self.layers = tuple(n for n in det.inputs() if n != "disp")
        self.want_map = want_map and det.has_maps

    def features(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """The frame's taps (float16, as cached) and prediction (float32) with a batch axis of 1."""
        import torch

        from dsdtool.cache.extract import _outputs_to_numpy
        from dsdtool.compute.devices import to_device
        from dsdtool.models.monodepth2 import image_to_input

        x = torch.from_numpy(image_to_input(image, self.mde.height, self.mde.width)[None])
        with torch.no_grad():
            feats = self.mde.features(to_device(x, self.mde.device))
        return _outputs_to_numpy(feats, self.layers, "float16", self.mde.pred_key)

    def __call__(self, image: np.ndarray, row: int = 0, key: str = "") -> FrameResult:
        t0 = time.perf_counter()
        arrays = self.features(image)
        t1 = time.perf_counter()
        cache = FrameCache(arrays, self.attrs, [key or f"frame {row}"], row=row, loaded_mde=self.mde)
        catch = MapCatch() if self.want_map else None
        out = self.det.score(cache, device=self.device, batch_size=1, quiet=True, maps=catch, seed=self.seed)
        t2 = time.perf_counter()
        return FrameResult(scores={v: float(s[0]) for v, s in out.items()}, prediction=arrays["disp"][0, 0],
                           map=None if catch is None else catch.map, mde_ms=1e3 * (t1 - t0), detector_ms=1e3 * (t2 - t1))
