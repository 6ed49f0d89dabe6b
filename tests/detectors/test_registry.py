"""Every registered detector: fit, save, load, score; an obvious outlier scores higher."""

from __future__ import annotations

import numpy as np
import pytest

from dsdtool.detectors import BASELINES, DETECTORS, DetectorProtocol, get_detector
from dsdtool.detectors.base import DETECTOR_FILE, WEIGHTS_FILE
from dsdtool.metrics import ood_metrics
from tests.detectors.conftest import open_cache, tiny_configs

NAMES = list(DETECTORS)

# The self-teaching student's sigma is trained to predict its error on ID images only; nothing
# in the method makes it rise on unseen inputs, and a few-step run does not (the seed's Table S2
# puts TS at ~70 % AUROC). Its loss and maps are tested in test_vae_ts.py instead.
OUTLIER_NOT_BY_CONSTRUCTION = {"ts"}


def test_registry_names_match_classes():
    assert set(BASELINES) <= set(DETECTORS)
    for name in NAMES:
        cls = get_detector(name)
        assert cls.name == name
        assert name == name.lower() and name.isidentifier()
        assert name in tiny_configs(), f"add a tiny config for {name} to the detector tests"


def test_unknown_detector_is_a_config_error():
    from dsdtool.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown detector 'nope'; choose one of i2i"):
        get_detector("nope")


@pytest.mark.parametrize("name", NAMES)
def test_fit_save_load_score(name, fitted, scored, caches):
    folder = fitted(name)
    assert (folder / DETECTOR_FILE).is_file() and (folder / WEIGHTS_FILE).is_file()
    cls = get_detector(name)
    det = cls.load(folder)
    assert isinstance(det, DetectorProtocol)
    assert det.fit_info["height"] == 64 and det.fit_info["dataset"] == "synth"
    cache = open_cache(caches["outlier"])
    a = scored(name, "outlier")
    b = det.score(cache)
    assert a and set(a) == set(b)
    for v in a:
        assert a[v].shape == (cache.n,) and np.isfinite(a[v]).all()
        np.testing.assert_array_equal(a[v], b[v])  # load -> score is deterministic


@pytest.mark.parametrize("name", [n for n in NAMES if n not in OUTLIER_NOT_BY_CONSTRUCTION])
def test_obvious_outlier_scores_higher(name, scored):
    val = scored(name, "val")
    out = scored(name, "outlier")  # dense-fog images, noise disparities
    for v in val:
        auroc = ood_metrics(val[v], out[v])["AUROC"]
        assert auroc >= 0.9, f"{name}/{v}: AUROC {auroc:.3f} of the outliers vs ID validation"
        assert np.median(out[v]) > np.median(val[v])


def test_loading_another_detector_folder_is_refused(fitted):
    from dsdtool.errors import CheckpointError

    with pytest.raises(CheckpointError, match="holds a 'vae' detector, not 'ssd'; pass --detector vae"):
        get_detector("ssd").load(fitted("vae"))
