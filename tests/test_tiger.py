"""The shipped Tiger example against the classic definition (Kaelbling, Littman and Cassandra 1998),
the episode loop that scores it, and scripts/plan_tiger.py."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from delip_pyro.planning import POMCPConfig
from delip_pyro.planning.agents import POMCPAgent, RandomAgent
from delip_pyro.planning.examples.tiger import (HEAR_LEFT, HEAR_RIGHT, LISTEN, OPEN_LEFT, OPEN_RIGHT, TIGER_LEFT,
                                                TIGER_RIGHT, Tiger, run_episodes)
from delip_pyro.planning.filtering import FilterConfig
from delip_pyro.planning.simulator import Simulator

ROOT = Path(__file__).resolve().parents[1]

# the classic problem, written out by hand: T[a][s][s'], O[a][s'][o], R[s][a]
CLASSIC_T = {LISTEN: [[1.0, 0.0], [0.0, 1.0]], OPEN_LEFT: [[0.5, 0.5], [0.5, 0.5]], OPEN_RIGHT: [[0.5, 0.5], [0.5, 0.5]]}
CLASSIC_O = {LISTEN: [[0.85, 0.15], [0.15, 0.85]], OPEN_LEFT: [[0.5, 0.5], [0.5, 0.5]],
             OPEN_RIGHT: [[0.5, 0.5], [0.5, 0.5]]}
CLASSIC_R = {TIGER_LEFT: {LISTEN: -1.0, OPEN_LEFT: -100.0, OPEN_RIGHT: 10.0},
             TIGER_RIGHT: {LISTEN: -1.0, OPEN_LEFT: 10.0, OPEN_RIGHT: -100.0}}


def test_the_tables_are_the_classic_problem():
    tiger = Tiger()
    assert isinstance(tiger, Simulator) and tiger.n_actions == 3 and not hasattr(tiger, "compiled")
    for a in (LISTEN, OPEN_LEFT, OPEN_RIGHT):
        np.testing.assert_array_equal(tiger.transition_probs()[a], CLASSIC_T[a])
        np.testing.assert_allclose(tiger.observation_probs()[a], CLASSIC_O[a])
        for s in (TIGER_LEFT, TIGER_RIGHT):
            assert tiger.rewards()[s, a] == CLASSIC_R[s][a]


@pytest.mark.parametrize("a", [LISTEN, OPEN_LEFT, OPEN_RIGHT])
@pytest.mark.parametrize("s", [TIGER_LEFT, TIGER_RIGHT])
def test_step_samples_the_classic_transition_observation_and_reward(s, a):
    tiger, n = Tiger(), 40_000
    s2, o, r = tiger.step(np.full(n, s), np.full(n, a), np.random.default_rng(10 * s + a))
    assert s2.shape == o.shape == r.shape == (n,)
    np.testing.assert_array_equal(r, CLASSIC_R[s][a])
    se = 0.5 / np.sqrt(n)  # the largest standard error of a frequency
    for s_next in (TIGER_LEFT, TIGER_RIGHT):
        assert abs(np.mean(s2 == s_next) - CLASSIC_T[a][s][s_next]) < 5 * se
        at = s2 == s_next
        if at.sum() > 1000:  # P(o | s', a)
            assert abs(np.mean(o[at] == HEAR_LEFT) - CLASSIC_O[a][s_next][HEAR_LEFT]) < 5 * 0.5 / np.sqrt(at.sum())
    s2b, none, rb = tiger.step(np.full(n, s), np.full(n, a), np.random.default_rng(0), observe=False)
    assert none is None and (rb == r).all() and s2b.shape == (n,)


def test_likelihoods_and_keys():
    tiger = Tiger()
    s, a, s2 = np.array([0, 0, 1, 1, 0]), np.array([LISTEN, LISTEN, LISTEN, OPEN_LEFT, OPEN_RIGHT]), np.array([0, 0, 1, 0, 1])
    ll = tiger.log_likelihood(s, a, s2, HEAR_LEFT, -1.0)
    np.testing.assert_allclose(ll[:3], np.log([0.85, 0.85, 0.15]))
    assert np.isneginf(ll[3:]).all()  # an opening never earns -1
    ll = tiger.log_likelihood(s, np.full(5, OPEN_RIGHT), s2, HEAR_RIGHT, 10.0)
    np.testing.assert_allclose(ll[s == TIGER_LEFT], np.log(0.5))
    assert np.isneginf(ll[s == TIGER_RIGHT]).all()
    np.testing.assert_array_equal(tiger.initial_log_likelihood(s, None), 0.0)
    keys = tiger.observation_key(np.array([HEAR_LEFT, HEAR_RIGHT]), np.array([-1.0, 10.0]))
    assert keys.dtype == np.int64 and keys.tolist() == [HEAR_LEFT, HEAR_RIGHT]
    assert tiger.observation_key(np.array([HEAR_RIGHT])[None], np.array([-1.0]))[0] == HEAR_RIGHT  # the agent's call


class _Always:
    name = "always"

    def __init__(self, action):
        self.action, self.seen = action, []

    def reset(self, observation, rng):
        pass

    def act(self):
        return self.action

    def observe(self, action, observation, reward):
        self.seen.append((action, observation, reward))


def test_run_episodes_scores_the_discounted_return_and_repeats_its_episodes():
    listener = _Always(LISTEN)
    res = run_episodes(listener, episodes=3, seed=0, steps=30, discount=0.95)
    assert res["mean_discounted_return"] == pytest.approx(-(1 - 0.95**30) / 0.05)
    assert res["mean_return"] == -30 and res["stderr_discounted_return"] == 0.0
    again = _Always(LISTEN)
    run_episodes(again, episodes=3, seed=0)
    assert again.seen == listener.seen  # the same episodes: the same tiger and what is heard
    opener = run_episodes(_Always(OPEN_LEFT), episodes=200, seed=1, steps=1)
    assert opener["mean_return"] == pytest.approx(-45.0, abs=12.0)  # half the time the tiger


def test_pomcp_plans_tiger_through_the_generic_path():
    agent = POMCPAgent(Tiger(), POMCPConfig(simulations=500, max_depth=3, c=110.0), FilterConfig(n_particles=200))
    res = run_episodes(agent, episodes=4, seed=0, steps=10)
    rand = run_episodes(RandomAgent(3), episodes=4, seed=0, steps=10)
    assert agent.planner.backend == "python" and np.isfinite(res["seconds_per_step"])
    assert rand["mean_discounted_return"] < -150  # openings at random lose 45 on average
    assert res["mean_discounted_return"] > rand["mean_discounted_return"] + 100


def test_the_script_prints_the_discounted_return():
    cmd = [sys.executable, str(ROOT / "scripts" / "plan_tiger.py"), "--episodes", "2", "--steps", "5",
           "--simulations", "200"]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    assert "python path" in out and out.strip().splitlines()[-1].startswith("discounted return: ")
