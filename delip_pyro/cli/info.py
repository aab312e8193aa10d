"""``delip info``: what a dataset holds (episodes, steps, actions, rewards, metadata)."""

from __future__ import annotations

import argparse
import json

from ..data import TrajectoryDataset


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``delip info``: the dataset, and JSON output."""
    p.add_argument("path", help="a .npz dataset")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    """Print the dataset's summary, as text or JSON."""
    data = TrajectoryDataset.load(args.path)
    summary = data.summary()
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
        return 0
    print(f"{args.path}: {summary['episodes']} episodes x {summary['steps']} steps")
    print(f"  actions (left, right, open): {summary['action_fractions']}")
    if data.has_rewards:
        print(
            f"  return per episode: mean {summary['return_mean']:.3f}, std {summary['return_std']:.3f}, "
            f"min {summary['return_min']:.1f}, max {summary['return_max']:.1f}"
        )
        print(
            f"  steps with reward > 0: {summary['positive_reward_steps']}, "
            f"< 0: {summary['negative_reward_steps']}"
        )
    else:
        print("  rewards: none (reward-free dataset)")
    meta = summary["metadata"]
    print(f"  seed {meta.get('seed')}, policy {meta.get('policy')}, schema {meta.get('schema_version')}, "
          f"written by delip-pyro {meta.get('package_version')}")
    print(f"  env: {json.dumps(meta.get('env', {}), sort_keys=True)}")
    return 0
