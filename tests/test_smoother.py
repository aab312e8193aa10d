"""The particle smoother (FFBSi) against the exact grid posterior: a 1-D known-good model, the same
model embedded in a 2-D latent, and the diagnostic that reports it for D > 1."""

import numpy as np
import pytest
import torch

from delip_pyro.data import collect_random, data_tensors
from delip_pyro.diagnostics.alignment import align
from delip_pyro.diagnostics.quality import DiagnosticConfig, evaluate_model, exact_state_means
from delip_pyro.inference.smoother import particle_smoother
from delip_pyro.inference.guide import DelipGuide, GuideConfig
from delip_pyro.inference.loading import build
from delip_pyro.inference.model import ModelConfig
from delip_pyro.planning.filtering import systematic_resample
from delip_pyro.testing import embed_in_first_coordinate, fit_reference_model


@pytest.fixture(scope="module")
def known_good():
    """A known-good 1-D model, held-out episodes and the model's exact posterior means and
    log-likelihood per step on a fine grid."""
    torch.manual_seed(0)
    data = collect_random(300, seed=0, n_steps=60)
    model, _ = build(ModelConfig(latent_dim=1, hidden_dim=32), GuideConfig(combiner_hidden=16))
    fit_reference_model(model, data)
    held = collect_random(60, seed=5, n_steps=60)
    obs, act, rew = data_tensors(held)
    exact, ll = exact_state_means(model, obs, act, rew, around=torch.zeros(1, 1, 1), n_grid=961)
    return model, held, exact, ll


def test_the_smoother_finds_the_exact_posterior_of_a_1d_model(known_good):
    model, held, exact, ll = known_good
    obs, act, rew = data_tensors(held)
    sm = particle_smoother(model, obs, act, rew, n_particles=512, n_paths=8, seed=0)
    assert sm.means.shape == exact.shape and sm.paths.shape == (60, 8, 60, 1) and sm.ess.shape == (60, 60)
    off = (sm.means - exact).abs().mean((1, 2))  # per episode; positions span +-15
    # most episodes on the exact posterior; the rest are modes of the model's own posterior that the
    # true position does not support and the filter lost (the smoother's docstring)
    assert float(off.median()) < 0.2 and float((off < 0.5).float().mean()) > 0.85
    assert abs(sm.log_likelihood_per_step() - ll) < 0.1
    assert align(sm.means.numpy(), held.positions).r2 > 0.9
    # the paths are draws from the posterior: their mean is near the Rao-Blackwellised means
    assert float((sm.paths.mean(1) - sm.means).abs().mean()) < 0.5
    again = particle_smoother(model, obs, act, rew, n_particles=512, n_paths=8, seed=0)
    assert torch.equal(again.means, sm.means)  # a seed gives the same answer


def test_a_2d_model_is_judged_by_the_smoother(known_good):
    # the known-good model in the first coordinate of a 2-D latent, the second a random walk no net
    # reads: its likelihood is the 1-D model's, and its posterior's first coordinate the 1-D one
    model, held, exact, ll = known_good
    big = embed_in_first_coordinate(model, 2)
    guide = DelipGuide(2, GuideConfig(combiner_hidden=16), big.config)  # untrained
    guide.bind_model(big)
    r = evaluate_model(big, guide, held, DiagnosticConfig(k_steps=(1,), iwae_particles=16, smoother_particles=512), seed=0)
    assert r["heldout_log_likelihood_per_step"] is None and r["elbo_gap_per_step"] is None and r["iwae_gap_per_step"] is None
    sm = r["smoother"]
    assert sm["episodes"] == 60 and sm["particles"] == 512
    assert r["alignment"]["smoother_r2_position_on_latent"] == sm["r2_position_on_latent"] > 0.9
    assert sm["r2_position_on_latent"] > sm["guide_r2_position_on_latent"] + 0.3
    assert sm["guide_r2_position_on_latent"] == pytest.approx(r["alignment"]["guide_r2_position_on_latent"])  # every episode smoothed
    assert r["smoother_log_likelihood_per_step"] == pytest.approx(ll, abs=0.1)
    assert r["heldout_elbo_per_step"] <= r["heldout_iwae_per_step"] <= ll + 0.05
    assert evaluate_model(big, guide, held, DiagnosticConfig(k_steps=(1,), iwae_particles=0, smoother_particles=0))["smoother"] is None


def test_the_embedded_model_is_the_1d_model_in_its_first_coordinate(known_good):
    model, *_ = known_good
    big = embed_in_first_coordinate(model, 3)
    s = torch.randn(50, 3) * 8
    a = torch.randint(0, 3, (50,))
    for name in ("observation_params",):
        for x, y in zip(getattr(big, name)(s), getattr(model, name)(s[:, :1])):
            torch.testing.assert_close(x, y)
    for x, y in zip(big.reward_params(s, a), model.reward_params(s[:, :1], a)):
        torch.testing.assert_close(x, y)
    loc, scale = big.transition_params(s, a)
    loc1, scale1 = model.transition_params(s[:, :1], a)
    torch.testing.assert_close(loc[:, :1], loc1)
    torch.testing.assert_close(scale[:, :1], scale1)
    torch.testing.assert_close(loc[:, 1:], s[:, 1:].clamp(-20, 20))  # the others stay where they are
    assert not any(p.requires_grad for p in big.parameters())
    with pytest.raises(ValueError, match="1-D model"):
        embed_in_first_coordinate(big, 2)


def test_batched_systematic_resampling_draws_each_row_by_its_weights():
    rng = np.random.default_rng(0)
    w = np.array([[0.5, 0.25, 0.25, 0.0], [0.0, 0.0, 0.0, 1.0], [0.1, 0.2, 0.3, 0.4]])
    idx = systematic_resample(w, 1000, rng)
    assert idx.shape == (3, 1000)
    counts = np.stack([np.bincount(row, minlength=4) for row in idx]) / 1000
    np.testing.assert_allclose(counts, w, atol=2e-3)  # systematic: each within one draw of n w
    one = systematic_resample(w[2], 1000, np.random.default_rng(4))  # the 1-D form is unchanged
    np.testing.assert_array_equal(one, systematic_resample(w[2][None], 1000, np.random.default_rng(4))[0])


def test_the_smoother_refuses_bad_settings(known_good):
    model, held, *_ = known_good
    obs, act, rew = data_tensors(held)
    with pytest.raises(ValueError, match="n_particles must be a positive integer"):
        particle_smoother(model, obs, act, rew, n_particles=0)
    with pytest.raises(ValueError, match="resample_threshold"):
        particle_smoother(model, obs, act, rew, resample_threshold=2.0)


def test_the_exact_likelihood_converges_with_the_grids_points(known_good):
    """The diagnostic's default grid (961 points) is within 0.01 nats per step of one twice as fine,
    where 241 points overstate the likelihood: a transition narrower than a cell is widened to it."""
    model, held, _, ll_961 = known_good
    obs, act, rew = data_tensors(held)
    ll = {n: exact_state_means(model, obs, act, rew, around=torch.zeros(1, 1, 1), n_grid=n)[1] for n in (241, 1921)}
    assert abs(ll_961 - ll[1921]) < 0.01
    assert ll[241] - ll[1921] > 3 * abs(ll_961 - ll[1921])
    assert DiagnosticConfig().exact_points == 961
    with pytest.raises(ValueError, match="exact_points must be an integer >= 3"):
        DiagnosticConfig(exact_points=1)
