"""Every registered detector on the taps of depth networks other than Monodepth2 (issue 27).

Two worlds, each extracted once per module with `dsdtool extract`'s library function from the
in-memory ``memtest`` dataset:

- ``vit``: a tiny transformers Depth Anything (tests/_helpers/networks.py ``tiny_depth_anything``)
  at 56x84: all four taps (32, 4, 6), stride 1/14; prediction = relative inverse depth;
- ``tokens``: the ``py:`` token network (``PLUGIN``, factory ``tokens``, taps ``blocks.0..3``) at
  48x72: (B, 1 + N, 8) tokens become (8, 6, 9) maps; prediction read as metric depth.

Each detector (its tiny config, tests/_helpers/detectors.py) goes fit -> score -> save -> load ->
score (-> maps): finite scores, one per sample, the same after the round trip, maps at the image
size. Then what the design states: the decoders' tap pyramid (Monodepth2's taps untouched), no
stem skip, the target scale and where it is used, and the one-line refusals.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from dsdtool.cache.extract import ExtractConfig, extract
from dsdtool.cache.reader import FeatureCache
from dsdtool.cache.spec import CacheSpec
from dsdtool.cache.writer import CacheWriter
from dsdtool.core.errors import CacheError, ConfigError
from dsdtool.data.base import DatasetRef
from dsdtool.detectors import DETECTORS, get_detector
from dsdtool.detectors.i2i import disp_scale_of
from dsdtool.detectors.image_decoder import (
    FEATURES,
    ImgDecConfig,
    ImgDecDetector,
    decoder_pyramid,
    target_scale_of,
)
from dsdtool.detectors.log_likelihood import LogConfig, LogDetector
from dsdtool.detectors.mc_dropout import DropConfig, DropDetector
from dsdtool.detectors.self_teaching import student_size
from dsdtool.scoring.maps import MAP_INDEX, MapWriter, map_folders
from tests._helpers import datasets as mem_dataset
from tests._helpers.datasets import make_root
from tests._helpers.detectors import tiny_configs
from tests._helpers.networks import PLUGIN, TAPS, tiny_depth_anything

WORLDS = ("vit", "tokens")
SIGMOID_HEADS = ("drop", "log", "ts")  # fit the cached prediction with a sigmoid: need a scale
DECODERS = ("imgdec", "drop", "log")
world_param = pytest.mark.parametrize("world", WORLDS, indirect=True)


@pytest.fixture(scope="module", autouse=True)
def _registered():
    mem_dataset.register()


def _extract(tmp, name: str, seed: int, n: int, **mde) -> FeatureCache:
    root = make_root(tmp / f"data_{name}", n, seed=seed)
    path = extract(ExtractConfig(data=DatasetRef.parse("memtest", root, None, []), out=tmp / f"cache_{name}",
                                 batch_size=8, **mde), quiet=True)
    return FeatureCache.open(path)


@pytest.fixture(scope="module")
def vit_world(tmp_path_factory):
    pytest.importorskip("transformers")
    tmp = tmp_path_factory.mktemp("vit")
    tiny_depth_anything(seed=2).save_pretrained(tmp / "da")
    mde = {"mde": tmp / "da", "mde_size": "56x84"}
    return {"train": _extract(tmp, "train", 1, 8, **mde), "test": _extract(tmp, "test", 2, 4, **mde),
            "family": "transformers", "kind": "relative_inverse_depth", "hw": (56, 84), "tap": (32, 4, 6)}


@pytest.fixture(scope="module")
def tokens_world(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tokens")
    module = tmp / "tokennet.py"
    module.write_text(PLUGIN)
    mde = {"mde": f"py:{module}:tokens", "taps": TAPS, "mde_size": "48x72", "mde_output": "depth"}
    return {"train": _extract(tmp, "train", 1, 8, **mde), "test": _extract(tmp, "test", 2, 4, **mde),
            "family": "py", "kind": "metric_depth", "hw": (48, 72), "tap": (8, 6, 9)}


@pytest.fixture(scope="module")
def world(request):
    return request.getfixturevalue(f"{request.param}_world")


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """(world, detector name) -> the folder of that detector fitted on the world's train cache,
    and its scores on the test cache before it was saved (fitted once per module)."""
    done: dict = {}

    def get(w: dict, name: str):
        key = (w["family"], name)
        if key not in done:
            det = get_detector(name)(tiny_configs()[name][0]).fit(w["train"], seed=0)
            before = det.score(w["test"], batch_size=3)
            folder = tmp_path_factory.mktemp(f"{w['family']}_{name}")
            det.save(folder)
            done[key] = folder, before
        return done[key]

    return get


@world_param
def test_the_worlds_hold_taps_no_resnet_has(world):
    for c in (world["train"], world["test"]):
        assert c.attrs["mde_family"] == world["family"] and c.attrs["mde_output_kind"] == world["kind"]
        assert (c.height, c.width) == world["hw"] and "stem" not in c.layers
        assert {c.shape(k) for k in FEATURES} == {world["tap"]}  # all four at one stride


@world_param
@pytest.mark.parametrize("name", list(DETECTORS))
def test_fit_save_load_score_and_maps(world, name, fitted, tmp_path):
    folder, before = fitted(world, name)
    test = world["test"]
    det = get_detector(name).load(folder)
    assert det.fit_info["mde_family"] == world["family"]
    after = det.score(test, batch_size=3)
    assert after and set(after) == set(before)
    for v in after:
        assert after[v].shape == (test.n,) and np.isfinite(after[v]).all(), v
        np.testing.assert_array_equal(after[v], before[v])  # the saved state is the whole detector
    if not det.has_maps:
        return
    with_maps = det.score(test, batch_size=3, maps=MapWriter(tmp_path, test.keys, n_png=0, detector=name))
    for v in after:
        np.testing.assert_array_equal(with_maps[v], after[v])
    found = map_folders(tmp_path)
    assert found
    for sub in found:
        index = pd.read_csv(sub / MAP_INDEX)
        assert sorted(index["row"]) == list(range(test.n))
        for f in index["file"]:
            m = np.load(sub / f)
            assert m.shape == world["hw"] and np.isfinite(m).all(), (sub.name, f, m.shape)


@world_param
@pytest.mark.parametrize("name", DECODERS)
def test_decoders_read_resampled_taps_and_no_stem(world, name, fitted):
    det = get_detector(name).load(fitted(world, name)[0])
    h, w = world["hw"]
    arch = det.fit_info["arch"]
    assert det.fit_info["stem"] == "none" and arch["num_ch_enc"] == [0, *(world["tap"][0],) * 4]
    sizes = decoder_pyramid(h, w)
    want = {k: [list(world["tap"][1:]), list(sizes[k])] for k in FEATURES if world["tap"][1:] != sizes[k]}
    assert "X4" in want and arch["resampled"] == want  # a tap already at its pyramid size is not listed
    assert det.inputs() == (("X1", "X2", "X3", "X4", "X0") if name == "imgdec" else FEATURES)
    batch = {k: torch.from_numpy(world["test"].read(k, np.arange(2))) for k in det.inputs()}
    feats = det.features(batch)
    assert [tuple(f.shape[1:]) for f in feats] == [(0, *sizes["stem"]), *((world["tap"][0], *sizes[k]) for k in FEATURES)]
    out = det._decode(det.decoder, feats)
    assert tuple(out[(("disp" if name != "log" else "uncert"), 0)].shape[-2:]) == (h, w)


def test_decoder_pyramid_and_monodepth2_taps_untouched():
    assert decoder_pyramid(56, 84) == {"stem": (32, 48), "X1": (16, 24), "X2": (8, 12), "X3": (4, 6), "X4": (2, 3)}
    md2 = decoder_pyramid(64, 96)
    assert md2 == {"stem": (32, 48), "X1": (16, 24), "X2": (8, 12), "X3": (4, 6), "X4": (2, 3)}
    # Monodepth2's taps (strides 2..32) reach the decoder as the very same tensors
    det = ImgDecDetector(ImgDecConfig())
    det.fit_info = {"height": 64, "width": 96, "stem": "cache"}
    chans = {"stem": 64, "X1": 64, "X2": 128, "X3": 256, "X4": 512}
    batch = {k: torch.randn(2, chans[k], *md2[k]) for k in chans}
    assert all(a is batch[k] for a, k in zip(det.features(batch), ("stem", *FEATURES), strict=True))
    out = {("disp", 0): torch.randn(2, 3, 64, 96), ("disp", 1): torch.randn(2, 3, 32, 48)}
    got = det._decode(lambda feats: out, [])
    assert all(got[k] is out[k] for k in out)


def test_student_size():
    assert student_size(56, 84) == (64, 96) and student_size(48, 72) == (64, 96)
    assert student_size(64, 64) == (64, 64) and student_size(224, 448) == (224, 448) and student_size(100, 70) == (128, 96)


@world_param
@pytest.mark.parametrize("name", SIGMOID_HEADS)
def test_targets_of_other_output_kinds_are_scaled_and_the_scale_is_kept(world, name, fitted):
    folder, _ = fitted(world, name)
    det = get_detector(name).load(folder)
    s = det.fit_info["target_scale"]
    assert s == pytest.approx(disp_scale_of(world["train"])) and s > 0
    if name == "ts":
        assert det.fit_info["student_size"] == list(student_size(*world["hw"]))
    # score-time maps are in the prediction's units: the saved scale multiplies them
    base = det.score(world["test"], batch_size=3)
    det.fit_info["target_scale"] = 2 * s
    doubled = det.score(world["test"], batch_size=3)
    power = 2 if name == "drop" else 1  # a variance scales with s^2
    for v in base:
        if v in ("minmax-mean", "sigma-rel"):  # scale-free variants (docs/detectors.md, "The unit trap")
            np.testing.assert_allclose(doubled[v], base[v], rtol=1e-6)
        else:
            np.testing.assert_allclose(doubled[v], base[v] * 2 ** power, rtol=1e-6)


def test_monodepth2_caches_get_no_scale_and_stem_none_is_a_choice(mde, tmp_path):
    md2 = _extract(tmp_path, "md2", 3, 2, mde=mde["dir"])
    assert md2.attrs["mde_output_kind"] == "disparity" and target_scale_of(md2) is None
    det = DropDetector(DropConfig(epochs=1, batch_size=2, passes=2, stem="none")).fit(md2)
    assert "target_scale" not in det.fit_info and "resampled" not in det.fit_info["arch"]
    assert det.fit_info["stem"] == "none" and det.fit_info["arch"]["num_ch_enc"] == [0, 64, 128, 256, 512]
    assert np.isfinite(det.score(md2)["mean"]).all()


@world_param
def test_refusals_name_the_option_and_the_network(world):
    train, fam = world["train"], world["family"]
    cases = [(ImgDecDetector(ImgDecConfig(stem="image", epochs=1)), rf"stem=image: .*{fam} network; use stem=auto or stem=none"),
             (DropDetector(DropConfig(init="mde", epochs=1)), rf"init=mde: .*{fam} network; use init=random"),
             (LogDetector(LogConfig(init="mde", epochs=1)), rf"init=mde: .*{fam} network; use init=random")]
    for det, msg in cases:
        with pytest.raises(ConfigError, match=msg) as err:
            det.fit(train)
        assert str(train.path) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(CacheError, match=r"has no layer stem .*--opt stem=none"):
        ImgDecDetector(ImgDecConfig(stem="cache", epochs=1)).fit(train)


def test_a_tap_that_is_not_a_map_is_refused_by_name_and_shape(tmp_path):
    n, h, w = 2, 32, 32
    shapes = {"X0": (3, h, w), "X1": (4, 6), "X2": (4, 2, 2), "X3": (4, 2, 2), "X4": (4, 1, 1)}
    spec = CacheSpec(dataset="synth", split="odd", model="py:x:y", model_sha256="ab" * 32, height=h, width=w,
                     layer_shapes=shapes, has_gt=False, row_start=0, row_stop=n, n_total=n)
    wr = CacheWriter.open(tmp_path / "odd.h5", spec, [f"odd/{i}" for i in range(n)])
    rng = np.random.default_rng(0)
    arrays = {k: rng.random((n, *s)).astype(np.float32) for k, s in shapes.items()}
    arrays.update(disp=rng.random((n, 1, h, w)).astype(np.float32), native_hw=np.tile(np.int32([[h, w]]), (n, 1)),
                  K=np.tile(np.eye(3), (n, 1, 1)))
    wr.append(arrays)
    cache = FeatureCache.open(wr.finalize())
    wr.close()
    assert target_scale_of(cache) is None  # a cache without mde_output_kind: written before issue 27, Monodepth2
    with pytest.raises(CacheError, match=r"odd.h5: tap X1 has shape \(4, 6\); the decoder reads \(C, h, w\) maps"):
        DropDetector(DropConfig(epochs=1, batch_size=2)).fit(cache)
