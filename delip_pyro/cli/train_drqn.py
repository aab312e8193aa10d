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

from ..baselines.drqn.agent import DRQNAgent
from ..baselines.drqn.network import CHECKPOINT_KIND, DRQNConfig
from ..baselines.drqn.train import pretrained_body, train_stage
from ..checkpoint import load_checkpoint
from ..config import add_dataclass_arguments, dataclass_from_arguments
from ..data import DatasetError, TrajectoryDataset
from ..evaluation import evaluate_agent
from ..planning.agents import RandomAgent
from . import CommandError, check_output


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``delip drqn-train``: data, seed, outputs, the Rewards-Only sources, and the DRQN's settings."""
    p.description = __doc__
    p.formatter_class = argparse.RawDescriptionHelpFormatter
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
                   help="after training, evaluate greedily on this many episodes beside the random agent")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_dataclass_arguments(p, DRQNConfig, title="DRQN (one epoch = one update on a mini-batch of trajectories)")


def _load(path: str, episodes: int | None = None) -> TrajectoryDataset:
    """The dataset at ``path``, or its first ``episodes`` episodes."""
    data = TrajectoryDataset.load(path)
    if episodes is not None:
        if not 2 <= episodes <= data.n_episodes:
            raise DatasetError(f"{path}: --episodes must be in 2..{data.n_episodes}, got {episodes}")
        data = data.subset(slice(0, episodes))
    return data


def _check_output(path: Path, resume: bool, force: bool) -> bool:
    """Whether to resume the run at ``path``; refuse to replace it without --force, or an output
    that cannot be written."""
    check_output(path, force, resume)
    return path.exists() and resume


def run(args: argparse.Namespace) -> int:
    """Train the stages the options ask for, then report each as one JSON line."""
    _check_options(args)
    out = Path(args.out)
    resume_out = _check_output(out, args.resume, args.force)
    torch.set_num_threads(args.threads)
    config = dataclass_from_arguments(DRQNConfig, args)
    data = _load(args.data, args.episodes)
    meta = {"data": str(args.data), "episodes": data.n_episodes}
    if not data.has_rewards:
        if args.pretrain_data or args.pretrained:
            raise DatasetError(f"{args.data}: holds no rewards; the reward stage needs a dataset with rewards")
        return _report([train_stage(data, config, args.seed, "pretrain", out, resume_out, progress=not args.no_progress,
                                    extra_metadata=meta)])
    results, source = _pretraining(args, config, out)
    body = pretrained_body(source, config) if source is not None else None
    results.append(train_stage(data, config, args.seed, "train", out, resume_out, init_body=body,
                               pretrained_from=source, progress=not args.no_progress, extra_metadata=meta))
    if args.eval_episodes:
        _evaluate(results[-1].network, config, args.eval_episodes, args.seed, data.env_config)
    return _report(results)


def _check_options(args: argparse.Namespace) -> None:
    """Refuse option combinations that cannot work, before any data is read."""
    if args.threads < 1:
        raise CommandError(f"--threads must be >= 1, got {args.threads}")
    if args.resume and args.force:
        raise CommandError("--resume and --force exclude each other")
    if args.pretrain_out and not args.pretrain_data:
        raise CommandError("--pretrain-out needs --pretrain-data")


def _pretraining(args: argparse.Namespace, config: DRQNConfig, out: Path) -> tuple[list, str | None]:
    """Rewards-Only's pretraining: run (or reuse) it for ``--pretrain-data``, or take ``--pretrained``;
    returns the stages run and the checkpoint the body comes from (None: Full-Env)."""
    if args.pretrained:
        return [], args.pretrained
    if not args.pretrain_data:
        return [], None
    pre_out = Path(args.pretrain_out) if args.pretrain_out else out.with_name(out.stem + ".pretrain" + (out.suffix or ".pt"))
    if pre_out.resolve() == out.resolve():
        raise CommandError("--pretrain-out must differ from --out")
    resume_pre = _check_output(pre_out, args.resume, args.force)
    if resume_pre and load_checkpoint(pre_out, CHECKPOINT_KIND).get("finished"):
        print(f"pretraining already finished in {pre_out}; using it")
        return [], str(pre_out)
    pre_data = _load(args.pretrain_data).without_rewards()
    result = train_stage(pre_data, config, args.seed, "pretrain", pre_out, resume_pre,
                         progress=not args.no_progress, extra_metadata={"data": str(args.pretrain_data)})
    if not result.finished:
        print(f"pretraining stopped at its time limit after {result.epochs} epochs; using it "
              "(--resume would continue it)", file=sys.stderr)
    return [result], str(pre_out)


def _evaluate(network, config: DRQNConfig, episodes: int, seed: int, env) -> None:
    """Print the greedy DRQN's and the random agent's returns on the same ``episodes`` (the evaluation loop)."""
    ev = evaluate_agent(DRQNAgent(network, config.prev_action_reward), episodes, seed, env, progress=False)
    rnd = evaluate_agent(RandomAgent(), episodes, seed, env, progress=False)
    print(f"greedy DRQN over {episodes} episodes (seed {seed}): mean return "
          f"{ev['mean_return']:.2f} +- {ev['stderr_return']:.2f}, mean regret {ev['mean_regret']:.2f}; "
          f"random agent {rnd['mean_return']:.2f} +- {rnd['stderr_return']:.2f}")


def _report(results) -> int:
    """One JSON line per stage run: where it stopped, why, and its best held-out TD loss."""
    for r in results:
        print(json.dumps({"stage": r.stage, "checkpoint": str(r.path), "epochs": r.epochs, "stop_reason": r.stop_reason,
                          "finished": r.finished, "seconds": round(r.seconds, 1),
                          "best_heldout_td_loss": r.best_heldout_loss}))
    return 0
