"""``delip collect``: random-policy trajectories of the task into a ``.npz`` dataset."""

from __future__ import annotations

import argparse
import time

from ..config import add_dataclass_arguments, dataclass_from_arguments
from ..data import collect_random
from ..envs import DoorsConfig
from . import check_output


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``delip collect``: size, seed, output, and every task parameter."""
    p.add_argument("--episodes", type=int, required=True, help="number of episodes")
    p.add_argument("--seed", type=int, required=True, help="random seed")
    p.add_argument("--out", required=True, help="output .npz path")
    p.add_argument("--steps", type=int, default=None, help="steps per episode (default: the env's horizon)")
    p.add_argument("--no-rewards", action="store_true", help="drop the rewards (reward-free pretraining data)")
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    add_dataclass_arguments(p, DoorsConfig, prefix="env", title="environment (docs/task.md)")


def run(args: argparse.Namespace) -> int:
    """Collect, then write the dataset atomically."""
    out = check_output(args.out, args.force)
    config = dataclass_from_arguments(DoorsConfig, args, prefix="env")
    t0 = time.perf_counter()
    data = collect_random(args.episodes, args.seed, config, n_steps=args.steps)
    if args.no_rewards:
        data = data.without_rewards()
    data.save(out, overwrite=True)
    dt = time.perf_counter() - t0
    print(f"wrote {data.n_episodes} episodes x {data.n_steps} steps to {out} in {dt:.2f} s")
    return 0
