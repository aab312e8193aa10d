"""The ``delip`` command line (also ``python -m delip_pyro``).

Each sub-command lives beside the code it drives: a module listed in ``COMMAND_MODULES``
provides ``register(subparsers)``, which adds its parser and sets ``func(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
from pathlib import Path

from . import __version__
from .config import add_dataclass_arguments, dataclass_from_arguments
from .data import DatasetError, TrajectoryDataset, collect_random
from .envs import DoorsConfig

# Modules that add sub-commands of their own (imported when the parser is built).
COMMAND_MODULES: tuple[str, ...] = ("delip_pyro.evaluation", "delip_pyro.baselines.drqn_cli", "delip_pyro.training", "delip_pyro.diagnostics", "delip_pyro.experiments.command")


class CommandError(Exception):
    """A user-facing failure: printed as one line, exit status 2."""


def _collect(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists() and not args.force:
        raise CommandError(f"{out}: already exists; pass --force to replace it")
    config = dataclass_from_arguments(DoorsConfig, args, prefix="env")
    t0 = time.perf_counter()
    data = collect_random(args.episodes, args.seed, config, n_steps=args.steps)
    if args.no_rewards:
        data = data.without_rewards()
    data.save(out, overwrite=True)
    dt = time.perf_counter() - t0
    print(f"wrote {data.n_episodes} episodes x {data.n_steps} steps to {out} in {dt:.2f} s")
    return 0


def _info(args: argparse.Namespace) -> int:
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="delip", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"delip-pyro {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("collect", help="collect random-policy trajectories into a .npz dataset")
    p.add_argument("--episodes", type=int, required=True, help="number of episodes")
    p.add_argument("--seed", type=int, required=True, help="random seed")
    p.add_argument("--out", required=True, help="output .npz path")
    p.add_argument("--steps", type=int, default=None, help="steps per episode (default: the env's horizon)")
    p.add_argument("--no-rewards", action="store_true", help="drop the rewards (reward-free pretraining data)")
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    add_dataclass_arguments(p, DoorsConfig, prefix="env", title="environment (shared/spec/doors.md)")
    p.set_defaults(func=_collect)

    p = sub.add_parser("info", help="describe a dataset: episodes, steps, rewards, metadata")
    p.add_argument("path", help="a .npz dataset")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_info)

    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CommandError, DatasetError, FileExistsError, FileNotFoundError, ValueError) as e:
        print(f"delip {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"delip {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into a reader that stopped early (`delip info F | head`)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
