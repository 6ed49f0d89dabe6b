"""The bundled split files reach an installed wheel: dsdtool/resources/splits is datasets/splits."""

from __future__ import annotations

from pathlib import Path

import dsdtool
from dsdtool.data.base import bundled_splits_dir
from dsdtool.data.kitti import KITTI_SPLITS

REPO = Path(__file__).resolve().parents[2]


def test_package_resources_link_to_the_split_folder():
    # package-data "resources/**/*" ships this folder in a wheel (a non-editable install)
    packaged = Path(dsdtool.__file__).parent / "resources" / "splits"
    assert packaged.is_dir(), "dsdtool/resources/splits must point at datasets/splits"
    assert packaged.resolve() == (REPO / "datasets" / "splits").resolve()
    assert bundled_splits_dir().resolve() == packaged.resolve()


def test_every_named_kitti_split_is_bundled():
    for name, rel in KITTI_SPLITS.items():
        path = bundled_splits_dir() / "kitti" / rel
        assert path.is_file() and path.stat().st_size > 0, (name, path)
