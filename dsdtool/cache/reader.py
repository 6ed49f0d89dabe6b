"""The HDF5 feature cache: its schema, its reader and its crash-safe, resumable writer.

This is the only module of dsdtool that imports ``h5py``. One file per (dataset, split), at
``<out>/<dataset>/<split>.h5`` (:func:`dsdtool.cache.shards.cache_path`).

Schema (``SCHEMA`` = 1)
-----------------------
Root attributes:
    ``schema`` (int), ``dsdtool_version``, ``dataset``, ``split``, ``model`` (where the weights
    came from), ``model_sha256`` (of the checkpoint files), ``dataset_options`` (JSON of the
    loader options, e.g. which ground truth), ``height``, ``width`` (model input
    resolution), ``layers`` (comma-separated, e.g. ``"X0,X1,X2,X3,X4"``), ``dtype`` (of the
    layers: ``float16`` or ``float32``), ``n``, ``complete`` (bool), ``has_gt`` (bool),
    ``row_start``/``row_stop``/``n_total`` (the rows of the whole split this file holds; a
    shard holds a slice, a full cache ``0, n, n``), ``shard`` (``"K/N"`` or ``""``),
    ``fingerprint`` (sha256 of everything that makes two caches interchangeable),
    ``compression`` (``none``, ``lzf`` or ``gzip:LEVEL``: the HDF5 filter of the per-sample
    datasets; not part of the identity, the values are the same), the network that made it
    (``mde_family``, ``mde_output_kind`` (what ``disp`` holds), ``mde_tap_sources``,
    ``mde_normalize``, ``mde_load`` (JSON of the load_mde options that load it again),
    ``mde_describe``; absent in caches of earlier versions: Monodepth2) and free-text
    provenance (``image_resize``, ``gt_resize``, ``gt_source``).
Datasets (row i = sample ``keys[i]``; every per-sample dataset is chunked one sample a chunk):
    ``keys``      [n] variable-length UTF-8, the sample keys as the split file names them
    ``X0``..``X4``, ``stem``   [n, C, H, W] in ``dtype`` (only the layers asked for):
                  X0 the image as fed to the network (RGB in [0, 1], 3@HxW), X1..X4 its four
                  taps (Monodepth2: ResNet layer1..layer4, 64@H/4, 128@H/8, 256@H/16, 512@H/32,
                  and ``stem`` relu(bn1(conv1)) 64@H/2; a ViT: four blocks' patch tokens as maps)
    ``disp``      [n, 1, H, W] float32, the prediction X_N (Monodepth2's scale-0 sigmoid
                  disparity; another family's inverse depth or depth, by ``mde_output_kind``)
    ``gt_depth``  [n, 1, H, W] float32 metres at the model resolution (nearest), 0 = invalid;
                  only when ``has_gt``
    ``native_hw`` [n, 2] int32, (height, width) of each sample's original image / ground truth
    ``K``         [n, 3, 3] float64, intrinsics scaled to the model resolution

Reading: ``FeatureCache.open(path)`` checks the schema and completeness; its methods say the rest
(a reader is safe to pickle into DataLoader workers: it reopens the file there).

Writing: :class:`CacheWriter` writes ``<file>.partial`` with every dataset allocated up front (no
fill; with ``compression`` each chunk is allocated when its row is written), commits the row count after each batch to ``<file>.partial.done``
(atomically), and renames the partial to the final name when complete: a process killed at any
moment (not a power loss) leaves rows that a rerun resumes from, and a file under the final name
is always complete. A file made with other settings is refused, never mixed. One writer per
file: an ``flock`` on ``<file>.lock`` (:mod:`dsdtool.core.lock`); a second live writer gets
:class:`~dsdtool.core.errors.BusyError` (or waits, ``wait_s``); a killed one's lock is released by the
kernel and the rerun takes over. Shards: :mod:`dsdtool.cache.shards`. The whole story with its
reasons: docs/mde_and_cache.md.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import h5py
import numpy as np

from dsdtool import __version__
from dsdtool.cache.spec import (
    DONE_SUFFIX,
    IDENTITY_ATTRS,
    PARTIAL_SUFFIX,
    SCHEMA,
)
from dsdtool.compute.prefetch import prefetch
from dsdtool.core.errors import CacheError
from dsdtool.models.layers import FEATURE_NAMES

log = logging.getLogger(__name__)


READ_AHEAD = 2  # batches :meth:`FeatureCache.iter_batches` reads ahead on a background thread


def _attr(v):
    if isinstance(v, bytes):
        return v.decode("utf-8")
    if isinstance(v, np.generic):
        return v.item()
    return v


def _read_attrs(f) -> dict:
    return {k: _attr(v) for k, v in f.attrs.items()}


def _file_identity(f) -> dict:
    """The identity dict of an open cache file, comparable with :meth:`CacheSpec.identity`."""
    attrs = _read_attrs(f)
    ident = {k: attrs.get(k) for k in IDENTITY_ATTRS}
    ident["shapes"] = {k: list(f[k].shape[1:]) for k in f if k != "keys"}
    keys = [k.decode("utf-8") if isinstance(k, bytes) else str(k) for k in f["keys"][()]] if "keys" in f else []
    ident["keys_sha256"] = hashlib.sha256("\n".join(keys).encode("utf-8")).hexdigest()
    ident["fingerprint"] = attrs.get("fingerprint")
    ident["complete"] = bool(attrs.get("complete", False))
    return ident


# --- reader ----------------------------------------------------------------------------


class FeatureCache:
    """Read access to one complete cache file (see the module docstring for the schema)."""

    def __init__(self, path: Path, f, attrs: dict):
        self.path = Path(path)
        self._f = f
        self._pid = os.getpid()
        self.attrs = attrs
        self.keys: list[str] = [k.decode("utf-8") if isinstance(k, bytes) else str(k) for k in f["keys"][()]]
        self.layers: tuple[str, ...] = tuple(x for x in str(attrs.get("layers", "")).split(",") if x)
        self.n = int(attrs["n"])
        self.has_gt = bool(attrs.get("has_gt", False)) and "gt_depth" in f
        self.height = int(attrs["height"])
        self.width = int(attrs["width"])
        self.dtype = str(attrs.get("dtype", "float16"))
        self.compression = str(attrs.get("compression", "none"))  # caches before the attribute: none

    @classmethod
    def open(cls, path) -> FeatureCache:
        """Open and check a cache file; CacheError names the file and the fix when it is unusable."""
        path = Path(path)
        if path.name.endswith(PARTIAL_SUFFIX) or path.name.endswith(DONE_SUFFIX):
            raise CacheError(f"{path}: an unfinished extraction; rerun the same `dsdtool extract` command to finish it")
        if path.is_dir():
            raise CacheError(f"{path}: is a folder; pass the cache file <out>/<dataset>/<split>.h5")
        if not path.exists():
            hint = " (an unfinished extraction is there: rerun the same `dsdtool extract` command)" if Path(str(path) + PARTIAL_SUFFIX).exists() else ""
            raise CacheError(f"{path}: no feature cache here{hint}; create it with `dsdtool extract ... --out DIR`")
        try:
            f = h5py.File(path, "r")
        except OSError as exc:
            raise CacheError(f"{path}: not a readable HDF5 file ({exc}); delete it and rerun `dsdtool extract`") from None
        try:
            attrs = _read_attrs(f)
            schema = attrs.get("schema")
            if schema is None:
                raise CacheError(f"{path}: not a dsdtool feature cache (no 'schema' attribute); create caches with `dsdtool extract`")
            if int(schema) != SCHEMA:
                raise CacheError(
                    f"{path}: cache schema {schema}, this dsdtool {__version__} reads schema {SCHEMA}; "
                    "re-extract it with `dsdtool extract --overwrite`"
                )
            if not bool(attrs.get("complete", False)):
                raise CacheError(f"{path}: marked incomplete; rerun the `dsdtool extract` command that made it")
            missing = [k for k in ("n", "height", "width", "layers") if k not in attrs]
            if missing or "keys" not in f or "disp" not in f:
                raise CacheError(f"{path}: missing {missing or ['keys/disp datasets']}; the file is damaged, re-extract it with `dsdtool extract --overwrite`")
            n = int(attrs["n"])
            for name in f:
                if f[name].shape[0] != n:
                    raise CacheError(f"{path}: dataset {name} has {f[name].shape[0]} rows, attribute n says {n}; re-extract with --overwrite")
            return cls(path, f, attrs)
        except BaseException:
            f.close()
            raise

    # pickling for DataLoader workers: reopen by path in the new process
    def __getstate__(self):
        return {"path": str(self.path)}

    def __setstate__(self, state):
        other = FeatureCache.open(state["path"])
        self.__dict__.update(other.__dict__)

    def _file(self):
        if os.getpid() != self._pid:  # forked: an inherited HDF5 handle is not safe to use
            self._f = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._f

    def __len__(self) -> int:
        return self.n

    def __enter__(self) -> FeatureCache:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Close the file (reads afterwards raise)."""
        with contextlib.suppress(Exception):
            self._f.close()

    def __contains__(self, name: str) -> bool:
        return name in self._file()

    @property
    def names(self) -> tuple[str, ...]:
        """Every per-sample dataset in the file (layers, disp, gt_depth, native_hw, K)."""
        return tuple(k for k in self._file() if k != "keys")

    def _dataset(self, name: str):
        f = self._file()
        if name not in f or name == "keys":
            if name in FEATURE_NAMES:
                raise CacheError(
                    f"{self.path}: has no layer {name} (it holds {', '.join(self.layers)}); "
                    f"re-extract with --layers including {name[1:] if name.startswith('X') else name}"
                )
            if name == "gt_depth":
                raise CacheError(f"{self.path}: has no ground truth (dataset {self.attrs.get('dataset')} split {self.attrs.get('split')} had none)")
            raise CacheError(f"{self.path}: no dataset {name!r}; it holds {', '.join(self.names)}")
        return f[name]

    def shape(self, name: str) -> tuple[int, ...]:
        """Per-row shape of ``name``, e.g. (256, H/16, W/16) for X3."""
        return tuple(self._dataset(name).shape[1:])

    def read(self, name: str, rows, *, stored: bool = False) -> np.ndarray:
        """Rows of ``name``: int -> (C, H, W), slice / index array -> (b, C, H, W).

        Layers, disp and gt_depth come back as float32 (``stored``: in the file's dtype, e.g.
        float16 for a GPU to widen after a copy of half the bytes); native_hw (int32) and K
        (float64) keep their stored type.
        """
        ds = self._dataset(name)
        out_dtype = np.float32 if ds.dtype.kind == "f" and ds.dtype.itemsize <= 4 and not stored else ds.dtype
        if isinstance(rows, int | np.integer):
            i = int(rows)
            if not (-self.n <= i < self.n):
                raise IndexError(f"row {i} out of range for {self.n} rows of {self.path}")
            return np.asarray(ds[i % self.n], dtype=out_dtype)
        if isinstance(rows, slice):
            return np.asarray(ds[rows], dtype=out_dtype)
        idx = np.asarray(rows)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        idx = idx.astype(np.int64).reshape(-1)
        if idx.size == 0:
            return np.zeros((0, *ds.shape[1:]), dtype=out_dtype)
        if idx.min() < -self.n or idx.max() >= self.n:
            raise IndexError(f"row index out of range for {self.n} rows of {self.path}")
        idx = idx % self.n
        uniq, inverse = np.unique(idx, return_inverse=True)
        out = np.empty((uniq.size, *ds.shape[1:]), dtype=out_dtype)
        # read contiguous runs as slices (h5py point selection is slow)
        breaks = np.flatnonzero(np.diff(uniq) != 1) + 1
        pos = 0
        for run in np.split(uniq, breaks):
            out[pos:pos + run.size] = ds[int(run[0]):int(run[-1]) + 1]
            pos += run.size
        return out[inverse]

    def iter_batches(self, names, batch_size: int = 32, *, rows=None,
                     read_ahead: int | None = None) -> Iterator[tuple[np.ndarray, object]]:
        """Stream ``(row_indices, data)`` in order; data is an array for one name, else a dict.

        The next ``read_ahead`` batches (None: :data:`READ_AHEAD`) are read on a background
        thread while the caller computes on this one (0: read in the caller's thread).
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        single = isinstance(names, str)
        wanted = [names] if single else list(names)
        for name in wanted:
            self._dataset(name)
        order = np.arange(self.n) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)

        def batches():
            for s in range(0, order.size, batch_size):
                idx = order[s:s + batch_size]
                contiguous = idx.size > 0 and np.all(np.diff(idx) == 1)
                sel = slice(int(idx[0]), int(idx[-1]) + 1) if contiguous else idx
                data = {name: self.read(name, sel) for name in wanted}
                yield idx, (data[wanted[0]] if single else data)

        ahead = READ_AHEAD if read_ahead is None else int(read_ahead)
        return prefetch(batches(), ahead) if ahead > 0 else batches()

    def rows(self, start: int, stop: int) -> CacheRows:
        """Rows [start, stop) of this cache as a cache of their own (see :class:`CacheRows`)."""
        if not 0 <= start <= stop <= self.n:
            raise IndexError(f"rows [{start}, {stop}) out of range for {self.n} rows of {self.path}")
        return CacheRows(self, start, stop)

    def identity(self) -> dict:
        """The identity attributes of this file (what must match for caches to be comparable)."""
        return {k: self.attrs.get(k) for k in IDENTITY_ATTRS}

    def check_compatible(self, other: FeatureCache, *, layers: Sequence[str] = ()) -> None:
        """Raise CacheError unless ``other`` comes from the same model weights and resolution.

        Use it before scoring a test cache with a detector fitted on a training cache.
        """
        for k in ("model_sha256", "height", "width"):
            if self.attrs.get(k) != other.attrs.get(k):
                raise CacheError(
                    f"{other.path}: {k} {other.attrs.get(k)!r} differs from {self.path} ({self.attrs.get(k)!r}); "
                    "extract both caches with the same --mde weights"
                )
        for name in layers:
            other._dataset(name)
            self._dataset(name)


class CacheRows:
    """Rows [start, stop) of a :class:`FeatureCache`, scored as a cache of their own (one rank's
    share under torchrun).

    ``n``, ``keys`` and ``len`` are the view's; row numbers (what ``iter_batches`` yields and
    ``read`` takes) stay those of the whole cache, since detectors seed per row and name map
    files by it: a sample scores the same in a view as in the whole cache. Everything else
    (``path``, ``attrs``, ``shape``, ...) is the whole cache's.
    """

    def __init__(self, cache: FeatureCache, start: int, stop: int):
        self._cache, self.start, self.stop = cache, int(start), int(stop)
        self.n = self.stop - self.start
        self.keys = cache.keys[self.start:self.stop]

    def __getattr__(self, name: str):
        if name.startswith("__") or name == "_cache":
            raise AttributeError(name)
        return getattr(self._cache, name)

    def __getstate__(self):
        return {"cache": self._cache, "start": self.start, "stop": self.stop}

    def __setstate__(self, state):
        self.__init__(state["cache"], state["start"], state["stop"])

    def __len__(self) -> int:
        return self.n

    def iter_batches(self, names, batch_size: int = 32, *, rows=None,
                     read_ahead: int | None = None) -> Iterator[tuple[np.ndarray, object]]:
        """:meth:`FeatureCache.iter_batches` over this view's rows (or ``rows`` of the whole cache)."""
        order = np.arange(self.start, self.stop) if rows is None else rows
        return self._cache.iter_batches(names, batch_size, rows=order, read_ahead=read_ahead)


# --- writer ----------------------------------------------------------------------------






def hdf5_versions() -> dict[str, str]:
    """The h5py and HDF5 library versions this process reads caches with (``dsdtool doctor``)."""
    return {"h5py": h5py.__version__, "hdf5": h5py.version.hdf5_version}
