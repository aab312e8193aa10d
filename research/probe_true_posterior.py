"""How well can any posterior place the robot? The task's own model's exact grid posterior.

The grid carries the task's signals (``DoorsPOMDP.signal_means``) and rewards, the moves -1 / +1
/ 0 with the task's motion noise, clipped at the walls; the R^2 of the true position on the
posterior mean is the ceiling of every model's and guide's R^2 on those episodes.

    python research/probe_true_posterior.py --seeds 10000 10001 10002

Measured: docs/findings.md#the-second-layout.
"""

from __future__ import annotations

import argparse
import json

import torch

from delip_pyro import __version__
from delip_pyro.data import collect_random
from delip_pyro.envs import LAYOUTS, DoorsConfig, DoorsPOMDP
from delip_pyro.inference.init.grid_em import GridEMConfig, emission_log_density
from delip_pyro.inference.init.grid_hmm import move_matrices, resolvable_scale, smooth



def task_posterior(data, env: DoorsConfig, rewards: bool, points: int = 241) -> tuple[torch.Tensor, torch.Tensor]:
    """``(grid [G], p(x_t | the episode) [B, T, G])``: the exact smoothing posterior of ``env``'s own model."""
    grid = GridEMConfig(points=points, half_width=env.x_max).grid()
    pomdp = DoorsPOMDP(env)
    o_map = torch.as_tensor(pomdp.signal_means(grid.numpy()), dtype=torch.float64)
    r_map = torch.as_tensor(pomdp.reward_table(grid.numpy()), dtype=torch.float64) if rewards else None
    obs = torch.as_tensor(data.observations, dtype=torch.float64)
    act = torch.as_tensor(data.actions).long()
    rew = torch.as_tensor(data.rewards, dtype=torch.float64) if rewards else None
    moves = (-env.step_size, env.step_size, 0.0)
    P = move_matrices(grid, moves, resolvable_scale(grid, env.motion_noise), env.x_max)
    log_p0 = torch.log_softmax(torch.zeros_like(grid), 0)  # starts are uniform along the corridor
    _, gamma = smooth(log_p0, P, emission_log_density(obs, act, rew, o_map, r_map, env.obs_noise), act)
    return grid, gamma


def true_posterior_r2(env: DoorsConfig, episodes: int, seed: int, rewards: bool) -> float:
    """R^2 of the position on the exact posterior mean of ``env``'s own model, fresh episodes."""
    data = collect_random(episodes, seed=seed, config=env)
    grid, gamma = task_posterior(data, env, rewards)
    mean = (gamma @ grid).numpy()
    x = data.positions
    return float(1 - ((x - mean) ** 2).mean() / x.var())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[10000, 10001, 10002])
    p.add_argument("--episodes", type=int, default=300)
    args = p.parse_args(argv)
    for name, env in LAYOUTS.items():
        for seed in args.seeds:
            row = {"layout": name, "seed": seed, "episodes": args.episodes, "version": __version__}
            for rewards in (False, True):
                row["r2_with_rewards" if rewards else "r2_observations_only"] = round(true_posterior_r2(env, args.episodes, seed, rewards), 3)
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
