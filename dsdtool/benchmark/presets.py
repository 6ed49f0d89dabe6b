"""The demo sizes' presets: per ``dsdtool demo --size`` the world's data and the MDE's schedule
(:data:`PRESETS`), and per detector and size the config fields that differ from the detector's
defaults (:data:`DETECTOR_PRESETS`; ``paper`` keeps the paper's settings, mostly the defaults).

These belong to the benchmark, not to the detector classes: a detector's config holds its
defaults, and the study chooses how long each trains at each size (docs/detectors.md gives the
reason for each budget). A detector registered from outside dsdtool may carry its own
``presets`` class attribute (docs/extending.md); :func:`detector_preset` falls back to it.
"""

from __future__ import annotations

# Per size and world: how much data, what resolution, how long the MDE trains. How long each
# detector trains is DETECTOR_PRESETS below (:func:`detector_preset`).
# ``small`` is sized for <= 10 minutes on a 2-core CPU; ``paper`` uses 640x192 and the paper's
# epochs (pix2pix: 100 + 100) for a machine with a GPU; ``tiny`` is the test suite's smoke run.
PRESETS: dict[str, dict] = {
    "tiny": {
        "frames": 24, "val_frames": 8, "test_frames": 8, "seq_frames": 8,
        "driving_hw": (64, 96), "drone_hw": (64, 64),
        "mde_epochs": 1, "mde_batch": 8, "mde_lr": 3e-4,
        "fog_betas": (0.02, 0.08),
    },
    "small": {
        # the quick look: minutes of stages on a 2-core CPU (docs/demo.md gives the times)
        "frames": 320, "val_frames": 32, "test_frames": 40, "seq_frames": 40,
        "driving_hw": (96, 320), "drone_hw": (128, 128),
        "mde_epochs": 2, "mde_batch": 8, "mde_lr": 1e-3, "mde_crop_width": 160,
        "fog_betas": (),  # the graded shifts are the bench size's: the quick look keeps 4 OOD splits
    },
    "bench": {
        # ranks detectors: 300 ID + 300 per OOD split; six families at three severities that raise
        # the MDE's Abs Rel by about +25 / +50 / +100 % (dsdtool.benchmark.severities, calibrated once per world)
        "frames": 640, "val_frames": 64, "test_frames": 300, "seq_frames": 30,
        "driving_hw": (96, 320), "drone_hw": (128, 128),
        "mde_epochs": 3, "mde_batch": 8, "mde_lr": 1e-3, "mde_crop_width": 160,
        # the ViT learns more slowly per epoch than the ResNet (val Abs Rel 0.57 after 3 epochs at 1e-3,
        # 0.49 at 3e-4) and an epoch costs it less: its own schedule (--mde-arch vit-dpt only)
        "mde_by_arch": {"vit-dpt": {"mde_epochs": 10, "mde_lr": 3e-4}},
        "fog_betas": (),
        "graded": {"calib_frames": 40, "calib_seq_frames": 20, "calib_seed_offset": 1000},
    },
    "paper": {
        "frames": 4000, "val_frames": 400, "test_frames": 500, "seq_frames": 100,
        "driving_hw": (192, 640), "drone_hw": (384, 384),
        "mde_epochs": 20, "mde_batch": 12, "mde_lr": 1e-4,
        "fog_betas": (0.01, 0.02, 0.04, 0.08, 0.16),
    },
}


DETECTOR_PRESETS: dict[str, dict[str, dict]] = {
    "i2i": {
        "tiny": {"epochs": 1, "decay_epochs": 0, "ngf": 8, "ndf": 8, "adapter_channels": 8, "batch_size": 8},
        # a few dozen steps at size small: the learning rate (the paper: 2e-4) is raised so that the
        # I2I leaves the start of training (docs/demo.md, measured)
        "small": {"epochs": 2, "decay_epochs": 1, "lr": 1e-3, "ngf": 8, "ndf": 8, "adapter_channels": 8,
                  "batch_size": 8, "disp_scale": "auto"},
        # bench: 640 training frames, 225 steps per layer; ngf 32, where the budget curves on the
        # validation shift put X1/X2 at their largest AUROC (ngf 8 stopped short; the curves run
        # around ngf 8: benchmark/budgets.py CURVE_BASES; docs/reproduction.md, "Budget curves")
        "bench": {"epochs": 3, "decay_epochs": 1, "lr": 1e-3, "ngf": 32, "ndf": 8, "adapter_channels": 8,
                  "batch_size": 8, "disp_scale": "auto"},
        "paper": {"epochs": 200, "decay_epochs": 100, "disp_scale": "auto"},
    },
    "vae": {
        "tiny": {"epochs": 1, "image_height": 16, "image_width": 32, "hidden": 32},
        "small": {"epochs": 5},  # the 10-minute budget of `make demo` (docs/demo.md)
        "bench": {"epochs": 8},
        "paper": {},
    },
    "lr": {
        "tiny": {"epochs": 1, "image_height": 16, "image_width": 16, "nz": 8, "ngf": 8, "steps": 2,
                 "importance_samples": 8, "sample_chunk": 8, "batch_size": 16},
        "small": {"epochs": 8, "image_height": 16, "image_width": 16, "steps": 5, "importance_samples": 16,
                  "sample_chunk": 16},
        # bench: batch 16 (320 steps), so that the likelihood leaves the uniform model's (its criterion)
        "bench": {"epochs": 8, "image_height": 16, "image_width": 16, "steps": 5, "importance_samples": 16,
                  "sample_chunk": 16, "batch_size": 16},
        "paper": {"epochs": 100},
    },
    "ssd": {
        "tiny": {"epochs": 1, "image_height": 32, "image_width": 64, "width": 8, "batch_size": 16},
        "small": {"epochs": 3, "image_height": 32, "image_width": 96, "width": 16, "batch_size": 32},
        # bench: the convnet encoder, whose last map at 32x96 is 2x6 (the ImageNet-stem ResNet-18's
        # is 1x3), trained long enough to meet its criterion (docs/detectors.md, "ssd's encoder")
        "bench": {"epochs": 96, "image_height": 32, "image_width": 96, "backbone": "convnet", "width": 16,
                  "batch_size": 32},
        "paper": {"epochs": 100},
    },
    "ts": {
        "tiny": {"epochs": 1, "step_epochs": 1, "batch_size": 8},
        # a few dozen steps at size small: the learning rate (reference: 1e-4) is raised so that
        # the student leaves the start of training (docs/demo.md, measured), and the gradient
        # norm clipped so that the raised rate cannot diverge
        "small": {"epochs": 1, "step_epochs": 1, "batch_size": 8, "lr": 1e-3, "grad_clip": 1.0},
        # bench: a lower rate, clipped: lr 1e-3 for one epoch could diverge or miss the criterion
        # (docs/detectors.md); six epochs (x3 of the two it had), where the budget curve on the
        # validation shift puts sigma-rel within its plateau's interval (x1 stopped short; the
        # curves run around two: benchmark/budgets.py CURVE_BASES; docs/reproduction.md)
        "bench": {"epochs": 6, "step_epochs": 6, "batch_size": 8, "lr": 3e-4, "grad_clip": 1.0},
        "paper": {},
    },
    "imgdec": {  # paper: the config's defaults
        "tiny": {"epochs": 1, "batch_size": 8},
        "small": {"epochs": 2},
        "bench": {"epochs": 2},
    },
    "drop": {  # paper: the config's defaults
        "tiny": {"epochs": 1, "batch_size": 8, "passes": 2},
        "small": {"epochs": 2},
        "bench": {"epochs": 2},
    },
    "log": {  # paper: the config's defaults
        "tiny": {"epochs": 1, "batch_size": 8},
        "small": {"epochs": 2},
        "bench": {"epochs": 2},
    },
}


def detector_presets(name: str) -> dict[str, dict]:
    """Size -> config fields of detector ``name`` (its class's ``presets`` for a detector of your own)."""
    if name in DETECTOR_PRESETS:
        return DETECTOR_PRESETS[name]
    from dsdtool.detectors.registry import get_detector

    return dict(getattr(get_detector(name), "presets", {}) or {})


def detector_preset(name: str, size: str) -> dict:
    """The options detector ``name`` trains with at demo size ``size`` ({} = its defaults)."""
    return dict(detector_presets(name).get(size, {}))
