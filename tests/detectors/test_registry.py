"""Every registered detector: named as registered, and the outliers it is built for score higher
(fit, save, load and score of each: test_conformance.py)."""

from __future__ import annotations

import numpy as np
import pytest

from dsdtool.detectors import BASELINES, DETECTORS, get_detector
from dsdtool.metrics import ood_metrics
from tests._helpers.detectors import tiny_configs

NAMES = list(DETECTORS)

# The outlier kind (a session cache, tests/detectors/conftest.py) each detector's method is built to catch; every
# variant must separate it from ID validation with AUROC >= 0.9.
OUTLIER_KIND = {
    # "outlier" = dense fog (a near-constant grey image) + uniform-noise disparity
    "i2i": "outlier",  # the features no longer predict the (noise) disparity: translation error
    "vae": "outlier",  # a constant image is far from every training image in pixel space
    "lr": "outlier",  # the constant-image case the likelihood-regret paper is built around
    "ssd": "outlier",  # disparity and features leave the ID clusters (Mahalanobis distance)
    # "noise" = uniform-noise images with plausible scene disparities. A near-constant grey image
    # is easy to reconstruct and mirror symmetric, so "outlier" defeats these two by construction
    # (measured: imgdec/mean AUROC 0.18 (minmax-mean 1.0), post/mean 0.0).
    "imgdec": "noise",  # noise cannot be reconstructed by a decoder that learnt scenes
    "post": "noise",  # the MDE's prediction of a noise image is not mirror consistent
}

# Detectors whose score is not built to rise on either outlier kind; their mechanics are tested
# elsewhere. Measured with the tiny configs (seed 0), AUROC vs ID validation, outlier / noise:
# - ts (test_vae_ts.py): the student's sigma is trained to predict its error on ID images only;
#   nothing makes it rise on unseen inputs (the paper's Table S2 puts TS at ~70 % AUROC).
#   sigma-mean 0.42 / 0.00, sigma-rel 0.25 / 0.00.
# - drop (test_wider.py): MC-dropout variance reflects the decoder's uncertainty about its
#   target, which nothing ties to these novelties; after 12 steps it is at chance.
#   mean 0.40 / 0.61, minmax-mean 0.83 / 0.32.
# - log (test_wider.py): the Laplacian b is learnt where the ID target is hard to predict and
#   is not trained on unseen inputs at all. mean 0.08 / 0.00, minmax-mean 0.00 / 0.78.
OUTLIER_NOT_BY_CONSTRUCTION = {"ts", "drop", "log"}


def test_every_detector_has_an_outlier_kind_or_a_reason():
    assert set(OUTLIER_KIND) | OUTLIER_NOT_BY_CONSTRUCTION == set(NAMES)
    assert not set(OUTLIER_KIND) & OUTLIER_NOT_BY_CONSTRUCTION


def test_registry_names_match_classes():
    assert set(BASELINES) <= set(DETECTORS)
    for name in NAMES:
        cls = get_detector(name)
        assert cls.name == name
        assert name == name.lower() and name.isidentifier()
        assert name in tiny_configs(), f"add a tiny config for {name} to the detector tests"


def test_unknown_detector_is_a_config_error():
    from dsdtool.core.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown detector 'nope'; choose one of i2i"):
        get_detector("nope")


@pytest.mark.parametrize("name", list(OUTLIER_KIND))
def test_outliers_it_is_built_for_score_higher(name, scored):
    kind = OUTLIER_KIND[name]
    val = scored(name, "val")
    out = scored(name, kind)
    for v in val:
        auroc = ood_metrics(val[v], out[v])["AUROC"]
        assert auroc >= 0.9, f"{name}/{v}: AUROC {auroc:.3f} of the {kind} outliers vs ID validation"
        assert np.median(out[v]) > np.median(val[v])


def test_loading_another_detector_folder_is_refused(fitted):
    from dsdtool.core.errors import CheckpointError

    with pytest.raises(CheckpointError, match="holds a 'vae' detector, not 'ssd'; pass --detector vae"):
        get_detector("ssd").load(fitted("vae"))
