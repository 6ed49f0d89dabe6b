"""The monitor tests' world, built once per session: the session MDE saved as a Monodepth2
folder, ID caches of clear scenes made by it, an I2I on X3 fitted with ID validation scores,
and a stream of PNG frames: clear, then heavy fog, then clear again."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests._helpers.detectors import fog, mde_net, scenes, write_mde_cache
from tests._helpers.sessions import build_once

N_ID, N_SHIFT = 12, 10  # stream: 12 clear, 10 fog, 12 clear frames


def _u8(imgs: np.ndarray) -> np.ndarray:
    """(n, 3, H, W) float -> (n, H, W, 3) uint8, the frames as files hold them."""
    return np.clip(np.round(imgs.transpose(0, 2, 3, 1) * 255.0), 0, 255).astype(np.uint8)


def _float(u8: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(u8.transpose(0, 3, 1, 2).astype(np.float32) / 255.0)


def make_world(root: Path) -> dict:
    from dsdtool.detectors.fitting import fit_detector
    from dsdtool.detectors.i2i import I2IConfig, I2IDetector
    from dsdtool.models.monodepth2 import load_mde, save_monodepth2

    net = mde_net()
    mde_dir = save_monodepth2(net, root / "mde", height=64, width=64, use_stereo=False)
    sha = load_mde(mde_dir).sha256
    tr, _ = scenes(48, 21)
    va, _ = scenes(24, 22)
    te, te_d = scenes(2 * N_ID + N_SHIFT, 23)
    train = write_mde_cache(root / "train.h5", net, sha, str(mde_dir), _float(_u8(tr)), layers=("X3",), split="train")
    val = write_mde_cache(root / "val.h5", net, sha, str(mde_dir), _float(_u8(va)), layers=("X3",), split="val")
    det = I2IDetector(I2IConfig(layer="X3", epochs=6, decay_epochs=3, batch_size=8, ngf=16, ndf=16, adapter_channels=16))
    fit_detector(det, train, root / "i2i" / "X3", val=val, seed=0)
    stream = root / "stream"
    stream.mkdir()
    frames = np.concatenate([te[:N_ID], fog(te[N_ID:N_ID + N_SHIFT], te_d[N_ID:N_ID + N_SHIFT], beta=25.0),
                             te[N_ID + N_SHIFT:]])
    for i, f in enumerate(_u8(frames)):
        Image.fromarray(f).save(stream / f"{i:04d}.png")
    return {"root": str(root), "mde": str(mde_dir), "model": str(root / "i2i"), "stream": str(stream),
            "val": str(root / "val.h5"), "onset": N_ID, "end": N_ID + N_SHIFT, "frames": len(frames)}


@pytest.fixture(scope="session")
def monitor_world(tmp_path_factory) -> dict:
    rec = build_once(tmp_path_factory, "monitor_world", make_world)
    return {k: Path(v) if isinstance(v, str) else v for k, v in rec.items()}
