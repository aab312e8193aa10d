"""Simulators: the compiled doors step against the numpy core, keys, the learned simulator."""

import subprocess
import sys

import numpy as np
import numba as nb
import pytest
import torch

from delip_pyro.envs import DoorsConfig, DoorsPOMDP
from delip_pyro.planning.learned_simulator import FittedModel, LearnedSimulator, LearnedSimulatorConfig
from delip_pyro.planning.simulator import OracleSimulator, Simulator, signal_reward_keys
from delip_pyro.testing import DoorsReferenceModel


@nb.njit
def _run_steps(step, params, states, actions, with_key, rng):
    n = states.shape[0]
    out = np.empty_like(states)
    keys = np.empty(n, dtype=np.int64)
    rewards = np.empty(n)
    for i in range(n):
        keys[i], rewards[i] = step(params, states[i], actions[i], out[i], with_key, rng)
    return out, keys, rewards


def _compiled_steps(sim, states, actions, with_key=True, seed=0):
    comp = sim.compiled()
    s = np.asarray(states, dtype=np.float64).reshape(len(states), comp.state_dim)
    return _run_steps(comp.step, comp.params, s, np.asarray(actions, dtype=np.int64), with_key,
                      np.random.default_rng(seed))


def test_compiled_doors_step_matches_the_numpy_core_without_noise():
    config = DoorsConfig(motion_noise=0.0, obs_noise=1e-9)
    sim, pomdp = OracleSimulator(config), DoorsPOMDP(config)
    x = np.repeat(np.linspace(-15, 15, 301), 3)
    a = np.tile([0, 1, 2], 301)
    nxt, keys, r = _compiled_steps(sim, x, a)
    np.testing.assert_array_equal(r, pomdp.reward(x, a))
    np.testing.assert_allclose(nxt[:, 0], pomdp.transition(x, a, np.random.default_rng(0)))
    np.testing.assert_array_equal(keys, signal_reward_keys(pomdp.signal_means(nxt[:, 0]), r))
    assert (r == 1).any() and (r == -1).any()


def test_compiled_doors_step_noise_matches_the_numpy_core():
    config = DoorsConfig(obs_noise=0.5, motion_noise=0.3)
    sim = OracleSimulator(config)
    n = 40000
    x = np.full(n, 6.0)  # at a door: door signal on, walls off
    a = np.ones(n, dtype=np.int64)
    nxt, keys, r = _compiled_steps(sim, x, a)
    _, obs, r_np = sim.step(x, a, np.random.default_rng(1))
    np_keys = sim.observation_key(obs, r_np)
    assert abs(nxt[:, 0].mean() - 7.0) < 0.01 and abs(nxt[:, 0].std() - 0.3) < 0.01
    for k in np.union1d(keys, np_keys):
        assert abs((keys == k).mean() - (np_keys == k).mean()) < 0.012
    _, no_keys, _ = _compiled_steps(sim, x[:10], a[:10], with_key=False)
    assert (no_keys == -1).all()


def test_signal_reward_keys():
    obs = np.array([[0.9, 0.1, 0.2], [0.1, 0.1, 0.8], [0.1, 0.1, 0.8], [0.6, 0.7, 0.6]])
    keys = signal_reward_keys(obs, np.array([0.0, 0.0, 1.0, -1.0]))
    assert keys.tolist() == [1 * 3 + 1, 4 * 3 + 1, 4 * 3 + 2, 7 * 3 + 0]


def test_oracle_likelihood_conditions_on_reward():
    sim = OracleSimulator()
    x = np.array([6.0, -6.0])  # the goal door and a wrong one: same observation
    a = np.array([2, 2])
    o = np.array([0.0, 0.0, 1.0])
    ll_hit = sim.log_likelihood(x, a, x, o, 1.0)
    ll_miss = sim.log_likelihood(x, a, x, o, 0.0)
    assert np.isfinite(ll_hit[0]) and ll_hit[1] == -np.inf
    assert ll_miss[0] == -np.inf and np.isfinite(ll_miss[1])
    assert isinstance(sim, Simulator)


def test_reference_model_is_a_fitted_model_and_matches_the_true_env():
    model = DoorsReferenceModel()
    assert isinstance(model, FittedModel)
    sim = LearnedSimulator(model)
    rng = np.random.default_rng(0)
    x = np.linspace(-14.5, 14.5, 59)[:, None]
    for a in range(3):
        acts = np.full(len(x), a)
        nxt, obs, r = sim.step(x, acts, rng)
        pomdp = DoorsPOMDP()
        np.testing.assert_allclose(r, pomdp.reward(x[:, 0], acts), atol=0.3)
        np.testing.assert_allclose(nxt[:, 0], np.clip(x[:, 0] + [-1, 1, 0][a], -15, 15), atol=0.5)
        assert obs.shape == (len(x), 3)
    _, none, _ = sim.step(x, np.zeros(len(x), dtype=int), rng, observe=False)
    assert none is None


def test_learned_likelihood_prefers_the_true_state():
    sim = LearnedSimulator(DoorsReferenceModel())
    s = np.array([[6.0], [-6.0], [0.0]])
    a = np.full(3, 2)
    ll = sim.log_likelihood(s, a, s, np.array([0.0, 0.0, 1.0]), 1.0)
    assert ll[0] > ll[1] + 50 and ll[0] > ll[2] + 50
    assert sim.initial_log_likelihood(s, np.array([0.0, 0.0, 1.0])).argmin() == 2


def test_tabulated_step_agrees_with_the_networks():
    sim = LearnedSimulator(DoorsReferenceModel(), LearnedSimulatorConfig(grid_size=3000))
    x = np.array([-9.5, 0.3, 5.4, 6.4, 11.6, 14.5])  # no step ends within 4 noise std of a window edge
    for a in range(3):
        acts = np.full(len(x), a)
        nxt, keys, r = _compiled_steps(sim, np.repeat(x, 200), np.repeat(acts, 200))
        nxt_np, obs_np, r_np = sim.step(np.repeat(x, 200)[:, None], np.repeat(acts, 200), np.random.default_rng(2))
        np.testing.assert_allclose(nxt[:, 0].reshape(6, 200).mean(1), nxt_np[:, 0].reshape(6, 200).mean(1), atol=0.05)
        np.testing.assert_allclose(r.reshape(6, 200).mean(1), r_np.reshape(6, 200).mean(1), atol=0.02)
        np.testing.assert_array_equal(np.sort(keys.reshape(6, 200), 1)[:, 100],
                                      np.sort(sim.observation_key(obs_np, r_np).reshape(6, 200), 1)[:, 100])
    lo, hi = sim.grid["low"][0], sim.grid["high"][0]
    assert lo < -15 and hi > 15


def test_expected_rewards_in_rollouts_only():
    sim = LearnedSimulator(DoorsReferenceModel(), LearnedSimulatorConfig(expected_rewards=True))
    x = np.full((50, 1), 6.0)
    a = np.full(50, 2)
    _, _, r_roll = sim.step(x, a, np.random.default_rng(0), observe=False)
    _, _, r_tree = sim.step(x, a, np.random.default_rng(0), observe=True)
    assert (r_roll == 1.0).all() and r_tree.std() > 0
    _, _, r_c = _compiled_steps(sim, x, a, with_key=False)
    assert (r_c == 1.0).all()


def test_tabulation_refused_for_a_huge_latent():
    class Wide(DoorsReferenceModel):
        latent_dim = 8

        def prior_params(self):
            return torch.zeros(8), torch.ones(8)

        def transition_params(self, s, a):
            return s, torch.full_like(s, 0.1)

    with pytest.warns(RuntimeWarning, match="too large to tabulate"):
        assert LearnedSimulator(Wide(), LearnedSimulatorConfig(max_cells=10_000)).compiled() is None


def test_planning_modules_do_not_import_pyro():
    code = ("import sys, delip_pyro.planning.simulator, delip_pyro.planning.learned_simulator, delip_pyro.planning.filtering, "
            "delip_pyro.planning, delip_pyro.planning.agents, delip_pyro.evaluation; "
            "sys.exit(1 if any(m == 'pyro' or m.startswith('pyro.') for m in sys.modules) else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
