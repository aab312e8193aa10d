"""The first step's lottery probe (research/probe_start_draws.py): a slow check, run by `make test-slow`."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from probe_start_draws import _near_mass, _weights_and_starts, draws_by_start, summarise  # noqa: E402

from delip_pyro.data import collect_random, data_tensors  # noqa: E402
from delip_pyro.inference.guide import GuideConfig  # noqa: E402
from delip_pyro.inference.loading import build  # noqa: E402
from delip_pyro.inference.model import ModelConfig  # noqa: E402
from delip_pyro.posterior import log_marginal_likelihood  # noqa: E402

pytestmark = pytest.mark.slow


def test_the_mass_near_a_point_on_the_grid():
    grid = np.linspace(-5, 5, 101)
    exact = np.zeros((2, 101))
    exact[0, 30], exact[1, 70] = 1.0, 1.0  # all the mass at -2 and at +2
    at = np.array([[-2.5, -2.5], [2.0, 2.0]])  # [k = 2, B = 2]
    assert np.allclose(_near_mass(grid, exact, at, 1.0), [[1.0, 0.0], [0.0, 1.0]])


def test_the_draws_weights_are_the_posterior_modules_and_the_split_adds_up():
    """The probe's log weights are those log_marginal_likelihood draws (same seed, same order), and
    a summary's shares are fractions of the gap."""
    torch.manual_seed(0)
    data = collect_random(6, seed=1, n_steps=12)
    model, guide = build(ModelConfig(latent_dim=1), GuideConfig())
    obs, act, rew = data_tensors(data, "cpu", with_rewards=True)
    torch.manual_seed(4)
    log_w, s1 = _weights_and_starts(model, guide, obs, act, rew, 3)
    assert log_w.shape == s1.shape == (3, 6)
    lml = log_marginal_likelihood(model, guide, data, n_particles=3, seed=4)
    assert np.allclose(log_w.mean(0), lml["elbo"], atol=1e-3)
    r = draws_by_start(model, guide, obs, act, rew, 3, 4, 101, 1.0, 1e-3)
    out = summarise("m", r, 12, 2)
    assert out["draws"] == 3 and out["episodes"] == 6 and 0 <= out["stray_draws"] <= 1 and len(out["worst"]) == 2
