"""Grid EM (free per-cell maps on a 1-D grid) and the wall-anchored start it needs."""

import argparse
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch

from delip_pyro.config import add_dataclass_arguments, dataclass_from_arguments
from delip_pyro.data import collect_random, data_tensors
from delip_pyro.diagnostics.regions import on_centres
from delip_pyro.envs import DoorsPOMDP, layout
from delip_pyro.inference.init.grid_em import (
    AnchorError,
    GridEMConfig,
    GridEMError,
    LandmarkWarning,
    cell_variances,
    emission_log_density,
    find_landmarks,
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


def _fit_from_the_task_maps(episodes: int, seed: int, config: GridEMConfig, moves, **kw):
    """``(data, grid, fit)``: grid EM on fresh episodes, started at the task's own maps."""
    data = collect_random(episodes, seed=seed)
    obs, act, rew = _tensors(data)
    grid = config.grid()
    fit = fit_grid_em(obs, act, rew, _log_p0(grid), config, moves=moves, start_maps=_task_maps(grid, data.env_config), **kw)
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


def test_cell_variances_are_the_posterior_weighted_spread_per_cell():
    g = torch.Generator().manual_seed(1)
    obs, rew = torch.randn(5, 7, 3, generator=g, dtype=D64), torch.randn(5, 7, generator=g, dtype=D64)
    act = torch.randint(0, 3, (5, 7), generator=g)
    gamma = torch.softmax(torch.randn(5, 7, 4, generator=g, dtype=D64), -1)
    o_map, r_map = torch.randn(4, 3, generator=g, dtype=D64), torch.randn(4, 3, generator=g, dtype=D64)
    o_var, r_var = cell_variances(gamma, obs, act, rew, o_map, r_map, 3, prior_var=0.5, pseudo=0.0)
    want_o = (gamma[..., None] * (obs[:, :, None, :] - o_map).square()).sum((0, 1)) / gamma.sum((0, 1))[:, None]
    assert torch.allclose(o_var, want_o)
    for a in range(3):
        w = gamma * (act == a)[..., None]
        want_r = (w * (rew[..., None] - r_map[:, a]).square()).sum((0, 1)) / w.sum((0, 1))
        assert torch.allclose(r_var[:, a], want_r)
    # pseudo counts pull a cell that is never visited to prior_var
    gamma[..., 0] = 0.0
    assert torch.allclose(cell_variances(gamma, obs, act, None, o_map, None, 3, prior_var=0.5)[0][0], torch.full((3,), 0.5, dtype=D64))


def test_the_fit_reports_its_variances_per_cell():
    # at the task's maps, the door signal varies by the observation noise away from the door edges
    config = GridEMConfig(learn_moves=False, iters=2, walls_at=0, smooth_start=0.0, clip=15.0)
    data, grid, fit = _fit_from_the_task_maps(150, 0, config, moves=(-1.0, 1.0, 0.0), with_variances=True)
    inside = (grid.abs() > 1.5) & (grid.abs() < 4.5) & (fit.occupancy > 100)  # between the doors at -6 and 6
    noise = data.env_config.obs_noise**2
    assert fit.o_var.shape == fit.o_map.shape and fit.r_var.shape == fit.r_map.shape
    assert fit_grid_em(*_tensors(data), _log_p0(grid), config, moves=(-1.0, 1.0, 0.0)).o_var is None  # only when asked
    assert torch.allclose(fit.o_var[inside, 2], torch.full_like(fit.o_var[inside, 2], noise), rtol=0.5)
    assert (fit.r_var[inside] < 0.1 * noise).all()  # the task's rewards are deterministic there


def test_config_rejects_bad_settings_by_name():
    with pytest.raises(GridEMError, match="points must be >= 2"):
        GridEMConfig(points=1)
    with pytest.raises(GridEMError, match="landmarks must name two different"):
        GridEMConfig(landmarks=(0, 0))
    with pytest.raises(GridEMError, match="landmarks must name two different"):
        GridEMConfig(landmarks=(-1, 1))
    with pytest.raises(GridEMError, match=r"landmark_persistence must be in \(0, 1\]"):
        GridEMConfig(landmark_persistence=0.0)
    with pytest.raises(GridEMError, match="landmark_min_steps must be >= 1"):
        GridEMConfig(landmark_min_steps=0)
    with pytest.raises(GridEMError, match=r"landmark_span must be in \[0, 1\)"):
        GridEMConfig(landmark_span=1.0)
    with pytest.raises(GridEMError, match="start must be"):
        GridEMConfig(start="middle")
    with pytest.raises(GridEMError, match="distance_search must be 'agreement' or 'likelihood', got 'best'"):
        GridEMConfig(distance_search="best")
    with pytest.raises(GridEMError, match="distance_episodes must be >= 1, got 0"):
        GridEMConfig(distance_episodes=0)
    with pytest.raises(GridEMError, match="distance_iters must be >= 1, got 0"):
        GridEMConfig(distance_iters=0)
    with pytest.raises(GridEMError, match="distance_tolerance must be >= 0, got -0.1"):
        GridEMConfig(distance_tolerance=-0.1)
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


def test_wall_anchored_maps_place_a_shrunken_world(walls_data):
    # EM can settle on moves of a tenth of a step: the frames span 3 units, under the search's 8;
    # the search in units of the longest step finds the distance, in EM's own units
    obs, act, rew = _tensors(walls_data)
    config = GridEMConfig()
    grid = config.grid()
    full = wall_anchored_maps(obs, act, rew, (-1.0, 1.0, 0.0), grid, obs.reshape(-1, 3).mean(0), rew.mean(), config)[2]
    _, _, distance = wall_anchored_maps(obs, act, rew, (-0.1, 0.1, 0.0), grid, obs.reshape(-1, 3).mean(0), rew.mean(), config)
    assert distance == pytest.approx(0.1 * full)
    fit = fit_grid_em(obs, act, rew, _log_p0(grid), replace(config, iters=1, walls_at=1, learn_moves=False, smooth_start=0.0, landmarks=(0, 1),
                                                            distance_search="agreement"), moves=(-0.1, 0.1, 0.0))
    assert fit.landmarks == (0, 1) and fit.moves[1] == pytest.approx(30 / full)  # rescaled to put the walls 30 apart
    centres = on_centres(fit.grid.numpy(), fit.o_map[:, 2].numpy())
    assert np.allclose(sorted(centres), [fit.moves[1] * d for d in sorted(walls_data.env_config.doors)], atol=1.5)


def test_the_rebuild_sets_the_latents_scale_so_the_world_fits_the_grid(walls_data):
    # moves of 1.5 a step would put the walls (30 apart) 45 apart, past the grid's edges at +-20;
    # the rebuild scales them so that the landmarks sit landmark_span of the grid's width apart
    obs, act, rew = _tensors(walls_data)
    config = GridEMConfig(iters=1, walls_at=1, learn_moves=False, smooth_start=0.0, landmarks=(0, 1), distance_search="agreement")
    fit = fit_grid_em(obs, act, rew, _log_p0(config.grid()), config, moves=(-1.5, 1.5, 0.0))
    assert fit.landmark_distance == pytest.approx(0.75 * 40)
    scale = fit.moves[1]
    assert 0.95 <= scale <= 1.15 and fit.moves[0] == pytest.approx(-scale)
    centres = on_centres(fit.grid.numpy(), fit.o_map[:, 2].numpy())
    assert np.allclose(sorted(centres), [scale * d for d in sorted(walls_data.env_config.doors)], atol=1.5)
    # 0 keeps EM's own scale, and the world runs off the grid: the outer doors are squeezed
    kept = fit_grid_em(obs, act, rew, _log_p0(config.grid()), replace(config, landmark_span=0.0), moves=(-1.5, 1.5, 0.0))
    assert kept.moves == (-1.5, 1.5, 0.0) and kept.landmark_distance > 40


def test_wall_anchored_maps_need_episodes_that_see_the_walls():
    data = collect_random(3, seed=0, n_steps=10)
    obs, act, rew = _tensors(data)
    config = GridEMConfig(landmarks=(0, 1))
    with pytest.raises(GridEMError, match=r"too few steps are placed from both landmarks \(channels \[0, 1\]"):
        wall_anchored_maps(obs, act, rew, (-1.0, 1.0, 0.0), config.grid(), obs.reshape(-1, 3).mean(0), rew.mean(), config)
    with pytest.raises(GridEMError, match="no landmarks found in the data: no signal is above 0.5 on at least 10 steps.*--grid-landmarks"):
        wall_anchored_maps(obs, act, rew, (-1.0, 1.0, 0.0), config.grid(), obs.reshape(-1, 3).mean(0), rew.mean(), GridEMConfig())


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


# ---- finding the landmarks --------------------------------------------------------------------

def _noise_walls(obs, seed=0):
    """``obs`` with the two wall signals replaced by uniform noise on [0, 1] (on about half the time)."""
    out = obs.clone()
    out[..., :2] = torch.rand(out[..., :2].shape, generator=torch.Generator().manual_seed(seed), dtype=out.dtype)
    return out


def test_find_landmarks_finds_the_walls_on_doors_data(walls_data):
    obs, act, _ = _tensors(walls_data)
    found, report = find_landmarks(obs, act)
    assert found == (0, 1)
    assert report["landmarks"] == [0, 1] and report["reason"] is None
    assert report["no_move_actions"] == [2] and report["pushing_action"] == {"0": 0, "1": 1}  # left wall: left; right wall: right
    p = np.array(report["persistence"])  # [channel, action]: left, right, open
    assert (p[0, [0, 2]] > 0.99).all() and (p[1, [1, 2]] > 0.99).all() and p[2, 2] > 0.99
    assert p[0, 1] < 0.4 and p[1, 0] < 0.4 and (p[2, :2] < 0.6).all()  # the move away, and a door under either move
    assert min(report["on_steps"]) >= GridEMConfig().landmark_min_steps


@pytest.mark.parametrize("perm, want", [([2, 0, 1], (1, 2)), ([1, 0, 2], (1, 0)), ([1, 2, 0], (2, 0))])
def test_find_landmarks_follows_the_signals_wherever_they_are(walls_data, perm, want):
    # ordered by pushing action: the wall that "left" (action 0) pushes against comes first
    obs, act, _ = _tensors(walls_data)
    assert find_landmarks(obs[..., perm], act)[0] == want


def test_find_landmarks_says_why_none_qualify(walls_data):
    obs, act, _ = _tensors(walls_data)
    found, report = find_landmarks(_noise_walls(obs), act)
    assert found is None and report["landmarks"] is None
    assert "no signal stays on under exactly one action" in report["reason"]
    found, report = find_landmarks(obs[..., [2]], act, n_actions=3)  # the door signal alone
    assert found is None and "no signal stays on under exactly one action" in report["reason"]
    found, report = find_landmarks(obs[..., [0, 2]], act)  # one wall: one end only
    assert found is None and "only one end of the world has a landmark: channels [0]" in report["reason"]
    quiet = obs.clone()
    quiet[..., :2] = 0.0
    found, report = find_landmarks(quiet, act)
    assert found is None and report["persistence"][0] == [None, None, None]


def test_the_fit_finds_its_landmarks_and_says_which(walls_data):
    obs, act, rew = _tensors(walls_data)
    config = GridEMConfig(iters=1, walls_at=1, learn_moves=False, smooth_start=0.0)  # landmarks found
    lines = []
    fit = fit_grid_em(obs, act, rew, _log_p0(config.grid()), config, moves=(-1.0, 1.0, 0.0), log=lines.append)
    assert fit.landmarks == (0, 1) and fit.landmark_search["source"] == "found"
    assert fit.landmark_search["persistence"][0][0] == 1.0
    assert any("landmarks [0, 1] found in the data" in line for line in lines)
    # anchored on them, the maps hold the task's world
    assert 26 <= fit.landmark_distance <= 31
    centres = on_centres(fit.grid.numpy(), fit.o_map[:, 2].numpy())
    assert np.allclose(sorted(centres), sorted(walls_data.env_config.doors), atol=1.5)


def test_without_landmarks_the_fit_falls_back_to_the_flat_start(walls_data):
    obs, act, rew = _tensors(walls_data.subset(slice(0, 100)))
    obs = _noise_walls(obs)
    config = GridEMConfig(iters=2, walls_at=2)
    lines = []
    with pytest.warns(LandmarkWarning, match=r"no landmarks found in the data \(no signal stays on.*not anchored.*--grid-landmarks"):
        fit = fit_grid_em(obs, act, rew, _log_p0(config.grid()), config, log=lines.append)
    assert fit.landmarks is None and fit.landmark_distance is None and len(fit.history) == 2
    assert fit.landmark_search["source"] == "none found" and fit.landmark_search["reason"]
    assert any("no landmarks found" in line for line in lines) and not any("rebuilt" in line for line in lines)
    with pytest.warns(LandmarkWarning):  # an anchored start falls back too
        fit = fit_grid_em(obs, act, rew, _log_p0(config.grid()), GridEMConfig(iters=1, walls_at=0, start="walls"))
    assert fit.landmarks is None


def test_landmarks_that_cannot_be_placed_leave_the_fit_unanchored(walls_data):
    # frames that must share more steps than the data have: the rebuild cannot set the distance,
    # and EM goes on with its own maps, saying why, where it would have stopped with an error
    obs, act, rew = _tensors(walls_data.subset(slice(0, 100)))
    config = GridEMConfig(iters=3, walls_at=2, landmarks=(0, 1), min_anchor_overlap=10**9, distance_search="agreement")
    with pytest.raises(AnchorError, match="too few steps are placed from both landmarks"):
        wall_anchored_maps(obs, act, rew, (-1.0, 1.0, 0.0), config.grid(), obs.mean((0, 1)), rew.mean(), config)
    lines = []
    with pytest.warns(LandmarkWarning, match=r"landmarks \[0, 1\] could not be placed \(too few steps.*not anchored"):
        fit = fit_grid_em(obs, act, rew, _log_p0(config.grid()), config, log=lines.append)
    assert fit.landmarks is None and fit.landmark_distance is None and len(fit.history) == 3
    assert fit.landmark_search["anchored"] is False and "too few steps" in fit.landmark_search["reason"]
    assert fit.landmark_search["source"] == "given" and not any("rebuilt" in line for line in lines)
    with pytest.warns(LandmarkWarning, match="could not be placed"):  # an anchored start falls back to the flat one
        fit = fit_grid_em(obs, act, rew, _log_p0(config.grid()), GridEMConfig(iters=1, walls_at=0, start="walls", min_anchor_overlap=10**9))
    assert fit.landmarks is None and np.isfinite(fit.final_ll)


def test_the_likelihood_search_finds_the_world_that_few_episodes_hide():
    # 45 episodes: the frames share few steps, and the agreement search puts the walls too close
    # (3 doors, the inner two merged at 0); the likelihood search tries a ladder of distances and
    # finds all four doors, the moves back near one step
    train, _ = collect_random(50, seed=0).split(0.1, seed=0)
    obs, act, rew = _tensors(train)
    grid = GridEMConfig().grid()
    short = fit_grid_em(obs, act, rew, _log_p0(grid), GridEMConfig(distance_search="agreement"), seed=0)
    assert len(on_centres(grid.numpy(), short.o_map[:, 2].numpy())) != 4 and short.distance_search is None
    fit = fit_grid_em(obs, act, rew, _log_p0(grid), GridEMConfig(), seed=0)
    assert 0.9 <= abs(fit.moves[0]) <= 1.25 and fit.final_ll > short.final_ll
    centres = np.array(sorted(on_centres(grid.numpy(), fit.o_map[:, 2].numpy())))
    doors = np.array(sorted(train.env_config.doors))  # -12, -6, 6, 12: the layout, up to the latent's scale
    assert len(centres) == 4 and np.allclose(centres / centres[-1], doors / doors[-1], atol=0.2)
    search = fit.distance_search
    lengths = [d for d, _ in search["tried"]]
    assert len(lengths) >= 12 and max(lengths) / min(lengths) > 7  # 8-60 steps of the longest move
    scores = dict(map(tuple, search["tried"]))
    assert search["agreement"] in scores and search["chosen"] != search["agreement"]
    assert scores[search["chosen"]] == max(scores.values()) > scores[search["agreement"]] + GridEMConfig().distance_tolerance


def test_the_likelihood_search_places_frames_the_agreement_cannot(walls_data):
    # frames that must share more steps than the data have stop the agreement search, not this one
    obs, act, rew = _tensors(walls_data.subset(slice(0, 100)))
    config = GridEMConfig(iters=3, walls_at=2, landmarks=(0, 1), min_anchor_overlap=10**9, distance_iters=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", LandmarkWarning)
        fit = fit_grid_em(obs, act, rew, _log_p0(config.grid()), config)
    assert fit.landmarks == (0, 1) and fit.landmark_distance == pytest.approx(0.75 * 40)
    assert fit.distance_search["agreement"] is None and len(fit.distance_search["tried"]) == 12  # the ladder alone


def test_the_likelihood_search_keeps_the_agreement_within_its_tolerance(walls_data):
    # 600 episodes: the agreement's distance scores within the tolerance of the ladder's best, and stays
    obs, act, rew = _tensors(walls_data)
    config = GridEMConfig(iters=2, walls_at=1, learn_moves=False, smooth_start=0.0, landmarks=(0, 1), distance_iters=1)
    moves = (-1.0, 1.0, 0.0)
    fit = fit_grid_em(obs, act, rew, _log_p0(config.grid()), config, moves=moves)
    search = fit.distance_search
    scores = dict(map(tuple, search["tried"]))
    assert 26 <= search["agreement"] <= 31 and scores[search["agreement"]] >= max(scores.values()) - config.distance_tolerance
    assert search["chosen"] == search["agreement"]
    strict = fit_grid_em(obs, act, rew, _log_p0(config.grid()), replace(config, distance_tolerance=0.0), moves=moves)
    assert strict.distance_search["chosen"] == max(strict.distance_search["tried"], key=lambda t: t[1])[0]


def test_named_landmarks_override_the_search(walls_data):
    obs, act, rew = _tensors(walls_data.subset(slice(0, 150)))
    twin = obs[..., [0, 1, 2, 0]]  # channel 3 repeats the left wall; the search would pick channel 0
    assert find_landmarks(twin, act)[0] == (0, 1)
    config = GridEMConfig(iters=1, walls_at=1, learn_moves=False, landmarks=(3, 1))
    fit = fit_grid_em(twin, act, rew, _log_p0(config.grid()), config, moves=(-1.0, 1.0, 0.0))
    assert fit.landmarks == (3, 1) and fit.landmark_search["source"] == "given" and fit.landmark_search["landmarks"] == [3, 1]
    with pytest.raises(GridEMError, match=r"landmarks \[0, 5\] name a signal the data do not have \(they have 3"):
        fit_grid_em(obs, act, rew, _log_p0(config.grid()), GridEMConfig(iters=1, walls_at=1, landmarks=(0, 5)))
    fit = fit_grid_em(_noise_walls(obs[:20]), act[:20], rew[:20], _log_p0(config.grid()), GridEMConfig(iters=1, walls_at=0))
    assert fit.landmarks is None and fit.landmark_search is None  # not anchored: no search, no warning


def test_the_landmarks_option_is_optional_on_the_command_line():
    p = argparse.ArgumentParser()
    add_dataclass_arguments(p, GridEMConfig, prefix="grid")
    assert dataclass_from_arguments(GridEMConfig, p.parse_args([]), prefix="grid").landmarks is None
    named = dataclass_from_arguments(GridEMConfig, p.parse_args(["--grid-landmarks", "2", "0"]), prefix="grid")
    assert named.landmarks == (2, 0)
    assert GridEMConfig(**GridEMConfig().to_dict()) == GridEMConfig() and named.to_dict()["landmarks"] == [2, 0]


@pytest.mark.slow
def test_the_default_fit_finds_the_task_world():
    # GridEMConfig's defaults, landmarks found: all 4 doors and the goal reward (3-5 minutes)
    data = collect_random(2000, seed=0)
    obs, act, rew = _tensors(data)
    config = GridEMConfig()
    with warnings.catch_warnings():
        warnings.simplefilter("error", LandmarkWarning)
        fit = fit_grid_em(obs, act, rew, _log_p0(config.grid()), config, seed=0)
    assert fit.landmarks == (0, 1) and fit.landmark_search["source"] == "found"
    centres = sorted(on_centres(fit.grid.numpy(), fit.o_map[:, 2].numpy()))
    assert len(centres) == 4
    mirrored = float(fit.grid[fit.o_map[:, 0].argmax()]) > 0  # the moves may come out mirrored (left = +)
    goal = (centres[::-1] if mirrored else centres)[data.env_config.goal_door]
    assert float(fit.r_map[:, 2][(fit.grid - goal).abs().argmin()]) > 0.5


@pytest.mark.slow
def test_the_searchs_tolerance_keeps_a_world_the_ladder_would_compress():
    # the second layout's first 2,000 of 8,000 episodes (seed 2): a distance 0.7 times the agreement's
    # scores 0.005 nats per step higher after the ladder's 10 iterations and ends in 3 doors (5 and 10
    # merged); the default's tolerance keeps the agreement's 4 (about 4.5 minutes beside other jobs)
    data = collect_random(8000, seed=2, config=layout("second")).subset(slice(0, 2000))
    obs, act, rew = _tensors(data)
    grid = GridEMConfig().grid()
    doors = {}
    for tolerance in (0.0, GridEMConfig().distance_tolerance):
        fit = fit_grid_em(obs, act, rew, _log_p0(grid), GridEMConfig(distance_tolerance=tolerance), seed=2)
        search = fit.distance_search
        doors[tolerance] = len(on_centres(grid.numpy(), fit.o_map[:, 2].numpy()))
        scores = dict(map(tuple, search["tried"]))
        assert 0.0 < max(scores.values()) - scores[search["agreement"]] < GridEMConfig().distance_tolerance
    assert doors == {0.0: 3, GridEMConfig().distance_tolerance: 4}
