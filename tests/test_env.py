"""The robot-doors core against the task's definition (docs/task.md), position by position."""

import math

import numpy as np
import pytest

from delip_pyro.envs import LAYOUTS, LEFT, OPEN, RIGHT, DoorsConfig, DoorsPOMDP, layout

P = DoorsPOMDP()


def signals(x):
    return P.signal_means(np.array([x], dtype=float))[0].tolist()


@pytest.mark.parametrize(
    "x, expected",
    [
        (-15.0, [1, 0, 0]),
        (-14.0, [1, 0, 0]),  # left fires at x <= -14, inclusive
        (-13.99, [0, 0, 0]),
        (-13.0, [0, 0, 0]),  # |x + 12| = 1 is outside the door window (strict)
        (-12.999, [0, 0, 1]),
        (-12.0, [0, 0, 1]),
        (-11.001, [0, 0, 1]),
        (-11.0, [0, 0, 0]),
        (-7.0, [0, 0, 0]),
        (-6.5, [0, 0, 1]),
        (-5.0, [0, 0, 0]),
        (0.0, [0, 0, 0]),
        (5.0, [0, 0, 0]),
        (5.001, [0, 0, 1]),
        (6.0, [0, 0, 1]),
        (6.999, [0, 0, 1]),
        (7.0, [0, 0, 0]),
        (11.5, [0, 0, 1]),
        (13.0, [0, 0, 0]),
        (13.99, [0, 0, 0]),
        (14.0, [0, 1, 0]),
        (15.0, [0, 1, 0]),
    ],
)
def test_signal_table(x, expected):
    assert signals(x) == expected


@pytest.mark.parametrize(
    "x, a, r",
    [
        (6.0, OPEN, 1.0),
        (5.001, OPEN, 1.0),
        (6.999, OPEN, 1.0),
        (5.0, OPEN, 0.0),  # window edge is strict
        (7.0, OPEN, 0.0),
        (-6.0, OPEN, 0.0),  # a wrong door
        (12.0, OPEN, 0.0),
        (0.0, OPEN, 0.0),  # no door at all
        (6.0, LEFT, 0.0),
        (6.0, RIGHT, 0.0),
        (-15.0, LEFT, -1.0),
        (-14.5, LEFT, -1.0),
        (-14.0, LEFT, 0.0),  # x - 1 = -15 stays inside
        (-15.0, RIGHT, 0.0),
        (15.0, RIGHT, -1.0),
        (14.01, RIGHT, -1.0),
        (14.0, RIGHT, 0.0),
        (15.0, LEFT, 0.0),
    ],
)
def test_reward_table(x, a, r):
    assert P.reward(np.array([x]), np.array([a]))[0] == r


def test_repeated_open_earns_every_time_and_does_not_move():
    rng = np.random.default_rng(0)
    x = np.array([6.3])
    total = 0.0
    for _ in range(10):
        x_next, _, r = P.step(x, np.array([OPEN]), rng)
        assert x_next[0] == x[0]
        total += r[0]
    assert total == 10.0


def test_moves_without_noise_are_exact_and_clipped():
    pomdp = DoorsPOMDP(DoorsConfig(motion_noise=0.0))
    rng = np.random.default_rng(0)
    x = np.array([0.0, 0.0, 0.0, -14.5, 14.5, -15.0, 15.0])
    a = np.array([LEFT, RIGHT, OPEN, LEFT, RIGHT, LEFT, RIGHT])
    x_next = pomdp.transition(x, a, rng)
    np.testing.assert_array_equal(x_next, [-1.0, 1.0, 0.0, -15.0, 15.0, -15.0, 15.0])


def test_motion_noise_statistics():
    rng = np.random.default_rng(1)
    n = 200_000
    x = np.zeros(n)
    for a, sign in ((LEFT, -1), (RIGHT, 1)):
        d = P.transition(x, np.full(n, a), rng) - x
        assert abs(d.mean() - sign) < 0.002
        assert abs(d.std() - 0.1) < 0.002


def test_clipping_with_noise_stays_in_bounds():
    rng = np.random.default_rng(2)
    n = 10_000
    x = P.transition(np.full(n, 14.9), np.full(n, RIGHT), rng)
    assert x.max() == 15.0 and x.min() >= 13.0
    x = P.transition(np.full(n, -14.9), np.full(n, LEFT), rng)
    assert x.min() == -15.0


def test_initial_state_distribution():
    rng = np.random.default_rng(3)
    x0 = P.sample_initial(200_000, rng)
    assert x0.min() >= -15 and x0.max() <= 15
    assert abs(x0.mean()) < 0.05
    assert abs(x0.std() - 5.0) < 0.05


def test_step_rewards_come_from_position_before_move_and_obs_after():
    pomdp = DoorsPOMDP(DoorsConfig(motion_noise=0.0, obs_noise=1e-9))
    rng = np.random.default_rng(0)
    # at 6.5 moving right: reward of the move is 0, the new position 7.5 is outside every door
    x, o, r = pomdp.step(np.array([6.5, 4.5]), np.array([RIGHT, RIGHT]), rng)
    np.testing.assert_array_equal(r, [0.0, 0.0])
    np.testing.assert_allclose(o, [[0, 0, 0], [0, 0, 1]], atol=1e-6)
    np.testing.assert_array_equal(x, [7.5, 5.5])


def test_observation_likelihood_matches_sampler():
    """Mean log-likelihood of sampled observations equals minus the Gaussian entropy (3 signals)."""
    rng = np.random.default_rng(4)
    x = rng.uniform(-15, 15, size=100_000)
    o = P.observe(x, rng)
    ll = P.obs_log_likelihood(o, x)
    s = P.config.obs_noise
    neg_entropy = -3 * (0.5 * math.log(2 * math.pi * math.e) + math.log(s))
    assert abs(ll.mean() - neg_entropy) < 0.02
    # and it is the exact density: compare with a direct formula at one point
    o1, x1 = np.array([0.1, -0.05, 0.9]), np.array(6.0)
    mean = np.array([0.0, 0.0, 1.0])
    direct = sum(-0.5 * ((o1 - mean) / s) ** 2 - math.log(s * math.sqrt(2 * math.pi)))
    assert P.obs_log_likelihood(o1, x1) == pytest.approx(direct)


def test_observation_likelihood_broadcasts_over_particles():
    o = np.array([0.0, 0.0, 1.0])
    x = np.array([6.0, 0.0, -12.0])
    ll = P.obs_log_likelihood(o, x)
    assert ll.shape == (3,)
    assert ll[0] == pytest.approx(ll[2]) and ll[0] > ll[1] + 40


def test_reward_likelihood_is_an_indicator():
    ll = P.reward_log_likelihood(np.array([1.0, 1.0, 0.0]), np.array([6.0, 0.0, 0.0]), np.array([OPEN] * 3))
    assert ll[0] == 0.0 and ll[1] == -np.inf and ll[2] == 0.0


@pytest.mark.parametrize(
    "x0, expected",
    [(6.0, 100), (5.5, 100), (6.99, 100), (7.0, 99), (5.0, 99), (4.0, 98), (0.0, 94), (-15.0, 79), (15.0, 91), (8.5, 98)],
)
def test_full_information_return(x0, expected):
    assert P.full_information_return(np.array([x0]))[0] == expected


def test_full_information_return_is_attained_by_walking_without_noise():
    pomdp = DoorsPOMDP(DoorsConfig(motion_noise=0.0))
    rng = np.random.default_rng(0)
    x0 = np.linspace(-15, 15, 61)
    x, total = x0.copy(), np.zeros_like(x0)
    g = pomdp.config.goal_position
    for _ in range(pomdp.config.horizon):
        at_goal = np.abs(x - g) < 1
        a = np.where(at_goal, OPEN, np.where(x < g, RIGHT, LEFT))
        x, _, r = pomdp.step(x, a, rng)
        total += r
    np.testing.assert_array_equal(total, pomdp.full_information_return(x0))


def test_full_information_return_with_discount():
    pomdp = DoorsPOMDP(DoorsConfig(gamma=0.9, horizon=10))
    # from x0 = 4: two steps to the window, then opens at t = 2..9
    expected = sum(0.9**t for t in range(2, 10))
    assert pomdp.full_information_return(np.array([4.0]))[0] == pytest.approx(expected)


def test_goal_door_parameter_moves_the_reward():
    pomdp = DoorsPOMDP(DoorsConfig(goal_door=0))
    assert pomdp.config.goal_position == -12.0
    r = pomdp.reward(np.array([-12.0, 6.0]), np.array([OPEN, OPEN]))
    np.testing.assert_array_equal(r, [1.0, 0.0])


@pytest.mark.parametrize(
    "params, fragment",
    [
        ({"goal_door": 4}, "goal_door index 4 is out of range"),
        ({"goal_door": -5}, "goal_door"),
        ({"obs_noise": 0.0}, "obs_noise must be > 0"),
        ({"obs_noise": -0.1}, "obs_noise must be > 0"),
        ({"motion_noise": -0.1}, "motion_noise must be >= 0"),
        ({"init_std": -1.0}, "init_std must be >= 0"),
        ({"x_min": 5.0, "x_max": -5.0}, "x_min"),
        ({"doors": (20.0,)}, "every door must lie in"),
        ({"doors": ()}, "at least one door"),
        ({"horizon": 0}, "horizon"),
        ({"gamma": 1.5}, "gamma"),
        ({"step_size": float("nan")}, "step_size"),
    ],
)
def test_invalid_parameters_fail_at_construction(params, fragment):
    with pytest.raises(ValueError, match="invalid DoorsConfig") as info:
        DoorsConfig(**params)
    assert fragment in str(info.value)


def test_config_round_trip_and_door_sorting():
    c = DoorsConfig(doors=(12, -12, 6, -6), motion_noise=0.2)
    assert c.doors == (-12.0, -6.0, 6.0, 12.0)
    assert DoorsConfig.from_dict(c.to_dict()) == c


def test_named_layouts_are_the_task_and_the_second_one():
    assert layout("task") == DoorsConfig()
    second = layout("second")
    assert second.doors == (-9.0, -2.0, 5.0, 10.0) and second.goal_position == 10.0
    assert set(LAYOUTS) == {"task", "second"}
    with pytest.raises(ValueError, match="layout must be one of \\['second', 'task'\\], got 'third'"):
        layout("third")
