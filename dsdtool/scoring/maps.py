"""Per-pixel uncertainty maps written while scoring (``dsdtool score --maps DIR``): one
float16 ``.npy`` per sample and detector variant, an index, and the metadata beside them.

The ``.npy`` files are written by a background thread, so the scoring loop does not wait for
the disk: :meth:`MapWriter.write` hands over float16 copies through a bounded queue (it blocks
when :data:`QUEUE_BATCHES` batches wait), :meth:`MapWriter.close` waits for every file before it
writes ``index.csv``, and a failure in the thread is raised again in the scoring thread (at the
next ``write`` or at ``close``). :meth:`MapWriter.finish` (the score runner's ``finally``) writes
what was handed over and stops the threads, after an error or an interrupt too: no map handed to
``write`` is lost, and a file is either whole or absent (atomic writes).
"""

from __future__ import annotations

import json
import logging
import queue
import re
import threading
from pathlib import Path

import numpy as np

from dsdtool.core.outputs import (
    atomic_path,
    atomic_write_bytes,
    atomic_write_npy,
    atomic_write_text,
)

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")

log = logging.getLogger(__name__)

QUEUE_BATCHES = 4  # batches of maps waiting for the writer thread before write() blocks


class _FileThread:
    """One background thread writing (path, array) jobs with ``atomic_write_npy``, in order.

    The first failure is kept and raised again in the caller's thread by :meth:`check` (jobs
    after it are dropped: the run is failing); :meth:`stop` writes what is queued and joins.
    """

    _STOP = None

    def __init__(self, name: str):
        self._jobs: queue.Queue = queue.Queue(maxsize=QUEUE_BATCHES)
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                if job is self._STOP:
                    return
                if self.error is None:
                    for path, array in job:
                        atomic_write_npy(path, array)
            except BaseException as e:  # noqa: BLE001 - handed to the scoring thread by check()
                self.error = e
            finally:
                self._jobs.task_done()

    def check(self) -> None:
        if self.error is not None:
            raise self.error

    def put(self, job: list[tuple[Path, np.ndarray]]) -> None:
        self.check()
        self._jobs.put(job)

    def flush(self) -> None:
        """Wait until every queued file is written; raise the thread's failure."""
        self._jobs.join()
        self.check()

    def stop(self) -> None:
        self._jobs.put(self._STOP)
        self._thread.join()


MAP_INDEX = "index.csv"  # row, key, file (and pred) of every map in a map folder


MAP_META = "maps.json"  # the detector, map name and cache of a map folder


def map_folders(root: Path) -> list[Path]:
    """The map folders (holding ``index.csv``) at or below ``root``, sorted; [] if none."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted({p.parent for p in root.rglob(MAP_INDEX)})


def drop_maps(root: Path, detector: str) -> int:
    """Remove the map folders at or below ``root`` that ``detector`` wrote (their ``maps.json``
    says so); returns how many went."""
    import shutil

    gone = 0
    for folder in map_folders(root):
        try:
            meta = json.loads((folder / MAP_META).read_text())
        except (OSError, ValueError):
            continue  # not written by MapWriter: leave it
        if meta.get("detector") == detector:
            shutil.rmtree(folder)
            gone += 1
    return gone


class MapWriter:
    """Writes per-sample uncertainty maps (float16 .npy) and colour PNGs of the first few."""

    def __init__(self, folder: Path, keys: list[str], *, n_png: int = 8, vmax: float = 0.0, detector: str = "",
                 cache: Path | None = None, defer: bool = False):
        self.folder, self.keys, self.n_png, self.vmax = Path(folder), keys, int(n_png), float(vmax)
        self.detector, self.cache = detector, cache
        self._index: list[tuple] = []
        self._first: list[tuple[int, np.ndarray]] = []
        # defer: one rank of several; close() writes nothing, rank 0 joins the ranks' parts()
        self.defer = defer
        self._children: list[MapWriter] = []
        self._files: _FileThread | None = None  # started by the first write(), stopped by close()
        self._failed = False

    def child(self, name: str) -> MapWriter:
        """A writer into the sub-folder ``name`` (e.g. the I2I layer)."""
        c = MapWriter(self.folder / _SAFE.sub("_", name), self.keys, n_png=self.n_png, vmax=self.vmax,
                      detector=self.detector, cache=self.cache, defer=self.defer)
        self._children.append(c)
        return c

    def parts(self) -> list[tuple[str, list[tuple], list[tuple[int, np.ndarray]]]]:
        """(sub-folder, index rows, first maps) of every child: what :meth:`join` needs from a rank."""
        return [(c.folder.name, c._index, c._first) for c in self._children]

    def join(self, ranks: list[list[tuple]]) -> None:
        """Write index.csv and PNGs of each sub-folder from the ranks' :meth:`parts`, in rank order
        (the same files as one process writes)."""
        names = list(dict.fromkeys(name for parts in ranks for name, _, _ in parts))
        for name in names:
            w = MapWriter(self.folder / name, self.keys, n_png=self.n_png, vmax=self.vmax, detector=self.detector,
                          cache=self.cache)
            for parts in ranks:
                for n, index, first in parts:
                    if n == name:
                        w._index += index
                        w._first += first
            w._first = w._first[:self.n_png]
            w.close()

    def write(self, rows, maps: np.ndarray, pred: np.ndarray | None = None) -> None:
        """Store maps (b, H, W) of cache rows ``rows``; ``pred`` (b, H, W): the detector's own
        prediction (the I2I disparity), stored beside as ``<row>_pred.npy``. The files are
        written in the background (float16 copies are queued); raises a failure of earlier ones."""
        self.folder.mkdir(parents=True, exist_ok=True)
        job = []
        for i, (r, m) in enumerate(zip(rows, maps, strict=True)):
            r = int(r)
            name = f"{r:06d}.npy"
            job.append((self.folder / name, m.astype(np.float16)))
            if pred is not None:
                job.append((self.folder / f"{r:06d}_pred.npy", pred[i].astype(np.float16)))
                self._index.append((r, self.keys[r], name, f"{r:06d}_pred.npy"))
            else:
                self._index.append((r, self.keys[r], name))
            if len(self._first) < self.n_png:
                self._first.append((r, np.array(m, dtype=np.float32)))
        if self._files is None:
            self._files = _FileThread(f"maps {self.folder.name}")
        try:
            self._files.put(job)
        except BaseException:
            self._failed = True
            raise

    def finish(self, *, raise_errors: bool = True) -> None:
        """Write the maps handed over so far and stop the writer threads (this one's and its
        children's). A failure in them is raised; with ``raise_errors=False`` (another exception
        is on its way: an error or an interrupt) it is logged instead, so it does not hide that one."""
        errors = []
        for w in [self, *self._children]:
            files, w._files = w._files, None
            if files is not None:
                files.stop()
                if files.error is not None:
                    w._failed = True
                    errors.append(files.error)
        if errors and raise_errors:
            raise errors[0]
        for e in errors:
            log.error("writing maps failed: %s", e)

    def close(self) -> None:
        """Wait for the map files, then write index.csv and the PNGs (colour scale 0..vmax; vmax 0 =
        their 99th percentile)."""
        import cv2
        import pandas as pd

        if self._files is not None:
            try:
                self._files.flush()
            except BaseException:
                self._failed = True
                raise
            finally:
                self._files.stop()
                self._files = None
        if not self._index or self.defer or self._failed:
            return  # a failed writer publishes no index: it would name files that are not there
        columns = ["row", "key", "file", "pred"] if any(len(t) == 4 for t in self._index) else ["row", "key", "file"]
        with atomic_path(self.folder / MAP_INDEX) as tmp:
            pd.DataFrame(self._index, columns=columns).to_csv(tmp, index=False)
        # Which detector, map and cache this folder holds (`eval uncertainty`, `report plots --examples`).
        meta = {"detector": self.detector, "map": self.folder.name, "cache": str(self.cache or "")}
        atomic_write_text(self.folder / MAP_META, json.dumps(meta) + "\n")
        if not self._first:
            return
        vmax = self.vmax or float(np.percentile(np.concatenate([m.ravel() for _, m in self._first]), 99.0))
        vmax = vmax if vmax > 0 else 1.0
        for r, m in self._first:
            u8 = np.clip(m / vmax * 255.0, 0, 255).astype(np.uint8)
            ok, png = cv2.imencode(".png", cv2.applyColorMap(u8, cv2.COLORMAP_INFERNO))
            if ok:  # as cv2.imwrite did: a map that does not encode leaves no PNG
                atomic_write_bytes(self.folder / f"{r:06d}.png", png.tobytes())
        atomic_write_text(self.folder / "colour_scale.json",
                          json.dumps({"vmin": 0.0, "vmax": vmax, "colormap": "inferno",
                                      "unit": "detector map units (disparity for i2i)"}) + "\n")
