"""What --amp must not reach (docs/detectors.md, "Mixed precision"; docs/scale_out.md): likelihood regret's per-image
optimisation, SSD's Gaussian features and the NT-Xent similarities are float32 under autocast,
so they equal, bit for bit, what they are without it."""

from __future__ import annotations

import numpy as np
import torch

from tests._helpers.caches import open_cache, write_test_cache


def bf16():
    return torch.autocast(device_type="cpu", dtype=torch.bfloat16)


def test_nt_xent_is_float32_under_autocast():
    from dsdtool.models.contrastive import nt_xent

    g = torch.Generator().manual_seed(0)
    z1, z2 = torch.randn(8, 16, generator=g), torch.randn(8, 16, generator=g)
    with bf16():
        amp = nt_xent(z1, z2, 0.5)
    assert amp.dtype == torch.float32 and torch.equal(amp, nt_xent(z1, z2, 0.5))


def test_likelihood_regret_is_float32_under_autocast():
    from dsdtool.detectors.likelihood_regret import LRConfig, LRDetector

    torch.manual_seed(0)
    det = LRDetector(LRConfig(image_height=16, image_width=16, nz=4, ngf=4, steps=3, importance_samples=4,
                              sample_chunk=4, parallel_images=2))
    det.encoder, det.decoder = det._new()
    x = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(1))
    off = det.regret(x, [0, 1], seed=0)
    with bf16():
        amp = det.regret(x, [0, 1], seed=0)
    for a, b in zip(amp, off, strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.all(off[0] != 0)  # the optimisation ran (K > 0 moves the NLL)


def test_ssd_features_are_float32_under_autocast(tmp_path):
    from dsdtool.detectors.ssd import SSDConfig, SSDDetector
    from dsdtool.models.contrastive import build_encoder

    rng = np.random.default_rng(0)
    disp = rng.random((6, 1, 16, 16), dtype=np.float32)
    cache = open_cache(write_test_cache(tmp_path / "c.h5", {"X4": rng.random((6, 8, 1, 1), dtype=np.float32)}, disp))
    torch.manual_seed(0)
    det = SSDDetector(SSDConfig(image_height=16, image_width=16, backbone="convnet", width=4, variants=("contrastive",)))
    det.encoder = build_encoder("convnet", 4).eval()
    off = det._features(cache, device="cpu", batch_size=4, quiet=True)
    with bf16():
        amp = det._features(cache, device="cpu", batch_size=4, quiet=True)
    np.testing.assert_array_equal(amp["contrastive"], off["contrastive"])
