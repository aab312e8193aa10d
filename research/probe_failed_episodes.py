"""Which evaluation episodes does a sweep cell fail, and where did they start? Read from a sweep's
records, with nothing rerun.

For each finished cell (filtered by ``--variants``, ``--methods``, ``--seeds``) it prints the
episodes whose return is below ``--below``, their start positions counted by the stretch of the
corridor between the doors, and, for DELIP cells, the fitted reward's peak at the goal and its
largest "open" reward elsewhere (the model-quality diagnostic). The episodes' start positions are
recomputed from the evaluation seeds, as ``delip plan`` draws them.

    python research/probe_failed_episodes.py --results results/paper --variants rewards-only --methods delip oracle
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from delip_pyro.envs import DoorsConfig
from delip_pyro.envs.gym_env import RobotDoorsEnv
from delip_pyro.evaluation import episode_seeds
from delip_pyro.experiments.methods import eval_seed, preset
from delip_pyro.experiments.summary import finished, read_results
from delip_pyro.experiments.sweep import Cell
from delip_pyro.io import run_metadata


def start_positions(cell: Cell, env: DoorsConfig, episodes: int) -> np.ndarray:
    """The start position of each of the cell's evaluation episodes ``[episodes]``."""
    out = []
    for e in range(episodes):
        env_seed, _ = episode_seeds(eval_seed(cell), e)
        out.append(RobotDoorsEnv(env).reset(seed=env_seed)[1]["position"])
    return np.array(out)


def stretches(x: np.ndarray, env: DoorsConfig) -> dict[str, int]:
    """How many of the positions ``x`` lie in each stretch between the walls and the doors."""
    edges = [env.x_min, *sorted(env.doors), env.x_max]
    names = [f"[{a:g}, {b:g})" for a, b in zip(edges[:-1], edges[1:])]
    index = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(names) - 1)
    return {n: int((index == i).sum()) for i, n in enumerate(names)}


def report(record: dict, below: float) -> dict:
    """One cell's failed episodes, where they started, and its fitted reward's two numbers."""
    cell = Cell.from_id(record["cell_id"])
    env = preset("paper").env_config(cell.variant)
    returns = np.array(record["returns"])
    x0 = start_positions(cell, env, len(returns))
    failed = np.flatnonzero(returns < below)
    q = record.get("model_quality") or {}
    return {"cell": record["cell_id"], "mean_return": record["mean_return"], "failed": failed.tolist(),
            "failed_starts": stretches(x0[failed], env), "all_starts": stretches(x0, env),
            "goal_reward_peak": q.get("goal_reward_peak"), "open_reward_max_elsewhere": q.get("open_reward_max_elsewhere")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, required=True, help="a sweep folder (its results.jsonl)")
    p.add_argument("--variants", nargs="+", default=["rewards-only", "changed-reward"])
    p.add_argument("--methods", nargs="+", default=["delip"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--below", type=float, default=50.0, help="an episode with a return below this failed")
    p.add_argument("--out", type=Path, help="write the rows as JSON here")
    args = p.parse_args(argv)
    path = args.results / "results.jsonl"
    if not path.exists():
        print(f"{path}: not found; --results takes a sweep's folder", file=sys.stderr)
        return 2
    rows = [report(r, args.below) for r in finished(read_results(path)).values()
            if r["variant"] in args.variants and r["method"] in args.methods and r["seed"] in args.seeds]
    for row in rows:
        reward = "" if row["goal_reward_peak"] is None else (
            f"; reward at the goal {row['goal_reward_peak']:.2f}, elsewhere up to {row['open_reward_max_elsewhere']:.2f}")
        where = ", ".join(f"{k} {v}/{row['all_starts'][k]}" for k, v in row["failed_starts"].items() if v)
        print(f"{row['cell']}: {row['mean_return']:.1f}, {len(row['failed'])} failed ({where or 'none'}){reward}")
    if args.out:
        args.out.write_text(json.dumps(run_metadata(None, vars(args) | {"results": str(args.results), "out": str(args.out)}, rows=rows),
                                       indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
