"""Agents and the evaluation loop: near-optimal Oracle with a known state, determinism, resume."""

import numpy as np
import pytest

from delip_pyro.envs import DoorsConfig, DoorsPOMDP, RobotDoorsEnv
from delip_pyro.evaluation import evaluate_agent, run_episode
from delip_pyro.planning import POMCPConfig
from delip_pyro.planning.agents import Agent, DELIPAgent, OracleAgent, POMCPAgent, RandomAgent
from delip_pyro.planning.filtering import FilterConfig
from delip_pyro.testing import DoorsReferenceModel

SHORT = DoorsConfig(horizon=25)
SMALL = POMCPConfig(simulations=300)
FEW = FilterConfig(n_particles=200)


class _KnownStart(OracleAgent):
    """An Oracle whose initial belief is concentrated on the true start (a test-only cheat)."""

    start = 0.0

    def reset(self, observation, rng):
        super().reset(observation, rng)
        self.belief.particles = np.full(self.belief.config.n_particles, self.start)


@pytest.mark.parametrize("start", [-3.0, 9.5])
def test_oracle_with_a_known_state_earns_near_the_full_information_return(start):
    agent = _KnownStart(SHORT, POMCPConfig(simulations=500), FEW)
    agent.start = start
    env = RobotDoorsEnv(SHORT)
    obs, _ = env.reset(seed=1, options={"position": start})
    agent.reset(obs.astype(float), np.random.default_rng(1))
    total = 0.0
    for _ in range(SHORT.horizon):
        a = agent.act()
        obs, r, *_ = env.step(a)
        agent.observe(a, obs.astype(float), r)
        total += r
    best = DoorsPOMDP(SHORT).full_information_return(np.array([start]))[0]
    assert best >= 10 and total >= best - 2


def test_agents_follow_the_protocol():
    for agent in (RandomAgent(), OracleAgent(SHORT, SMALL, FEW)):
        assert isinstance(agent, Agent)
        assert isinstance(agent.name, str)


def test_evaluation_result_keys_and_regret():
    res = evaluate_agent(RandomAgent(), 4, seed=3, env_config=SHORT, progress=False)
    for key in ("method", "episodes", "seed", "mean_return", "stderr_return", "mean_regret", "seconds_per_step",
                "simulations_per_step", "config", "version", "returns"):
        assert key in res
    assert res["method"] == "random" and res["episodes"] == 4 and res["seed"] == 3
    rec = res["per_episode"]
    np.testing.assert_allclose([r["full_information_return"] - r["return"] for r in rec], res["regrets"])
    assert res["mean_regret"] == pytest.approx(np.mean(res["regrets"]))


def test_oracle_beats_random_and_same_seed_same_result():
    a = evaluate_agent(OracleAgent(SHORT, SMALL, FEW), 3, seed=7, env_config=SHORT, progress=False)
    b = evaluate_agent(OracleAgent(SHORT, SMALL, FEW), 3, seed=7, env_config=SHORT, progress=False)
    r = evaluate_agent(RandomAgent(), 3, seed=7, env_config=SHORT, progress=False)
    assert a["returns"] == b["returns"]
    assert [e["action_counts"] for e in a["per_episode"]] == [e["action_counts"] for e in b["per_episode"]]
    assert a["mean_return"] > r["mean_return"] + 3
    assert a["simulations_per_step"] == 300


def test_resumed_evaluation_equals_an_uninterrupted_one():
    full = evaluate_agent(RandomAgent(), 4, seed=2, env_config=SHORT, progress=False)
    first = [run_episode(RandomAgent(), i, 2, SHORT) for i in (0, 2)]
    resumed = evaluate_agent(RandomAgent(), 4, seed=2, env_config=SHORT, progress=False, completed=first)
    assert resumed["returns"] == full["returns"]


def test_delip_agent_with_the_reference_model_plans_like_the_oracle():
    delip = evaluate_agent(DELIPAgent(DoorsReferenceModel(SHORT), SMALL, FEW), 3, seed=5, env_config=SHORT,
                           progress=False)
    rand = evaluate_agent(RandomAgent(), 3, seed=5, env_config=SHORT, progress=False)
    assert delip["method"] == "delip" and delip["config"]["agent"]["backend"] == "compiled"
    assert delip["mean_return"] > rand["mean_return"] + 3


def test_pomcp_agent_exposes_its_search():
    agent = POMCPAgent(OracleAgent(SHORT).simulator, SMALL, FEW)
    agent.reset(np.array([0.0, 0.0, 1.0]), np.random.default_rng(0))
    a = agent.act()
    assert agent.last_search.action == a and agent.last_search.visits.sum() == 300
    agent.observe(a, np.array([0.0, 0.0, 0.0]), 0.0)
    assert agent.belief.weights.sum() == pytest.approx(1.0)


@pytest.mark.slow
def test_oracle_at_paper_settings_reaches_the_regret_target():
    res = evaluate_agent(OracleAgent(), 30, seed=11, progress=False)
    assert res["mean_regret"] <= 2.5


@pytest.mark.slow
def test_delip_with_the_reference_model_matches_the_oracle():
    delip = evaluate_agent(DELIPAgent(DoorsReferenceModel()), 20, seed=12, progress=False)
    oracle = evaluate_agent(OracleAgent(), 20, seed=12, progress=False)
    assert delip["mean_return"] >= oracle["mean_return"] - 2.0
