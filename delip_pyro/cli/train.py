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
from ..inference.training import TrainConfig, Trainer
from . import CommandError, check_output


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
    add_dataclass_arguments(p, ModelConfig, prefix="model", title="generative model")
    add_dataclass_arguments(p, GuideConfig, prefix="guide", title="guide")
    add_dataclass_arguments(p, InitConfig, prefix="init", title="start (random, or from a grid-EM fit)")
    add_dataclass_arguments(p, GridEMConfig, prefix="grid", title="grid EM (with --init-method grid-em)")


def run(args: argparse.Namespace) -> int:
    """Train (or resume) and print the run's summary as JSON."""
    check_output(args.out, args.force, args.resume)
    config = dataclass_from_arguments(TrainConfig, args)
    data = TrajectoryDataset.load(args.data)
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
        summary = trainer.run()
    except (CheckpointError, TrainingError) as e:
        raise CommandError(str(e)) from None
    print(json.dumps(summary, indent=2))
    return 0
