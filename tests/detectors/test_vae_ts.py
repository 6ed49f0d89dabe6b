"""Self-Oracle's VAE and the self-teaching student: scores and losses to their definitions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dsdtool.detectors.self_teaching import MU_EPS, TSDetector, self_teaching_loss, sigma_scores
from dsdtool.detectors.vae import VAEDetector, gamma_thresholds, resize_images
from dsdtool.scoring.maps import MapWriter
from tests._helpers.caches import open_cache


def test_vae_score_is_the_l2_reconstruction_error(fitted, caches):
    det = VAEDetector.load(fitted("vae"))
    assert det.cfg.kl_weight == 0.0 and det.fit_info["kl_weight"] == 0.0  # the reference: no KL
    cache = open_cache(caches["val"])
    s = det.score(cache)["l2"]
    x = resize_images(torch.from_numpy(cache.read("X0", [0, 1])), 16, 32)
    with torch.no_grad():
        recon = det.model.decode(det.model.encode(x)[0])
    np.testing.assert_allclose(s[:2], torch.linalg.vector_norm((x - recon).flatten(1), dim=1).numpy(), rtol=1e-5)
    th = list(det.fit_info["gamma_thresholds"].values())
    assert th == sorted(th) and th[0] > 0


def test_gamma_thresholds_of_a_gamma_sample():
    rng = np.random.default_rng(0)
    th = gamma_thresholds(rng.gamma(4.0, 2.0, 20000))
    assert abs(th["0.95"] - 15.51) < 0.4  # scipy.stats.gamma.ppf(0.95, 4, scale=2) = 15.507


def test_self_teaching_loss_is_minimal_at_sigma_equal_error():
    err = torch.full((1, 1, 2, 2), 0.2)
    target = torch.zeros_like(err)
    values = [self_teaching_loss(err, torch.full_like(err, np.log(s)), target).item() for s in (0.05, 0.1, 0.2, 0.4, 0.8)]
    assert int(np.argmin(values)) == 2
    assert values[2] == pytest.approx(1 + np.log(0.2), abs=1e-6)


def test_ts_maps_are_sigma(fitted, caches, tmp_path):
    cache = open_cache(caches["val"])
    det = TSDetector.load(fitted("ts"))
    s = det.score(cache, maps=MapWriter(tmp_path, cache.keys, n_png=1))["sigma-mean"]
    m = np.load(tmp_path / "sigma" / "000003.npy")
    assert m.shape == (64, 64) and (m > 0).all()
    assert abs(m.mean(dtype=np.float64) - s[3]) <= 2e-3 * s[3]


def test_sigma_scores_of_a_hand_built_student():
    """sigma-mean = mean sigma x scale; sigma-rel = mean sigma / max(mu, MU_EPS), the same with or without scale."""
    mu = torch.tensor([[[0.5, 0.25], [0.1, 0.0]], [[0.2, 0.2], [0.2, 0.2]]])
    sigma = torch.tensor([[[0.05, 0.05], [0.01, 0.002]], [[0.02, 0.04], [0.06, 0.08]]])
    s = sigma_scores(mu, sigma)
    # image 0: 0.05/0.5, 0.05/0.25, 0.01/0.1 and 0.002 / MU_EPS (mu = 0 floored); image 1: 0.1 .. 0.4
    want_rel = [(0.1 + 0.2 + 0.1 + 0.002 / MU_EPS) / 4, (0.1 + 0.2 + 0.3 + 0.4) / 4]
    np.testing.assert_allclose(s["sigma-rel"].numpy(), want_rel, rtol=1e-6)
    np.testing.assert_allclose(s["sigma-mean"].numpy(), [0.028, 0.05], rtol=1e-6)
    scaled = sigma_scores(mu, sigma, 10.0)  # a teacher that was divided by 10: sigma given back x 10
    np.testing.assert_allclose(scaled["sigma-mean"].numpy(), [0.28, 0.5], rtol=1e-6)
    np.testing.assert_allclose(scaled["sigma-rel"].numpy(), want_rel, rtol=1e-6)
    assert all(v.dtype == torch.float64 and v.shape == (2,) for v in (*s.values(), *scaled.values()))


def test_ts_sigma_rel_ignores_a_global_scale_of_the_students_output(fitted, caches, monkeypatch):
    """The student's mu and sigma both x c (a disparity that shrinks as a whole): sigma-mean x c, sigma-rel unchanged."""
    det = TSDetector.load(fitted("ts"))
    cache = open_cache(caches["val"])
    base = det.score(cache)
    assert set(base) == {"sigma-mean", "sigma-rel"}
    run, c = det._run, 0.5

    def shrunk(net, x):
        return {k: v * c if k[0] == "disp" else v + np.log(c) for k, v in run(net, x).items()}

    monkeypatch.setattr(det, "_run", shrunk)
    got = det.score(cache)
    np.testing.assert_allclose(got["sigma-mean"], c * base["sigma-mean"], rtol=1e-5)
    np.testing.assert_allclose(got["sigma-rel"], base["sigma-rel"], rtol=1e-5)
    with torch.no_grad():  # and sigma-rel is the mean of sigma / mu of the student's scale-0 outputs
        out = run(det.student, torch.from_numpy(cache.read("X0", [0, 1])))
    mu, sigma = out[("disp", 0)][:, 0].double(), torch.exp(out[("uncert", 0)][:, 0]).double()
    assert float(mu.min()) * c > MU_EPS  # no pixel floored: the scale-freedom above is exact
    np.testing.assert_allclose(base["sigma-rel"][:2], (sigma / mu).flatten(1).mean(1).numpy(), rtol=1e-5)


def test_step_clips_the_gradient_norm():
    """Parallel.step(clip_norm=c) rescales the gradients to norm c before the optimizer step."""
    from dsdtool.compute.parallel import Parallel

    w = torch.nn.Parameter(torch.tensor([3.0, 4.0]))
    opt = torch.optim.SGD([w], lr=1.0)
    Parallel().step((w * torch.tensor([30.0, 40.0])).sum(), opt, clip_norm=1.0)  # gradient (30, 40): norm 50
    np.testing.assert_allclose(w.detach().numpy(), [3.0 - 0.6, 4.0 - 0.8], rtol=1e-6)
    v = torch.nn.Parameter(torch.tensor([3.0, 4.0]))
    Parallel().step((v * torch.tensor([30.0, 40.0])).sum(), torch.optim.SGD([v], lr=1.0))  # 0: no clipping
    np.testing.assert_allclose(v.detach().numpy(), [-27.0, -36.0])


def test_ts_grad_clip_must_be_a_norm():
    from dsdtool.core.errors import ConfigError
    from dsdtool.detectors.self_teaching import TSConfig

    assert TSConfig().grad_clip == 0.0  # the reference: no clipping
    with pytest.raises(ConfigError, match="grad_clip"):
        TSConfig(grad_clip=-1.0)
