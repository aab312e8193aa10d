"""The importance-weighted particle filter: tracking, reward conditioning, resampling, recovery."""

import numpy as np
import pytest

from delip_pyro.envs import DoorsConfig, RobotDoorsEnv
from delip_pyro.planning.filtering import FilterConfig, FilterDegeneracyWarning, ParticleFilter, systematic_resample
from delip_pyro.planning.learned_simulator import LearnedSimulator
from delip_pyro.planning.simulator import OracleSimulator
from delip_pyro.testing import DoorsReferenceModel


def _track(sim, start, actions, seed=0, config=None):
    """Run ``actions`` from ``start`` in the true env; yield (true position, filter) after each step."""
    env = RobotDoorsEnv(DoorsConfig())
    obs, info = env.reset(seed=seed, options={"position": start})
    pf = ParticleFilter(sim, config or FilterConfig(n_particles=500))
    rng = np.random.default_rng(seed)
    pf.reset(obs.astype(float), rng)
    for a in actions:
        obs, r, *_ , info = env.step(a)
        pf.update(a, obs.astype(float), r, rng)
        yield info["position"], pf


@pytest.mark.parametrize("make_sim", [OracleSimulator, lambda: LearnedSimulator(DoorsReferenceModel())])
def test_posterior_mean_tracks_position_after_a_wall(make_sim):
    # walk right from an unknown start until well past the right wall, then walk back left
    errors = [abs(float(np.ravel(pf.mean())[0]) - x) for x, pf in _track(make_sim(), 3.3, [1] * 14 + [0] * 12)]
    assert errors[0] > 1.0  # one step in, the position is still ambiguous
    assert max(errors[14:]) < 0.5  # after the wall, the belief follows the robot


def test_reward_disambiguates_doors():
    # at the goal door and at the wrong door the observations are the same; the reward is not
    sim = OracleSimulator()
    for start, expect in ((6.2, 1.0), (-5.8, 0.0)):
        *_, (x, pf) = _track(sim, start, [1, 0, 2])
        inside = np.abs(np.ravel(pf.particles) - 6.0) < 1.1  # the window, plus jitter
        mass = float(pf.weights[inside].sum())
        assert mass == pytest.approx(expect, abs=1e-6), (start, mass)


def test_zero_likelihood_recovers_with_a_warning():
    sim = OracleSimulator()
    pf = ParticleFilter(sim, FilterConfig(n_particles=300))
    rng = np.random.default_rng(0)
    pf.reset(np.array([0.0, 0.0, 0.0]), rng)
    with pytest.warns(FilterDegeneracyWarning, match="re-seeding"):
        pf.update(1, np.array([0.0, 0.0, 0.0]), 7.0, rng)  # a reward no state can give
    assert pf.recoveries == 1
    assert np.all(np.isfinite(pf.particles)) and np.all(np.isfinite(pf.weights))
    assert pf.weights.sum() == pytest.approx(1.0)


def test_observation_impossible_everywhere_still_gives_a_belief():
    pf = ParticleFilter(OracleSimulator(), FilterConfig(n_particles=100))
    rng = np.random.default_rng(0)
    pf.reset(np.array([np.inf, 0.0, 0.0]), rng)
    assert np.allclose(pf.weights, 1 / 100)


def test_systematic_resampling_keeps_proportions():
    w = np.array([0.5, 0.25, 0.125, 0.125])
    counts = np.bincount(systematic_resample(w, 800, np.random.default_rng(3)), minlength=4)
    np.testing.assert_array_equal(counts, [400, 200, 100, 100])


def test_resolution_snaps_particles_and_jitter_keeps_them_inside():
    cfg = FilterConfig(n_particles=200, resolution=0.1, jitter=0.0)
    *_, (x, pf) = _track(OracleSimulator(), 0.0, [1, 1, 1], config=cfg)
    np.testing.assert_allclose(pf.particles * 10, np.round(pf.particles * 10), atol=1e-9)
    jittered = OracleSimulator().jitter(np.full(1000, 15.0), 0.5, np.random.default_rng(0))
    assert jittered.max() <= 15.0 and jittered.std() > 0.1


def test_config_validation():
    with pytest.raises(ValueError, match="n_particles"):
        FilterConfig(n_particles=0)
    with pytest.raises(ValueError, match="resample_threshold"):
        FilterConfig(resample_threshold=2.0)
