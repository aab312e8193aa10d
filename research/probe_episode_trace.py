"""What does a sweep cell's DELIP agent do in one evaluation episode? The episode replayed with the
cell's checkpoint and the sweep's planning settings, its positions and actions printed.

``--rollout-depth`` changes the planner's rollouts; ``--clip-open BELOW`` plans with the model's
reward for "open" set to at most 0 wherever it is below ``BELOW``: the goal's reward kept, a small
positive one elsewhere removed. The same episode numbers give the sweep's episodes (its evaluation
seed), so a return here is comparable with the cell's record.

    python research/probe_episode_trace.py --sweep runs/paper --cell rewards-only/delip/n8000/s0 --episodes 0 9 --clip-open 0.3
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

from delip_pyro.envs.doors import OPEN
from delip_pyro.envs.gym_env import RobotDoorsEnv
from delip_pyro.evaluation import episode_seeds
from delip_pyro.experiments.methods import _planning_configs, eval_seed, preset
from delip_pyro.experiments.sweep import Cell
from delip_pyro.inference.loading import load_model
from delip_pyro.planning.agents import DELIPAgent


def clip_open_reward(model, below: float) -> None:
    """Plan with the reward for "open" at most 0 wherever the model predicts less than ``below``."""
    fitted = model.reward_params

    def clipped(s, a):
        loc, scale = fitted(s, a)
        return torch.where((a == OPEN) & (loc < below), loc.clamp(max=0.0), loc), scale

    model.reward_params = clipped


def play(agent, cell: Cell, env_config, episode: int) -> tuple[float, list[float], str]:
    """One evaluation episode of the cell: its return, the positions and the actions (L, R, O)."""
    env = RobotDoorsEnv(env_config)
    env_seed, rng = episode_seeds(eval_seed(cell), episode)
    obs, info = env.reset(seed=env_seed)
    agent.reset(np.asarray(obs, dtype=np.float64), rng)
    total, xs, acts = 0.0, [info["position"]], []
    for _ in range(env_config.horizon):
        a = int(agent.act())
        obs, r, _term, _trunc, info = env.step(a)
        agent.observe(a, np.asarray(obs, dtype=np.float64), float(r))
        total += r
        xs.append(info["position"])
        acts.append("LRO"[a])
    return total, xs, "".join(acts)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sweep", type=Path, required=True, help="a paper-preset sweep folder holding the cell")
    p.add_argument("--cell", required=True, help="a DELIP cell, e.g. rewards-only/delip/n8000/s0")
    p.add_argument("--episodes", type=int, nargs="+", required=True, help="evaluation episode numbers (0-99)")
    p.add_argument("--rollout-depth", type=int, help="the planner's rollout depth (default: the preset's)")
    p.add_argument("--clip-open", type=float, help="plan with the 'open' reward at most 0 where it is below this")
    args = p.parse_args(argv)
    cell = Cell.from_id(args.cell)
    ckpt = cell.workdir(args.sweep) / "model.pt"
    if cell.method != "delip" or not ckpt.exists():
        print(f"{ckpt}: not found; --cell must be a finished DELIP cell of --sweep", file=sys.stderr)
        return 2
    config = preset("paper")
    pomcp, filt = _planning_configs(config)
    if args.rollout_depth:
        pomcp = dataclasses.replace(pomcp, max_depth=args.rollout_depth)
    model = load_model(ckpt)
    if args.clip_open is not None:
        clip_open_reward(model, args.clip_open)
    torch.set_num_threads(1)
    agent = DELIPAgent(model, pomcp, filt, seed=cell.seed)
    for e in args.episodes:
        total, xs, acts = play(agent, cell, config.env_config(cell.variant), e)
        print(f"episode {e}: return {total:.1f}; x every 4 steps {' '.join(f'{x:.0f}' for x in xs[::4])}")
        print(f"  actions {acts}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
