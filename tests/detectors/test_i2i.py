"""The paper's I2I detector: fog detection, determinism, test modes, maps, schedule, shapes."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from dsdtool.detectors.i2i import (
    I2IConfig,
    I2IDetector,
    aggregate,
    aggregate_on_device,
    linear_decay,
)
from dsdtool.metrics import ood_metrics
from dsdtool.models.pix2pix import I2IGenerator, auto_num_downs
from dsdtool.scoring.maps import MapWriter
from tests._helpers.caches import open_cache


def test_fogged_inputs_score_higher(fitted, caches):
    det = I2IDetector.load(fitted("i2i"))  # X3, a few epochs on 48 clear scenes
    clear = det.score(open_cache(caches["test_clear"]))
    fogged = det.score(open_cache(caches["test_fog"]))
    m = ood_metrics(clear["X3-mean"], fogged["X3-mean"])
    assert m["AUROC"] >= 0.8, m
    assert set(clear) == {"X3-mean", "X3-median", "X3-p95"}


def _micro(seed: int, caches):
    cfg = I2IConfig(layer="X2", epochs=1, decay_epochs=0, batch_size=8, ngf=8, ndf=8, adapter_channels=8)
    return I2IDetector(cfg).fit(open_cache(caches["small"]), seed=seed).score(open_cache(caches["val"]))


def test_fit_is_deterministic_with_a_seed_on_cpu(caches):
    a, b, c = _micro(0, caches), _micro(0, caches), _micro(1, caches)
    np.testing.assert_array_equal(a["X2-mean"], b["X2-mean"])
    assert not np.array_equal(a["X2-mean"], c["X2-mean"])


def test_pix2pix_test_mode_is_deterministic_and_batch_statistics(fitted, caches):
    val = open_cache(caches["val"])
    det = I2IDetector.load(fitted("i2i"))
    ev = det.score(val)["X3-mean"]
    det.with_options({"test_mode": "pix2pix"})
    p1, p2 = det.score(val)["X3-mean"], det.score(val)["X3-mean"]
    np.testing.assert_array_equal(p1, p2)
    assert not np.allclose(p1, ev)
    # eval mode does not depend on the batch an image is scored in
    e4 = I2IDetector.load(fitted("i2i")).score(val, batch_size=4)["X3-mean"]
    np.testing.assert_allclose(e4, ev, rtol=1e-5, atol=1e-7)


def test_maps_are_the_per_pixel_error(fitted, caches, tmp_path):
    cache = open_cache(caches["val"])
    det = I2IDetector.load(fitted("i2i"))
    scores = det.score(cache, maps=MapWriter(tmp_path, cache.keys, n_png=3))
    folder = tmp_path / "X3"
    index = pd.read_csv(folder / "index.csv")
    assert list(index["key"]) == cache.keys
    assert len(list(folder.glob("*.png"))) == 3
    m0 = np.load(folder / index["file"][0])
    assert m0.dtype == np.float16 and m0.shape == (64, 64)
    assert m0.mean(dtype=np.float64) == pytest.approx(scores["X3-mean"][0], rel=2e-3)
    pred = det.predict(torch.from_numpy(cache.read("X3", [0])))[0, 0].numpy()
    np.testing.assert_allclose(m0, np.abs(cache.read("disp", 0)[0] - pred), atol=1e-3)
    # the I2I disparity itself is kept beside the map, for the example strips
    p0 = np.load(folder / index["pred"][0])
    assert p0.dtype == np.float16 and p0.shape == (64, 64)
    np.testing.assert_allclose(p0, pred, atol=1e-3)


def test_target_is_the_disparity_scaled_to_the_pix2pix_range(caches):
    from dsdtool.detectors.i2i import disp_scale_of

    train = open_cache(caches["small"])
    d = train.read("disp", np.arange(train.n))
    s = disp_scale_of(train)
    assert s == pytest.approx(float(np.percentile(d, 99.9)), rel=1e-6)
    cfg = I2IConfig(layer="X2", epochs=1, decay_epochs=0, batch_size=8, ngf=8, ndf=8, adapter_channels=8)
    auto = I2IDetector(cfg).fit(train, seed=0)
    assert auto.disp_scale == pytest.approx(s)
    x = torch.from_numpy(train.read("X2", [0, 1]))
    assert float(auto.predict(x).max()) <= s * (1 + 1e-6)  # predictions come back in disparity units
    none = I2IDetector(I2IConfig(**{**cfg.__dict__, "disp_scale": "none"})).fit(train, seed=0)
    assert none.disp_scale == 1.0
    with pytest.raises(Exception, match="disp_scale"):
        I2IConfig(disp_scale="max")


def test_linear_decay_is_pix2pix_linear_policy():
    f = linear_decay(200, 100)
    assert [f(e) for e in (0, 50, 99)] == [1.0, 1.0, 1.0]
    assert f(100) == pytest.approx(1 - 1 / 101)
    assert f(199) == pytest.approx(1 - 100 / 101)
    assert linear_decay(5, 0)(4) == 1.0


def test_aggregations():
    err = np.array([[0.0, 1.0, 2.0, 3.0], [1.0, 1.0, 1.0, 5.0]])
    a = aggregate(err, ("mean", "median", "p95"))
    np.testing.assert_allclose(a["mean"], [1.5, 2.0])
    np.testing.assert_allclose(a["median"], [1.5, 1.0])
    np.testing.assert_allclose(a["p95"], np.percentile(err, 95, axis=1))


@pytest.mark.parametrize("n", [1, 2, 7, 20, 96 * 320 + 1])
def test_aggregations_on_the_device_equal_numpy(n):
    # odd and even pixel counts, a row of ties, a row holding a NaN: numpy's median, percentile
    # ('linear') and their dtypes, from the tensor (scoring copies only these (b,) values)
    rng = np.random.default_rng(n)
    err = (rng.random((4, n)) * np.array([[1e-3], [1.0], [40.0], [1.0]])).astype(np.float32)
    err[3, : n // 2] = 0.25
    nan_row = err[[0]].copy()
    nan_row[0, n // 3] = np.nan
    err = np.concatenate([err, nan_row])
    want = aggregate(err, ("mean", "median", "p95"))
    got = aggregate_on_device(torch.from_numpy(err), ("p95", "mean", "median"))
    assert list(got) == ["p95", "mean", "median"]
    for a in want:
        assert got[a].dtype == want[a].dtype, a
    np.testing.assert_array_equal(got["median"], want["median"])
    np.testing.assert_array_equal(got["p95"], want["p95"])
    np.testing.assert_allclose(got["mean"], want["mean"], rtol=1e-12)
    assert np.isnan(got["mean"][-1]) and np.isnan(got["median"][-1]) and np.isnan(got["p95"][-1])


@pytest.mark.parametrize("hw,expected", [((192, 640), 6), ((96, 320), 5), ((64, 64), 5), ((512, 512), 8), ((4, 4), 2)])
def test_auto_num_downs(hw, expected):
    assert auto_num_downs(*hw) == expected


@pytest.mark.parametrize("in_shape,out_hw", [((3, 40, 72), (40, 72)), ((256, 3, 5), (40, 72)), ((512, 2, 6), (72, 200))])
def test_generator_any_input_to_target_size(in_shape, out_hw):
    torch.manual_seed(0)
    g = I2IGenerator(in_shape[0], in_shape[1:], out_hw, ngf=4, adapter_channels=4).eval()
    y = g(torch.randn(2, *in_shape))
    assert y.shape == (2, 1, *out_hw)
    assert y.abs().max() <= 1.0
    assert g.adapter.identity == (in_shape == (3, *out_hw))


@pytest.mark.parametrize("n", [1, 2, 7, 20, 96 * 320 + 1])
def test_the_monitors_exported_aggregation_equals_numpy(n):
    # the monitor's head (a sort, which the ONNX exporters take) and scoring's kthvalue share one
    # percentile and median: the same values as numpy's, bit for bit on CPU
    from dsdtool.monitor.heads import pixel_aggregate

    rng = np.random.default_rng(n)
    err = (rng.random((3, n)) * np.array([[1e-3], [1.0], [40.0]])).astype(np.float32)
    err[2, : n // 2] = 0.25
    want = aggregate(err, ("mean", "median", "p95"))
    for how in ("median", "p95"):
        got = pixel_aggregate(torch.from_numpy(err).reshape(3, 1, n), how).numpy().astype(np.float32)
        np.testing.assert_array_equal(got, want[how])
    np.testing.assert_allclose(pixel_aggregate(torch.from_numpy(err), "mean").numpy(), want["mean"], rtol=1e-12)
