"""The Gymnasium wrapper: API conformance, registration, seeding."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from delip_pyro.envs import ENV_ID, OPEN, DoorsConfig, RobotDoorsEnv


def test_passes_gymnasium_checker():
    env = RobotDoorsEnv()
    check_env(env, skip_render_check=True)


def test_registered_id_makes_the_env_with_parameters():
    env = gym.make(ENV_ID, goal_door=0, horizon=7)
    assert env.unwrapped.config.goal_position == -12.0
    env.reset(seed=0)
    steps = 0
    truncated = False
    while not truncated:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated
        steps += 1
    assert steps == 7


def _rollout(seed, actions):
    env = RobotDoorsEnv()
    obs, info = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, r, _, _, info = env.step(a)
        out.append(np.append(obs, [r, info["position"]]))
    return np.concatenate(out)


def test_same_seed_same_episode_and_different_seed_differs():
    actions = np.random.default_rng(0).integers(0, 3, size=100)
    a, b, c = _rollout(5, actions), _rollout(5, actions), _rollout(6, actions)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_episode_length_is_the_horizon_with_no_termination():
    env = RobotDoorsEnv()
    env.reset(seed=1)
    for t in range(1, 101):
        obs, r, terminated, truncated, info = env.step(OPEN)
        assert obs.dtype == np.float32 and obs.shape == (3,)
        assert not terminated
        assert truncated == (t == 100)
        assert info["t"] == t


def test_reset_at_a_given_position_and_goal_reward():
    env = RobotDoorsEnv(config=DoorsConfig(obs_noise=0.1))
    _, info = env.reset(seed=0, options={"position": 6.2})
    assert info["position"] == pytest.approx(6.2)
    _, r, _, _, _ = env.step(OPEN)
    assert r == 1.0


def test_bad_action_and_bad_parameters_raise():
    env = RobotDoorsEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be one of"):
        env.step(3)
    with pytest.raises(ValueError, match="goal_door index 7"):
        RobotDoorsEnv(goal_door=7)
    with pytest.raises(ValueError, match="not both"):
        RobotDoorsEnv(config=DoorsConfig(), goal_door=1)


def test_ansi_render_shows_the_robot():
    env = RobotDoorsEnv(render_mode="ansi")
    env.reset(seed=0, options={"position": 0.0})
    text = env.render()
    assert "R" in text and text.count("D") == 4
