"""ArviZ posterior exploration: InferenceData layout, netCDF round trip, marginal likelihoods."""

import numpy as np
import pyro
import pytest
import torch
from pyro.infer import Trace_ELBO

from delip_pyro.data import collect_random, roll_out
from delip_pyro.inference.guide import GuideConfig
from delip_pyro.inference.loading import build
from delip_pyro.inference.model import ModelConfig
from delip_pyro.posterior import (
    band_coverage,
    exact_inference_data,
    load_inference_data,
    log_marginal_likelihood,
    plot_belief,
    plot_latent_path,
    plot_predicted_signals,
    posterior_inference_data,
    predictive_spread,
    save_inference_data,
)


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    model, guide = build(ModelConfig(latent_dim=2), GuideConfig())
    data = collect_random(5, seed=1, n_steps=None)
    return model, guide, data


def test_inference_data_groups_dims_and_shapes(setup):
    model, guide, data = setup
    idata = posterior_inference_data(model, guide, data, episodes=[0, 2, 3], n_draws=7, n_chains=2, seed=0)
    assert set(idata.groups()) == {"posterior", "posterior_predictive", "observed_data", "constant_data"}
    lp = idata.posterior["latent_path"]
    assert lp.dims == ("chain", "draw", "episode", "time", "latent") and lp.shape == (2, 7, 3, 100, 2)
    po = idata.posterior_predictive["observations"]
    assert po.dims == ("chain", "draw", "episode", "time", "signal") and po.shape == (2, 7, 3, 100, 3)
    assert list(po["signal"].values) == ["left", "right", "door"]
    assert idata.posterior_predictive["rewards"].dims == ("chain", "draw", "episode", "time")
    np.testing.assert_array_equal(idata.observed_data["observations"].values, data.observations[[0, 2, 3]])
    np.testing.assert_array_equal(idata.constant_data["positions"].values, data.positions[[0, 2, 3]])
    assert list(idata.posterior["episode"].values) == [0, 2, 3]
    # draws differ from each other, and the same seed gives the same draws
    assert lp.values[0, 0].std() > 0 and not np.allclose(lp.values[0, 0], lp.values[0, 1])
    again = posterior_inference_data(model, guide, data, episodes=[0, 2, 3], n_draws=7, n_chains=2, seed=0)
    np.testing.assert_array_equal(again.posterior["latent_path"].values, lp.values)


def test_reward_free_data_has_no_reward_groups(setup):
    _, _, data = setup
    model, guide = build(ModelConfig(), GuideConfig(reward_input=False))
    idata = posterior_inference_data(model, guide, data.without_rewards(), n_draws=3)
    assert "rewards" not in idata.posterior_predictive and "rewards" not in idata.observed_data


def test_netcdf_round_trip_and_no_silent_overwrite(setup, tmp_path):
    model, guide, data = setup
    idata = posterior_inference_data(model, guide, data, n_draws=4)
    path = save_inference_data(idata, tmp_path / "post.nc")
    back = load_inference_data(path)
    for group in ("posterior", "posterior_predictive", "observed_data", "constant_data"):
        for name, var in getattr(idata, group).data_vars.items():
            np.testing.assert_array_equal(getattr(back, group)[name].values, var.values)
    with pytest.raises(FileExistsError, match="already exists"):
        save_inference_data(idata, path)
    (tmp_path / "bad.nc").write_text("not netcdf")
    with pytest.raises(ValueError, match="bad.nc: not a readable InferenceData"):
        load_inference_data(tmp_path / "bad.nc")


def test_single_particle_estimate_is_pyros_elbo(setup):
    """With one particle, the per-episode log weights sum to minus Pyro's Trace_ELBO loss."""
    model, guide, data = setup
    out = log_marginal_likelihood(model, guide, data, n_particles=1, seed=3)
    obs = torch.as_tensor(data.observations)
    act = torch.as_tensor(data.actions)
    rew = torch.as_tensor(data.rewards)
    torch.manual_seed(3)
    pyro.clear_param_store()
    with torch.no_grad():
        loss = Trace_ELBO().loss(model.model, guide.guide, obs, act, rew)
    assert out["elbo"].sum() == pytest.approx(-loss, rel=1e-5)
    np.testing.assert_allclose(out["iwae"], out["elbo"])


def test_more_particles_tighten_the_bound(setup):
    model, guide, data = setup
    out = log_marginal_likelihood(model, guide, data, n_particles=32, seed=0)
    assert out["elbo"].shape == (5,) and np.all(out["gap"] > 0)


def test_plots_draw(setup):
    import matplotlib

    matplotlib.use("Agg")
    model, guide, data = setup
    idata = posterior_inference_data(model, guide, data, n_draws=10)
    ax = plot_latent_path(idata, 1)
    assert len(ax.lines) == 2 and len(ax.collections) == 1
    axes = plot_predicted_signals(idata, 0)
    assert len(axes) == 4
    pos = np.random.default_rng(0).normal(size=(20, 50))
    ax = plot_belief(pos, np.ones_like(pos) / 50, true_positions=np.zeros(20))
    assert ax.images[0].get_array().shape == (60, 20)
    with pytest.raises(ValueError, match="must both be"):
        plot_belief(pos, np.ones(3))


def test_the_posterior_concentrates_on_the_true_position_on_an_easy_trajectory():
    """A known-good model (true dynamics, nets regressed on positions) and a guide trained against it
    by the sleep phase; robots that start in front of the goal door see it at once, so the posterior
    must sit on the true (aligned) path with a spread far below the prior's 2.5."""
    from delip_pyro.data import data_tensors
    from delip_pyro.envs import DoorsConfig
    from delip_pyro.inference.objectives import fit_guide
    from delip_pyro.posterior import aligned_positions
    from delip_pyro.testing import fit_reference_model

    torch.manual_seed(0)
    env = DoorsConfig(init_mean=6.0, init_std=2.5)
    data = collect_random(300, seed=0, config=env, n_steps=20)
    model, guide = build(ModelConfig(latent_dim=1, hidden_dim=32), GuideConfig())
    fit_reference_model(model, data, steps=800)
    losses = fit_guide(model, guide, data_tensors(data)[1], steps=2000)
    # the sleep phase improves the guide's fit to the model's own paths (by 0.1 nats per step with the
    # model's move, whose steps are the model's transition from the start; by over 1 with the guide's own)
    assert np.mean(losses[-100:]) < np.mean(losses[:10]) - 0.05
    easy = roll_out([6.0, 6.0], np.random.default_rng(1).integers(0, 3, size=(2, 20)), seed=1, config=env)
    idata = posterior_inference_data(model, guide, easy, n_draws=200, seed=0)
    s = idata.posterior["latent_path"].values[..., 0]  # [chain, draw, episode, time]
    truth = easy.positions
    assert np.abs(s.mean((0, 1)) - truth).mean(axis=1).max() < 1.0
    assert s.std((0, 1)).max() < 1.0  # every step of both paths, against the prior's 2.5
    aligned = aligned_positions(idata)  # the same through the diagnostic's affine alignment
    assert np.abs(aligned.mean((0, 1)) - truth).mean() < 1.0


def _synthetic_idata(draw_sd: float, observed_sd: float, seed: int = 0):
    """Posterior draws of a path about a centre that is itself off the truth by N(0, 1), and signals
    drawn about a mean with sd 0.1 while the observed ones are off it by ``observed_sd``."""
    import arviz as az

    rng = np.random.default_rng(seed)
    E, T, S = 40, 30, 400
    truth = rng.uniform(-10, 10, size=(E, T))
    centre = truth + rng.normal(size=(E, T))
    path = centre + draw_sd * rng.normal(size=(1, S, E, T))
    mean = rng.normal(size=(E, T, 3))
    return az.from_dict(
        posterior={"latent_path": path[..., None]},
        posterior_predictive={"observations": mean + 0.1 * rng.normal(size=(1, S, E, T, 3))},
        observed_data={"observations": mean + observed_sd * rng.normal(size=(E, T, 3))},
        constant_data={"positions": truth},
        coords={"signal": ["left", "right", "door"]},
        dims={"latent_path": ["episode", "time", "latent"], "observations": ["episode", "time", "signal"],
              "positions": ["episode", "time"]},
    )


def test_band_coverage_is_nominal_for_a_calibrated_posterior_and_low_for_an_overconfident_one():
    calibrated = band_coverage(_synthetic_idata(draw_sd=1.0, observed_sd=0.1), hdi_prob=0.9)
    assert 0.86 < calibrated["coverage"] < 0.94
    assert len(calibrated["coverage_per_episode"]) == 40
    assert 3.0 < calibrated["median_width"] < 3.6  # 2 x 1.645 sd
    overconfident = band_coverage(_synthetic_idata(draw_sd=0.3, observed_sd=0.1), hdi_prob=0.9)
    assert overconfident["coverage"] < 0.5
    assert overconfident["median_width"] < 1.2
    with pytest.raises(ValueError, match="hdi_prob"):
        band_coverage(_synthetic_idata(1.0, 0.1), hdi_prob=1.5)


def test_the_band_is_aligned_by_the_median_fit_so_misplaced_episodes_do_not_tilt_it():
    """A posterior that puts a quarter of its episodes a door's spacing (7) off, as on a layout of
    look-alike doors: least squares tilts the map for every episode, the median fit keeps the
    identity, and the band holds the others' true positions."""
    import arviz as az

    from delip_pyro.posterior import position_map

    rng = np.random.default_rng(0)
    E, T, S = 40, 30, 200
    truth = rng.uniform(-10, 10, size=(E, T))
    centre = truth + 7.0 * (np.arange(E) % 4 == 0)[:, None] * np.sign(-truth)
    idata = az.from_dict(posterior={"latent_path": (centre + 0.3 * rng.normal(size=(1, S, E, T)))[..., None]},
                         constant_data={"positions": truth},
                         dims={"latent_path": ["episode", "time", "latent"], "positions": ["episode", "time"]})
    coef, _ = position_map(idata)
    assert coef == pytest.approx([1.0, 0.0], abs=0.03)
    assert abs(position_map(idata, fit="mean")[0][0] - 1.0) > 0.1
    median, mean = band_coverage(idata), band_coverage(idata, fit="mean")
    assert median["alignment_fit"] == "median" and mean["alignment_fit"] == "mean"
    placed = np.arange(E) % 4 != 0
    assert np.mean(np.asarray(median["coverage_per_episode"])[placed]) > 0.85
    assert median["coverage"] > mean["coverage"] + 0.2
    with pytest.raises(ValueError, match="alignment fit"):
        band_coverage(idata, fit="mode")


def test_predictive_spread_matches_when_the_data_are_as_spread_as_the_draws():
    same = predictive_spread(_synthetic_idata(draw_sd=1.0, observed_sd=0.1))
    assert set(same) == {"left", "right", "door"}
    for predicted, observed in same.values():
        assert predicted == pytest.approx(0.1, rel=0.05) and observed == pytest.approx(0.1, rel=0.1)
    wide = predictive_spread(_synthetic_idata(draw_sd=1.0, observed_sd=0.2))
    assert all(observed > 1.8 * predicted for predicted, observed in wide.values())


def test_the_posterior_summaries_read_a_guides_inference_data(setup):
    model, guide, data = setup
    idata = posterior_inference_data(model, guide, data, n_draws=20, seed=0)
    cover = band_coverage(idata)
    assert 0.0 <= cover["coverage"] <= 1.0 and len(cover["coverage_per_episode"]) == data.n_episodes
    spread = predictive_spread(idata)
    assert set(spread) == {"left", "right", "door", "reward"}
    assert all(p > 0 and o > 0 for p, o in spread.values())


def test_exact_inference_data_draws_the_models_exact_posterior():
    """Its paths' mean is the exact smoothed mean (forward-backward), within Monte Carlo error, and
    the guide's summaries read it."""
    from delip_pyro.data import data_tensors
    from delip_pyro.diagnostics.quality import exact_state_means

    torch.manual_seed(0)
    model, _ = build(ModelConfig(latent_dim=1), GuideConfig())
    data = collect_random(4, seed=2, n_steps=30)
    idata = exact_inference_data(model, data, n_draws=400, points=241, seed=1)
    s = idata.posterior["latent_path"].values  # [1, 400, 4, 30, 1]
    assert s.shape == (1, 400, 4, 30, 1) and idata.constant_data["positions"].shape == (4, 30)
    obs, act, rew = data_tensors(data)
    means, _ = exact_state_means(model, obs, act, rew, torch.as_tensor(s[0].reshape(-1, 1)), n_grid=241)
    sd = s.std(axis=(0, 1))[..., 0]
    err = np.abs(s.mean(axis=(0, 1))[..., 0] - means[..., 0].numpy())
    assert (err < 4 * sd / np.sqrt(400) + 0.05).mean() > 0.97
    again = exact_inference_data(model, data, n_draws=400, points=241, seed=1)
    assert np.array_equal(again.posterior["latent_path"].values, s)
    assert 0.0 <= band_coverage(idata)["coverage"] <= 1.0
    with pytest.raises(ValueError, match="1-D latent"):
        exact_inference_data(build(ModelConfig(latent_dim=2), GuideConfig())[0], data)
