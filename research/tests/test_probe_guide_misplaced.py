"""The misplaced-episodes probe's first-step comparison (research/probe_guide_misplaced.py --start):
a slow check, run by `make test-slow`."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from probe_guide_misplaced import _modes, cues, misplaced, start_posteriors, start_rows, training_episodes  # noqa: E402

from delip_pyro.data import collect_random, data_tensors  # noqa: E402
from delip_pyro.envs.doors import DoorsConfig  # noqa: E402
from delip_pyro.inference.guide import GuideConfig  # noqa: E402
from delip_pyro.inference.loading import build  # noqa: E402
from delip_pyro.inference.model import ModelConfig  # noqa: E402

pytestmark = pytest.mark.slow


def test_the_first_steps_posteriors_are_distributions_on_the_grid():
    """The exact p(s_1 | all) and the guide's q(s_1) each sum to 1 over the grid, one row per episode."""
    torch.manual_seed(0)
    data = collect_random(5, seed=2, n_steps=15)
    model, guide = build(ModelConfig(latent_dim=1), GuideConfig(start_components=3))
    obs, act, rew = data_tensors(data)
    around = guide.sample_states(obs, act, rew, mean=True)
    grid, exact, q = start_posteriors(model, guide, obs, act, rew, around, points=101)
    assert grid.shape == (101,) and exact.shape == q.shape == (5, 101)
    assert np.allclose(exact.sum(-1), 1, atol=1e-6) and np.allclose(q.sum(-1), 1, atol=1e-6)
    out = misplaced(model, guide, data, worst=2, part=2.0, points=101, start=True, env=DoorsConfig())
    assert 0 <= out["start_all"]["tv_median"] <= 1 and len(out["start_worst"]) == 2
    assert {"doors_visited", "opens_at_a_door", "goal_reward", "pushes_a_wall"} <= set(out["worst"][0])


def test_an_episodes_cues_are_the_doors_it_stands_at_and_what_it_meets():
    """A walk from 4 to 7 that opens at door 6 and is paid: one door visited, one opening there."""
    x = np.array([4.0, 5.0, 6.0, 6.0, 7.0])
    a = np.array([1, 1, 2, 1, 1])
    r = np.array([0.0, 0.0, 1.0, 0.0, 0.0])
    got = cues(x, a, r, DoorsConfig().doors, 1.0)
    assert got == {"doors_visited": [6.0], "opens_at_a_door": 1, "goal_reward": True, "pushes_a_wall": False}


def test_total_variation_and_modes_on_known_distributions():
    """Equal rows are 0 apart, disjoint ones 1, and a two-bump row has both of its modes."""
    grid = np.linspace(-5, 5, 101)
    bump = lambda c: np.exp(-0.5 * ((grid - c) / 0.3) ** 2)  # noqa: E731
    one, two = bump(-2.0) / bump(-2.0).sum(), (bump(-2.0) + bump(3.0)) / (2 * bump(-2.0).sum())
    far = bump(4.0) / bump(4.0).sum()
    every, rows = start_rows(grid, np.stack([one, one]), np.stack([one, far]), [0, 1])
    assert rows[0]["tv"] == pytest.approx(0.0, abs=1e-9) and rows[1]["tv"] == pytest.approx(1.0, abs=1e-3)
    assert every["tv_over_0_5"] == pytest.approx(0.5) and rows[1]["means_apart"] == pytest.approx(6.0, abs=0.05)
    assert [m[0] for m in _modes(grid, two)] == [-2.0, 3.0]


def test_the_training_episodes_are_the_benchmarks_less_the_held_out_tenth():
    """The first n of the split that delip train keeps for training, from the benchmark's collection."""
    env = DoorsConfig()
    got = training_episodes(3, 5, env, episodes=40)
    train, held = collect_random(40, seed=3, config=env).split(0.1, seed=3)
    assert got.n_episodes == 5 and np.array_equal(got.observations, train.observations[:5])
    assert not any(np.array_equal(got.observations[0], h) for h in held.observations)
