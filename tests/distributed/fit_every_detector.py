"""Every gradient-trained detector fit in turn, in ONE torchrun job (run by test_fit_torchrun.py).

    torchrun --standalone --nproc-per-node 2 tests/distributed/fit_every_detector.py CACHE OUT [NAME ...]

CACHE: a 64x64 cache holding X0, stem, X1..X4 and disp (at least 2 global batches of 8 rows);
OUT: one model folder per fit. Every rank fits each detector through the library's
``fit_detector`` inside one process group (a DDP fit that leaves a parameter without a
gradient fails at its 2nd step); then every rank hashes the tensors it would save, and rank 0
writes ``OUT/results.json``: per fit, whether it finished and whether the ranks ended with the
same weights (DDP keeps them identical; a gradient bucket that was never all-reduced does not).
A fit that raises ends the job, with the fits done so far in results.json.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

BATCH = 8
# the fits: label -> (registry name, config fields); small enough for seconds each on a CPU
FITS: dict[str, tuple[str, dict]] = {
    "ts": ("ts", {"epochs": 1, "step_epochs": 1, "batch_size": BATCH}),
    "ssd-resnet18": ("ssd", {"epochs": 1, "image_height": 32, "image_width": 32, "backbone": "resnet18",
                             "proj_dim": 16, "batch_size": BATCH}),
    "ssd-convnet": ("ssd", {"epochs": 1, "image_height": 32, "image_width": 32, "backbone": "convnet", "width": 8,
                            "proj_dim": 16, "batch_size": BATCH}),
    "imgdec": ("imgdec", {"epochs": 1, "batch_size": BATCH, "stem": "cache", "scales": (0, 1)}),
    "drop": ("drop", {"epochs": 1, "batch_size": BATCH, "stem": "cache", "passes": 2, "scales": (0, 1)}),
    "log": ("log", {"epochs": 1, "batch_size": BATCH, "stem": "cache", "scales": (0, 1)}),
    "lr": ("lr", {"epochs": 1, "image_height": 16, "image_width": 16, "nz": 8, "ngf": 8, "steps": 2,
                  "importance_samples": 8, "sample_chunk": 8, "parallel_images": 8, "batch_size": BATCH}),
    "vae": ("vae", {"epochs": 1, "image_height": 16, "image_width": 32, "hidden": 32, "batch_size": BATCH}),
    "i2i": ("i2i", {"layer": "X3", "epochs": 1, "decay_epochs": 0, "ngf": 8, "ndf": 8, "adapter_channels": 8,
                    "batch_size": BATCH}),
}


def digest(state) -> str:
    """sha256 of every tensor of a (nested) state dict, in key order."""
    h = hashlib.sha256()

    def walk(d, prefix=""):
        for k in sorted(d):
            v = d[k]
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            elif hasattr(v, "detach"):
                h.update(f"{prefix}{k}".encode())
                h.update(v.detach().cpu().contiguous().numpy().tobytes())

    walk(state)
    return h.hexdigest()


def main(cache_path: str, out: str, names: list[str]) -> None:
    from dsdtool.cache.reader import FeatureCache
    from dsdtool.compute import distributed
    from dsdtool.detectors.fitting import fit_detector
    from dsdtool.detectors.registry import get_detector

    out_dir = Path(out)
    results: dict[str, dict] = {}
    with distributed.session("cpu") as dist:
        train = FeatureCache.open(Path(cache_path))
        for label in names or list(FITS):
            name, fields = FITS[label]
            cls = get_detector(name)
            det = cls(cls.config_cls(**fields))
            summary = fit_detector(det, train, out_dir / label, device="cpu", seed=0, dist=dist)
            hashes = distributed.all_gather_object(digest(det._state()))
            results[label] = {"finished": True, "same_weights_on_ranks": len(set(hashes)) == 1,
                              "world_size": dist.world_size, "steps": len(det.train_log),
                              "folder": summary["folder"]}
            if dist.is_main:
                (out_dir / "results.json").write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
