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
    load_inference_data,
    log_marginal_likelihood,
    plot_belief,
    plot_latent_path,
    plot_predicted_signals,
    posterior_inference_data,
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
