"""Grid EM (free per-cell maps on a 1-D grid) and the wall-anchored start it needs."""

import numpy as np
import pytest
import torch

from delip_pyro.data import collect_random, data_tensors
from delip_pyro.diagnostics.regions import on_centres
from delip_pyro.envs import DoorsPOMDP
from delip_pyro.inference.init.grid_em import (
    GridEMConfig,
    GridEMError,
    emission_log_density,
    fit_grid_em,
    wall_anchored_maps,
)

D64 = torch.float64


def _tensors(data):
    obs, act, rew = data_tensors(data)
    return obs.double(), act, rew.double()


def _task_maps(grid: torch.Tensor, env) -> tuple[torch.Tensor, torch.Tensor]:
    pomdp = DoorsPOMDP(env)
    x = np.clip(grid.numpy(), env.x_min, env.x_max)
    return torch.as_tensor(pomdp.signal_means(x), dtype=D64), torch.as_tensor(pomdp.reward_table(x), dtype=D64)


def _log_p0(grid):
    return torch.log_softmax(torch.distributions.Normal(0.0, 5.0).log_prob(grid), 0)


def _fit_from_the_task_maps(episodes: int, seed: int, config: GridEMConfig, moves):
    """``(data, grid, fit)``: grid EM on fresh episodes, started at the task's own maps."""
    data = collect_random(episodes, seed=seed)
    obs, act, rew = _tensors(data)
    grid = config.grid()
    fit = fit_grid_em(obs, act, rew, _log_p0(grid), config, moves=moves, start_maps=_task_maps(grid, data.env_config))
    return data, grid, fit


@pytest.fixture(scope="module")
def walls_data():
    return collect_random(600, seed=2)


def test_emission_log_density_matches_the_normal_densities():
    g = torch.Generator().manual_seed(0)
    obs, rew = torch.randn(4, 6, 3, generator=g, dtype=D64), torch.randn(4, 6, generator=g, dtype=D64)
    act = torch.randint(0, 3, (4, 6), generator=g)
    o_map, r_map = torch.randn(9, 3, generator=g, dtype=D64), torch.randn(9, 3, generator=g, dtype=D64)
    want_o = torch.distributions.Normal(o_map, 0.3).log_prob(obs[:, :, None, :]).sum(-1)
    want = want_o + torch.distributions.Normal(r_map.T[act], 0.3).log_prob(rew[..., None])
    assert torch.allclose(emission_log_density(obs, act, rew, o_map, r_map, 0.3), want)
    assert torch.allclose(emission_log_density(obs, act, None, o_map, None, 0.3), want_o)  # reward-free


def test_config_rejects_bad_settings_by_name():
    with pytest.raises(GridEMError, match="points must be >= 2"):
        GridEMConfig(points=1)
    with pytest.raises(GridEMError, match="landmarks must name two different"):
        GridEMConfig(landmarks=(0, 0))
    with pytest.raises(GridEMError, match="start must be"):
        GridEMConfig(start="middle")
    with pytest.raises(GridEMError, match=r"walls_at \(41\) is past the last iteration \(iters 2\)"):
        GridEMConfig(iters=2)


def test_wall_anchored_maps_place_the_four_doors(walls_data):
    # dead reckoning from the wall sightings with the task's moves, before any EM iteration
    obs, act, rew = _tensors(walls_data)
    config = GridEMConfig()
    grid = config.grid()
    o_map, r_map, distance = wall_anchored_maps(obs, act, rew, (-1.0, 1.0, 0.0), grid, obs.reshape(-1, 3).mean(0), rew.mean(), config)
    assert 26 <= distance <= 31  # the walls' signals end 28 apart
    centres = on_centres(grid.numpy(), o_map[:, 2].numpy())
    assert len(centres) == 4
    assert np.allclose(sorted(centres), sorted(walls_data.env_config.doors), atol=1.5)
    goal = walls_data.env_config.doors[walls_data.env_config.goal_door]
    assert float(r_map[:, 2][(grid - goal).abs().argmin()]) > 0.5  # "open" pays at the goal door


def test_wall_anchored_maps_follow_mirrored_moves(walls_data):
    # moves learned mirrored (left = +1) put the left wall at the latent's right end
    obs, act, rew = _tensors(walls_data)
    config = GridEMConfig()
    grid = config.grid()
    o_map, _, _ = wall_anchored_maps(obs, act, rew, (1.0, -1.0, 0.0), grid, obs.reshape(-1, 3).mean(0), rew.mean(), config)
    assert float(grid[o_map[:, 0].argmax()]) > 10 and float(grid[o_map[:, 1].argmax()]) < -10


def test_wall_anchored_maps_need_episodes_that_see_the_walls():
    data = collect_random(3, seed=0, n_steps=10)
    obs, act, rew = _tensors(data)
    config = GridEMConfig()
    with pytest.raises(GridEMError, match=r"too few steps are placed from both landmarks \(channels \[0, 1\]"):
        wall_anchored_maps(obs, act, rew, (-1.0, 1.0, 0.0), config.grid(), obs.reshape(-1, 3).mean(0), rew.mean(), config)


def test_em_never_lowers_the_likelihood_and_stays_at_the_truth():
    config = GridEMConfig(learn_moves=False, iters=3, walls_at=0, smooth_start=0.0, clip=15.0)
    data, grid, fit = _fit_from_the_task_maps(150, 0, config, moves=(-1.0, 1.0, 0.0))
    assert all(b >= a - 1e-6 for a, b in zip(fit.history, fit.history[1:]))
    centres = on_centres(grid.numpy(), fit.o_map[:, 2].numpy())
    assert np.allclose(sorted(centres), sorted(data.env_config.doors), atol=1.0)
    assert fit.moves == (-1.0, 1.0, 0.0) and fit.occupancy.sum() == pytest.approx(data.actions.size)


def test_em_learns_the_moves_around_a_good_map():
    # the moves' M-step: from wrong shifts, with the maps at the task's, left/right/open come out -1/+1/0
    config = GridEMConfig(learn_moves=True, freeze_moves=0, iters=20, walls_at=0, smooth_start=0.0)
    _, _, fit = _fit_from_the_task_maps(300, 3, config, moves=(-0.6, 0.5, 0.3))
    assert np.allclose(fit.moves, (-1.0, 1.0, 0.0), atol=0.2)


def test_em_runs_without_rewards(walls_data):
    obs, act, _ = _tensors(walls_data.subset(slice(0, 200)))
    config = GridEMConfig(iters=2, walls_at=2, freeze_moves=0, learn_moves=False)
    fit = fit_grid_em(obs, act, None, _log_p0(config.grid()), config, moves=(-1.0, 1.0, 0.0))
    assert fit.r_map is None and fit.o_map.shape == (81, 3) and fit.landmark_distance is not None
