"""``delip drqn-train``: train the DRQN baseline, Full-Env or Rewards-Only (pretrain, then rewards).

- Full-Env: ``delip drqn-train --data full.npz --seed 0 --out runs/drqn.pt``
- Rewards-Only in one go: ``--data small.npz --pretrain-data reward_free.npz`` (the pretraining
  checkpoint goes to ``--pretrain-out``, by default ``<out>.pretrain.pt`` beside ``--out``);
  or from an existing pretraining checkpoint: ``--data small.npz --pretrained pre.pt``;
- pretraining alone: ``--data reward_free.npz`` (a dataset without rewards).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from ..checkpoint import load_checkpoint
from ..config import add_dataclass_arguments, dataclass_from_arguments
from ..data import DatasetError, TrajectoryDataset
from .drqn import CHECKPOINT_KIND, DRQNConfig


class DRQNCommandError(ValueError):
    """A bad combination of ``drqn-train`` options (printed as one line by ``delip``)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="training dataset (.npz); without rewards: pretraining only")
    p.add_argument("--seed", type=int, required=True, help="random seed (initialisation, split, mini-batches)")
    p.add_argument("--out", required=True, help="output checkpoint path")
    p.add_argument("--episodes", type=int, default=None, help="use only the first N episodes of --data")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--pretrain-data", default=None, help="Rewards-Only: reward-free dataset to pretrain on first")
    src.add_argument("--pretrained", default=None, help="Rewards-Only: start from this pretraining checkpoint")
    p.add_argument("--pretrain-out", default=None, help="where --pretrain-data's checkpoint goes (default <out>.pretrain.pt)")
    p.add_argument("--resume", action="store_true", help="continue the runs saved at --out / --pretrain-out")
    p.add_argument("--force", action="store_true", help="replace existing output checkpoints")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--eval-episodes", type=int, default=0,
                   help="after training, evaluate greedily on this many episodes (batched) beside the random agent")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_dataclass_arguments(p, DRQNConfig, title="DRQN (one epoch = one update on a mini-batch of trajectories)")


def register(subparsers) -> None:
    p = subparsers.add_parser("drqn-train", help="train the DRQN baseline on an offline dataset",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=run)


def _load(path: str, episodes: int | None = None) -> TrajectoryDataset:
    data = TrajectoryDataset.load(path)
    if episodes is not None:
        if not 2 <= episodes <= data.n_episodes:
            raise DatasetError(f"{path}: --episodes must be in 2..{data.n_episodes}, got {episodes}")
        data = data.subset(slice(0, episodes))
    return data


def _check_output(path: Path, resume: bool, force: bool) -> bool:
    """Whether to resume the run at ``path``; refuse to replace it without --force."""
    if not path.exists():
        return False
    if resume:
        return True
    if not force:
        raise DRQNCommandError(f"{path}: already exists; pass --resume to continue it or --force to replace it")
    return False


def run(args: argparse.Namespace) -> int:
    from .drqn_train import pretrained_body, train_stage  # torch-heavy: imported only when used

    if args.threads < 1:
        raise DRQNCommandError(f"--threads must be >= 1, got {args.threads}")
    if args.resume and args.force:
        raise DRQNCommandError("--resume and --force exclude each other")
    if args.pretrain_out and not args.pretrain_data:
        raise DRQNCommandError("--pretrain-out needs --pretrain-data")
    torch.set_num_threads(args.threads)
    config = dataclass_from_arguments(DRQNConfig, args)
    out = Path(args.out)
    data = _load(args.data, args.episodes)
    progress = not args.no_progress
    meta = {"data": str(args.data), "episodes": data.n_episodes}
    results = []

    if not data.has_rewards:
        if args.pretrain_data or args.pretrained:
            raise DatasetError(f"{args.data}: holds no rewards; the reward stage needs a dataset with rewards")
        resume = _check_output(out, args.resume, args.force)
        results.append(train_stage(data, config, args.seed, "pretrain", out, resume, progress=progress,
                                   extra_metadata=meta))
    else:
        resume_out = _check_output(out, args.resume, args.force)
        body, source = None, None
        if args.pretrain_data:
            pre_out = Path(args.pretrain_out) if args.pretrain_out else out.with_name(out.stem + ".pretrain" + (out.suffix or ".pt"))
            if pre_out.resolve() == out.resolve():
                raise DRQNCommandError("--pretrain-out must differ from --out")
            resume_pre = _check_output(pre_out, args.resume, args.force)
            if resume_pre and load_checkpoint(pre_out, CHECKPOINT_KIND).get("finished"):
                print(f"pretraining already finished in {pre_out}; using it")
            else:
                pre_data = _load(args.pretrain_data).without_rewards()
                results.append(train_stage(pre_data, config, args.seed, "pretrain", pre_out, resume_pre,
                                           progress=progress, extra_metadata={"data": str(args.pretrain_data)}))
                if not results[-1].finished:
                    print(f"pretraining stopped at its time limit after {results[-1].epochs} epochs; using it "
                          "(--resume would continue it)", file=sys.stderr)
            source = str(pre_out)
        elif args.pretrained:
            source = args.pretrained
        if source is not None:
            body = pretrained_body(source, config)
        results.append(train_stage(data, config, args.seed, "train", out, resume_out, init_body=body,
                                   pretrained_from=source, progress=progress, extra_metadata=meta))
        if args.eval_episodes:
            from .drqn_agent import evaluate_batched

            ev = evaluate_batched(results[-1].network, args.eval_episodes, args.seed, data.env_config,
                                  config.prev_action_reward)
            rnd = evaluate_batched(None, args.eval_episodes, args.seed, data.env_config)
            print(f"greedy DRQN over {args.eval_episodes} episodes (seed {args.seed}): mean return "
                  f"{ev['mean_return']:.2f} +- {ev['stderr_return']:.2f}, mean regret {ev['mean_regret']:.2f}; "
                  f"random agent {rnd['mean_return']:.2f} +- {rnd['stderr_return']:.2f}")
    return _report(results, 0)


def _report(results, status: int) -> int:
    for r in results:
        print(json.dumps({"stage": r.stage, "checkpoint": str(r.path), "epochs": r.epochs, "stop_reason": r.stop_reason,
                          "finished": r.finished, "seconds": round(r.seconds, 1),
                          "best_heldout_td_loss": r.best_heldout_loss}))
    return status

