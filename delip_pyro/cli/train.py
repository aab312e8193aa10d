"""``delip train``: fit the DELIP model and guide with SVI (Full-Env, reward-free pretraining, Rewards-Only)."""

from __future__ import annotations

import argparse
import json

from ..checkpoint import CheckpointError
from ..config import add_dataclass_arguments, dataclass_from_arguments
from ..data import TrajectoryDataset
from ..errors import TrainingError
from ..inference.guide import GuideConfig
from ..inference.init.grid_em import GridEMConfig
from ..inference.init.start import InitConfig
from ..inference.model import ModelConfig
from ..inference.training import AUTO_TEACHER_WEIGHT, TrainConfig, Trainer
from . import CommandError, check_output

# the limits of a run; any of them given on the command line replaces the default step limit
LIMITS = ("max_epochs", "max_steps", "time_budget_s")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``delip train``: data, seed, output, and every field of the training, model,
    guide, start and grid-EM settings."""
    p.add_argument("--data", required=True, help="training dataset (.npz from `delip collect`)")
    p.add_argument("--seed", type=int, required=True, help="random seed")
    p.add_argument("--out", required=True, help="checkpoint file to write (e.g. runs/x/model.pt)")
    p.add_argument("--pretrained", default=None, help="mode rewards-only: the reward-free (pretrain) checkpoint")
    p.add_argument("--resume", action="store_true", help="continue the run stored in --out")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_dataclass_arguments(p, TrainConfig, title="training (SVI)")
    defaults = TrainConfig()
    for action in p._actions:
        if action.dest in LIMITS:
            action.default = None  # given or not: see train_config
    _help(p, "max_epochs", f"(default: {defaults.max_epochs})")
    _help(p, "max_steps", "(default when no limit is given: 400, or 800 with --mode rewards-only; 0, none, when --max-epochs or --time-budget-s is)")
    _help(p, "time_budget_s", "(default: 0, none)")
    _help(p, "lr", "(default: by the start: 3e-4 after --init-method grid-em, 3e-3 after random and for --mode rewards-only)")
    _help(p, "teacher_weight", f"the weight of the model's exact messages as the guide's teacher, beside the ELBO (default: auto, "
                               f"{AUTO_TEACHER_WEIGHT:g} for a 1-D latent with the smoother guide and the ELBO training it, else 0; "
                               f"0: the ELBO alone)")
    add_dataclass_arguments(p, ModelConfig, prefix="model", title="generative model")
    add_dataclass_arguments(p, GuideConfig, prefix="guide", title="guide")
    add_dataclass_arguments(p, InitConfig, prefix="init", title="start (random, or from a grid-EM fit)")
    add_dataclass_arguments(p, GridEMConfig, prefix="grid", title="grid EM (with --init-method grid-em)")


def run(args: argparse.Namespace) -> int:
    """Train (or resume) and print the run's summary as JSON."""
    check_output(args.out, args.force, args.resume)
    config = train_config(args)
    data = TrajectoryDataset.load(args.data)
    if config.mode in ("full", "rewards-only") and not data.has_rewards:
        raise CommandError(f"{args.data}: holds reward-free episodes; --mode {config.mode} needs rewarded ones"
                           + (" (reward-free data pretrain a model: --mode pretrain)" if config.mode == "rewards-only" else ""))
    print(config.stopping_rule(), flush=True)
    try:
        trainer = Trainer(
            data,
            args.out,
            args.seed,
            dataclass_from_arguments(ModelConfig, args, prefix="model"),
            dataclass_from_arguments(GuideConfig, args, prefix="guide"),
            config,
            pretrained=args.pretrained,
            resume=args.resume,
            force=args.force,
            progress=not args.no_progress,
            init_config=dataclass_from_arguments(InitConfig, args, prefix="init"),
            grid_config=dataclass_from_arguments(GridEMConfig, args, prefix="grid"),
        )
        print(trainer.schedule.describe(), flush=True)
        summary = trainer.run()
    except (CheckpointError, TrainingError) as e:
        raise CommandError(str(e)) from None
    print(json.dumps(summary, indent=2))
    return 0


def train_config(args: argparse.Namespace) -> TrainConfig:
    """The run's TrainConfig. With no limit given, the defaults (a step limit by the mode among them);
    with any, only the given ones and the default epochs (``--max-epochs 10000`` alone is the
    paper's length)."""
    given = {k: getattr(args, k) for k in LIMITS if getattr(args, k) is not None}
    defaults = TrainConfig()
    limits = {k: given.get(k, getattr(defaults, k)) for k in LIMITS}
    if given:
        limits["max_steps"] = given.get("max_steps", 0)
    return dataclass_from_arguments(TrainConfig, argparse.Namespace(**{**vars(args), **limits}))


def _help(p: argparse.ArgumentParser, dest: str, text: str) -> None:
    """Set the help of the option stored in ``dest``."""
    next(a for a in p._actions if a.dest == dest).help = text
