"""The wider-benchmark detectors: imgdec (Hornauer et al. 2023), post, drop (MC dropout), log.

Their world (tests/_helpers/detectors.py, fixtures ``wider_world`` and ``wider_fitted``) has
caches written the way `dsdtool extract` writes them: X0, stem, X1..X4 and disp all come from
the session's saved (random, seed 0) Monodepth2, whose folder and sha256 the cache records.
Outliers: uniform-noise images (no scene at all), features and disparity from the same MDE.
The conformance suite (test_conformance.py) runs these detectors through fit, save, load and
score in this world and in the session caches'.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from dsdtool.cache.reader import FeatureCache
from dsdtool.cli import app
from dsdtool.core.errors import CacheError, CheckpointError, ConfigError
from dsdtool.detectors.flip_disagreement import PostConfig, PostDetector, flip_disagreement
from dsdtool.detectors.image_decoder import (
    ImgDecConfig,
    ImgDecDetector,
    aggregate_maps,
    resolve_mde,
)
from dsdtool.detectors.log_likelihood import (
    LogConfig,
    LogDetector,
    gt_disparity,
    masked_laplace_nll,
)
from dsdtool.detectors.mc_dropout import DropConfig, DropDetector
from dsdtool.detectors.self_teaching import self_teaching_loss
from dsdtool.metrics import ood_metrics
from dsdtool.models import DepthDecoder, Monodepth2, save_monodepth2
from dsdtool.models.imgdec import DropoutDepthDecoder
from dsdtool.scoring.maps import MapWriter
from tests._helpers.detectors import SKY_DISP, wider_configs

pytestmark = pytest.mark.slow  # seconds each: deselected by `make test-quick`

H, W = 64, 64  # the Monodepth2 decoder's reflection padding needs >= 2 px at H/32
WIDER = {"imgdec": ImgDecDetector, "post": PostDetector, "drop": DropDetector, "log": LogDetector}


# Post (a property of the MDE) and the image decoder (noise cannot be reconstructed from the
# features of a decoder that learnt scenes) separate noise images from scenes by construction.
# MC-dropout variance and the log-likelihood b are not built to rise on unseen inputs: at this
# scale drop's noise images score higher on average but overlap (AUROC 0.72-0.85 over seeds
# 0-2 after 9 steps, 0.83-0.99 after 30), and log's b comes out *lower* on noise (AUROC 0.0),
# so drop is checked on the median only and log on its mechanism (test_log_b_tracks_the_noise).
@pytest.mark.parametrize("name", ["imgdec", "post"])
def test_obvious_outlier_scores_higher(name, wider_fitted, wider_world):
    det = WIDER[name].load(wider_fitted(name))
    val = det.score(wider_world["caches"]["val"])
    noise = det.score(wider_world["caches"]["noise"])
    m = ood_metrics(val["mean"], noise["mean"])
    assert m["AUROC"] >= 0.95, m
    assert np.median(noise["mean"]) > np.median(val["mean"])


def test_drop_outliers_vary_more_on_average(wider_fitted, wider_world):
    det = DropDetector.load(wider_fitted("drop"))
    train = det.score(wider_world["caches"]["train"])["mean"]
    noise = det.score(wider_world["caches"]["noise"])["mean"]
    assert np.median(noise) > np.median(train)


def test_log_b_tracks_the_noise_of_its_target(wider_fitted, wider_world, tmp_path):
    # trained where the target is uniform noise on the sky and the MDE's own disparity on the
    # ground: the Laplacian likelihood makes b large where |mu - t| is large
    det = LogDetector.load(wider_fitted("log"))
    val = wider_world["caches"]["val"]
    det.score(val, maps=MapWriter(tmp_path, val.keys, n_png=0))
    index = pd.read_csv(tmp_path / "b" / "index.csv")
    sky = (wider_world["va_disp"] <= SKY_DISP)[:, 0]
    higher = [np.load(tmp_path / "b" / f)[sky[r]].mean() > np.load(tmp_path / "b" / f)[~sky[r]].mean()
              for r, f in zip(index["row"], index["file"], strict=True)]
    assert np.mean(higher) >= 0.9


# --- the image decoder -----------------------------------------------------------------------


def test_imgdec_map_is_the_channel_max_of_the_l1(wider_fitted, wider_world, tmp_path):
    det = ImgDecDetector.load(wider_fitted("imgdec"))
    val = wider_world["caches"]["val"]
    scores = det.score(val, maps=MapWriter(tmp_path, val.keys, n_png=2))
    x0 = torch.from_numpy(val.read("X0", slice(0, 2)))
    feats = [torch.from_numpy(val.read(k, slice(0, 2))) for k in ("stem", "X1", "X2", "X3", "X4")]
    with torch.no_grad():
        rgb = det.decoder(feats)[("disp", 0)]
    err = (x0 - rgb).abs().amax(1).numpy()
    m0 = np.load(tmp_path / "error" / "000000.npy")
    assert m0.shape == (H, W)
    np.testing.assert_allclose(m0, err[0], atol=1e-3)  # the map is stored as float16
    np.testing.assert_allclose(scores["mean"][:2], err.reshape(2, -1).mean(1), rtol=1e-5)
    lo, hi = err.reshape(2, -1).min(1), err.reshape(2, -1).max(1)
    np.testing.assert_allclose(scores["minmax-mean"][:2], ((err.reshape(2, -1) - lo[:, None]) / (hi - lo)[:, None]).mean(1), rtol=1e-5)
    assert len(list((tmp_path / "error").glob("*.png"))) == 2


def test_fit_is_deterministic_with_a_seed(wider_world):
    cfg = ImgDecConfig(epochs=1, batch_size=4, lr=1e-3, scales=(0,))
    small, val = wider_world["caches"]["train_nostem"], wider_world["caches"]["val_nostem"]
    a, b = (ImgDecDetector(cfg).fit(small, seed=0).score(val) for _ in range(2))
    c = ImgDecDetector(cfg).fit(small, seed=1).score(val)
    np.testing.assert_array_equal(a["mean"], b["mean"])
    assert not np.array_equal(a["mean"], c["mean"])


def test_stem_is_recomputed_from_x0_when_the_cache_lacks_it(wider_world, tmp_path):
    small = wider_world["caches"]["train_nostem"]
    det = ImgDecDetector(ImgDecConfig(epochs=1, batch_size=4, scales=(0,))).fit(small, seed=0)
    assert det.fit_info["stem"] == "image" and det.fit_info["mde"]["sha256"] == wider_world["mde"].sha256
    assert det.inputs() == ("X1", "X2", "X3", "X4", "X0")
    x = torch.from_numpy(small.read("X0", slice(0, 3)))
    with torch.no_grad():
        want = wider_world["net"].features(x)["stem"]
        np.testing.assert_allclose(det.stem_module(x).numpy(), want.numpy(), atol=1e-5)
    det.save(tmp_path / "m")
    again = ImgDecDetector.load(tmp_path / "m")  # the stem travels with the detector: no MDE needed
    np.testing.assert_array_equal(again.score(wider_world["caches"]["val"])["mean"], det.score(wider_world["caches"]["val"])["mean"])


def test_stem_from_the_cache_is_refused_on_a_cache_without_it(wider_fitted, wider_world):
    det = ImgDecDetector.load(wider_fitted("imgdec"))
    assert det.fit_info["stem"] == "cache"
    with pytest.raises(CacheError, match=r"val_nostem.h5: has no layer stem .*re-extract with --layers including stem"):
        det.score(wider_world["caches"]["val_nostem"])
    with pytest.raises(CacheError, match=r"has no layer stem .*--opt stem=image"):
        ImgDecDetector(ImgDecConfig(stem="cache")).fit(wider_world["caches"]["train_nostem"])


# --- post ------------------------------------------------------------------------------------


def test_post_is_the_flip_disagreement_of_the_mde(wider_fitted, wider_world):
    det = PostDetector.load(wider_fitted("post"))
    assert det.fit_info["mde"]["sha256"] == wider_world["mde"].sha256
    val = wider_world["caches"]["val"]
    x = torch.from_numpy(val.read("X0", slice(None)))
    net = wider_world["net"]
    with torch.no_grad():
        d = net(x)[("disp", 0)][:, 0]
        d_flip = torch.flip(net(torch.flip(x, dims=[3]))[("disp", 0)][:, 0], dims=[2])
    want = (d - d_flip).abs().flatten(1).mean(1).double().numpy()
    np.testing.assert_allclose(det.score(val)["mean"], want, rtol=1e-4)


def test_post_map_of_the_mirrored_image_is_the_mirrored_map(wider_world):
    x = torch.from_numpy(wider_world["caches"]["val"].read("X0", slice(0, 4)))
    u, u_flip = flip_disagreement(wider_world["mde"], x), flip_disagreement(wider_world["mde"], torch.flip(x, dims=[3]))
    np.testing.assert_allclose(torch.flip(u_flip, dims=[2]).numpy(), u.numpy(), atol=1e-6)


def test_post_finds_its_mde_or_says_how(wider_fitted, wider_world, tmp_path):
    c = wider_world["caches"]
    with pytest.raises(CheckpointError, match=r"no_model.h5: records no MDE path .*--opt mde=PATH"):
        PostDetector().fit(c["no_model"])
    det = PostDetector(PostConfig(mde=str(wider_world["mde_dir"]))).fit(c["no_model"])  # --opt mde=PATH
    assert det.fit_info["mde"]["sha256"] == wider_world["mde"].sha256
    with pytest.raises(CheckpointError, match=r"nowhere: the depth network named by --opt mde is not found"):
        PostDetector(PostConfig(mde=str(tmp_path / "nowhere"))).fit(c["train"])
    torch.manual_seed(1)
    other = save_monodepth2(Monodepth2(18), tmp_path / "other", height=H, width=W, use_stereo=False)
    with pytest.raises(CacheError, match=r"train.h5: extracted with MDE weights .* pass the weights that made the cache"):
        PostDetector(PostConfig(mde=str(other))).fit(c["train"])
    loaded = PostDetector.load(wider_fitted("post")).with_options({"mde": str(other)})
    with pytest.raises(CacheError, match="extracted with MDE weights"):
        loaded.score(c["val"])


# --- drop ------------------------------------------------------------------------------------


def test_drop_variance_is_over_independent_passes_and_batch_free(wider_fitted, wider_world):
    det = DropDetector.load(wider_fitted("drop"))
    val = wider_world["caches"]["val"]
    s16, s5 = det.score(val, batch_size=16), det.score(val, batch_size=5)
    np.testing.assert_allclose(s5["mean"], s16["mean"], rtol=1e-5)  # masks depend on (seed, row) only
    assert not np.allclose(det.score(val, seed=1)["mean"], s16["mean"])
    # recompute row 0 pass by pass with the same per-row generator
    feats = [torch.from_numpy(val.read(k, slice(0, 1))) for k in ("stem", "X1", "X2", "X3", "X4")]
    dec = det.decoder.eval()
    dec.mask_generators = [torch.Generator().manual_seed(0 * 1_000_003 + 0)]
    with torch.no_grad():
        passes = torch.stack([dec(feats)[("disp", 0)][0, 0] for _ in range(det.cfg.passes)])
    dec.mask_generators = None
    assert not torch.equal(passes[0], passes[1])
    np.testing.assert_allclose(s16["mean"][0], passes.var(0, unbiased=True).mean().item(), rtol=1e-5)
    det.with_options({"passes": 6})
    assert not np.allclose(det.score(val)["mean"], s16["mean"])


def test_dropout_decoder_keeps_the_released_layout_and_drops_channels():
    torch.manual_seed(0)
    ch = [64, 64, 128, 256, 512]
    dec, plain = DropoutDepthDecoder(ch), DepthDecoder(ch)
    assert {k: tuple(v.shape) for k, v in dec.state_dict().items()} == {k: tuple(v.shape) for k, v in plain.state_dict().items()}
    plain.load_state_dict(dec.state_dict())
    out = torch.ones(2, 100, 4, 4)
    dec.mask_generators = [torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)]
    y = dec._dropout(None, None, out)
    assert torch.equal(y[0], y[1])  # same generator, same mask
    kept = (y[0, :, 0, 0] > 0).float().mean().item()
    assert 0.6 < kept < 0.95 and torch.allclose(y[y > 0], torch.tensor(1 / 0.8))
    with pytest.raises(ValueError, match="2 mask generators for a batch of 3"):
        dec._dropout(None, None, torch.ones(3, 4, 2, 2))
    with pytest.raises(ValueError, match="dropout p"):
        DropoutDepthDecoder(ch, p=1.0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="masks drawn on a CUDA generator need a GPU; none here")
def test_dropout_masks_are_drawn_on_the_device_deterministic_per_seed():
    dec = DropoutDepthDecoder([64, 64, 128, 256, 512]).cuda()
    out = torch.ones(2, 100, 4, 4, device="cuda")

    def masks(seeds):
        dec.mask_generators = [torch.Generator(device="cuda").manual_seed(s) for s in seeds]
        return dec._dropout(None, None, out)

    y = masks([3, 4])
    assert y.device.type == "cuda"
    assert torch.equal(y, masks([3, 4])) and not torch.equal(y[0], y[1])
    assert torch.equal(masks([4, 3])[0], y[1])  # a row's mask is its generator's, whatever the batch


def test_drop_fit_from_the_mde_decoder(wider_world):
    # lr ~ 0: the fitted decoder is the MDE's depth decoder (Adam moves weights by ~lr per step)
    det = DropDetector(DropConfig(epochs=1, batch_size=4, lr=1e-12, init="mde", scales=(0,))).fit(wider_world["caches"]["train_nostem"])
    assert det.fit_info["mde"]["sha256"] == wider_world["mde"].sha256
    for key in [("upconv", 4, 0), ("upconv", 0, 1), ("dispconv", 0)]:
        mine, theirs = det.decoder.conv(*key).state_dict(), wider_world["net"].depth.conv(*key).state_dict()
        for k in theirs:
            torch.testing.assert_close(mine[k], theirs[k], atol=1e-9, rtol=0)


def test_init_from_the_mde_copies_its_decoder(wider_world):
    det = LogDetector(LogConfig(epochs=1, init="mde"))
    dec = det._new_decoder([64, 64, 128, 256, 512])
    det._init_from_mde(dec, wider_world["mde"])
    val = wider_world["caches"]["val"]
    feats = [torch.from_numpy(val.read(k, slice(0, 2))) for k in ("stem", "X1", "X2", "X3", "X4")]
    with torch.no_grad():
        np.testing.assert_allclose(dec(feats)[("disp", 0)].numpy(), wider_world["net"].depth(feats)[("disp", 0)].numpy(), atol=1e-6)


# --- log -------------------------------------------------------------------------------------


def test_laplace_losses_agree_and_gt_targets_are_masked():
    g = torch.Generator().manual_seed(0)
    mu, lb, t = torch.rand(2, 1, 4, 4, generator=g), torch.randn(2, 1, 4, 4, generator=g), torch.rand(2, 1, 4, 4, generator=g)
    ones = torch.ones_like(t, dtype=torch.bool)
    torch.testing.assert_close(masked_laplace_nll(mu, lb, t, ones), self_teaching_loss(mu, lb, t))
    gt = torch.tensor([[[[0.0, 0.1, 10.0, 1000.0]]]])
    target, valid = gt_disparity(gt)
    assert valid.tolist() == [[[[False, True, True, True]]]]
    np.testing.assert_allclose(target[valid].numpy(), [1.0, (0.1 - 0.01) / (10 - 0.01), 0.0], atol=1e-6)
    half = valid.clone()
    half[..., 2:] = False
    nll = masked_laplace_nll(torch.zeros_like(gt), torch.zeros_like(gt), target, half)
    assert nll.item() == pytest.approx(1.0)  # only the 0.1 m pixel (target 1) counts


def test_log_on_ground_truth_and_its_refusal(wider_world):
    det = LogDetector(LogConfig(epochs=1, batch_size=4, target="gt_depth", scales=(0,))).fit(wider_world["caches"]["gt"])
    assert "gt_depth" in det.fit_inputs() and np.isfinite(det.score(wider_world["caches"]["val"])["mean"]).all()
    with pytest.raises(CacheError, match=r"train.h5: has no ground truth .*use target=disp"):
        LogDetector(LogConfig(target="gt_depth")).fit(wider_world["caches"]["train"])


# --- shared: aggregation, refusals, configs ----------------------------------------------------


def test_aggregations_by_hand():
    m = torch.tensor([[[0.0, 1.0], [2.0, 5.0]], [[3.0, 3.0], [3.0, 3.0]]])
    out = aggregate_maps(m, ("mean", "minmax-mean"))
    np.testing.assert_allclose(out["mean"], [2.0, 3.0])
    np.testing.assert_allclose(out["minmax-mean"], [0.4, 0.0])  # (0 + .2 + .4 + 1) / 4; constant map -> 0
    with pytest.raises(ValueError, match="unknown aggregation"):
        aggregate_maps(m, ("p95",))


@pytest.mark.parametrize("name", list(WIDER))
def test_caches_of_another_resolution_or_mde_are_refused(name, wider_fitted, wider_world):
    det = WIDER[name].load(wider_fitted(name))
    c = wider_world["caches"]
    with pytest.raises(CacheError, match=r"wide.h5: resolution 64x128, but .* was fit on 64x64"):
        det.score(c["wide"])
    with pytest.raises(CacheError, match=r"other.h5: extracted with monodepth2 weights efefefefefef"):
        det.score(c["other_mde"])


@pytest.mark.parametrize("name", ["imgdec", "drop", "log"])
def test_a_cache_without_a_needed_layer_is_refused(name, wider_fitted, wider_world):
    with pytest.raises(CacheError, match=r"no_x1.h5: has no layer X1 .*re-extract with --layers including 1"):
        WIDER[name].load(wider_fitted(name)).score(wider_world["caches"]["no_x1"])
    with pytest.raises(CacheError, match=r"no_x1.h5: has no layer X1"):
        WIDER[name](wider_configs()[name]).fit(wider_world["caches"]["no_x1"])


def test_resolve_mde_checks_resolution(wider_world, tmp_path):
    torch.manual_seed(0)
    wide = save_monodepth2(Monodepth2(18), tmp_path / "wide", height=64, width=128, use_stereo=False)
    cache = FeatureCache.open(wider_world["caches"]["no_model"].path)
    cache.attrs = {**cache.attrs, "model_sha256": ""}  # a cache without a sha: only the resolution is checkable
    with pytest.raises(CacheError, match=r"resolution 64x64, but the MDE .*wide takes 64x128"):
        resolve_mde(str(wide), cache)


def test_configs_refuse_bad_values():
    with pytest.raises(ConfigError, match="passes: a variance needs at least 2"):
        DropConfig(passes=1)
    with pytest.raises(ConfigError, match=r"p: expected a dropout probability in \(0, 1\)"):
        DropConfig(p=0.0)
    with pytest.raises(ConfigError, match="scales: must include 0"):
        ImgDecConfig(scales=(1, 2))
    with pytest.raises(ConfigError, match="aggregations: expected some of mean, minmax-mean"):
        PostConfig(aggregations=("median",))
    with pytest.raises(ConfigError, match="target: expected one of disp, gt_depth"):
        LogConfig(target="depth")
    with pytest.raises(ConfigError, match="stem: expected one of auto, cache, image"):
        LogConfig(stem="x0")


# --- the CLI: `dsdtool fit|score NAME` (and the baselines aliases) --------------------------------------------


def test_cli_fit_and_score(wider_world, tmp_path):
    runner = CliRunner()
    c = wider_world["caches"]
    out, scores = tmp_path / "post", tmp_path / "scores.csv"
    r = runner.invoke(app, ["baselines", "fit", "post", "--cache", str(c["no_model"].path), "--out", str(out),
                                "--opt", f"mde={wider_world['mde_dir']}", "--quiet"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["baselines", "score", "post", "--model", str(out), "--cache", str(c["val"].path),
                                "--out", str(scores), "--quiet"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["baselines", "fit", "log", "--cache", str(c["train"].path), "--out", str(tmp_path / "log"),
                                "--epochs", "1", "--opt", "scales=0", "--quiet"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["baselines", "score", "log", "--model", str(tmp_path / "log"), "--cache",
                                str(c["val"].path), "--out", str(scores), "--maps", str(tmp_path / "maps"), "--quiet"])
    assert r.exit_code == 0, r.output
    df = pd.read_csv(scores)
    assert sorted(set(zip(df["detector"], df["variant"], strict=True))) == [
        ("log", "mean"), ("log", "minmax-mean"), ("post", "mean")]
    assert df.groupby("detector").size().to_dict() == {"log": 2 * 12, "post": 12}
    assert (tmp_path / "maps" / "b" / "index.csv").is_file()
    # extract's default layers have no stem: recomputed from X0; the ID validation cache gives thresholds
    r = runner.invoke(app, ["baselines", "fit", "imgdec", "--cache", str(c["train_nostem"].path), "--val-cache",
                                str(c["val_nostem"].path), "--out", str(tmp_path / "img"), "--epochs", "1",
                                "--opt", "scales=0", "--quiet"])
    assert r.exit_code == 0, r.output
    th = json.loads((tmp_path / "img" / "thresholds.json").read_text())
    assert {t["variant"] for t in th["thresholds"]} == {"mean", "minmax-mean"}


def test_cli_errors_are_one_line(wider_world, wider_fitted, tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["baselines", "score", "drop", "--model", str(wider_fitted("drop")), "--cache",
                                str(wider_world["caches"]["wide"].path), "--out", str(tmp_path / "s.csv"), "--quiet"])
    assert r.exit_code == 2
    msg = r.output.strip()
    assert "\n" not in msg and "wide.h5: resolution 64x128" in msg
    r = runner.invoke(app, ["baselines", "fit", "drop", "--cache", str(wider_world["caches"]["train"].path), "--out",
                                str(tmp_path / "d"), "--opt", "passes=1", "--quiet"])
    assert r.exit_code == 2 and "passes: a variance needs at least 2" in r.output
