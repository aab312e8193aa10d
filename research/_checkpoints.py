"""What the probes that read trained checkpoints share: ``PATH:SEED`` arguments, and each
checkpoint's model and guide with the benchmark's fresh held-out episodes of its seed."""

from __future__ import annotations

import argparse
from collections.abc import Iterator

from delip_pyro.data import TrajectoryDataset, collect_random
from delip_pyro.diagnostics.quality import HELDOUT_SEED_OFFSET
from delip_pyro.envs.doors import layout
from delip_pyro.inference.loading import load_model_and_guide


def add_checkpoint_arguments(p: argparse.ArgumentParser, episodes: int) -> None:
    """The positional ``PATH:SEED`` checkpoints, ``--episodes`` (fresh held-out ones) and ``--layout``."""
    p.add_argument("checkpoints", nargs="+", help="PATH:SEED, the seed the checkpoint's data were drawn with")
    p.add_argument("--episodes", type=int, default=episodes, help="fresh held-out episodes (the benchmark's seeds)")
    p.add_argument("--layout", default="task")


def scored_checkpoints(args: argparse.Namespace) -> Iterator[tuple[str, int, object, object, TrajectoryDataset]]:
    """``(path, seed, model, guide, held)`` for each of ``args.checkpoints``: ``held`` is
    ``args.episodes`` fresh episodes of the seed, as ``scripts/bench_model_quality.py`` scores it."""
    env = layout(args.layout)
    for spec in args.checkpoints:
        path, seed = spec.rsplit(":", 1)
        model, guide, _ = load_model_and_guide(path)
        yield path, int(seed), model, guide, collect_random(args.episodes, seed=HELDOUT_SEED_OFFSET + int(seed), config=env)
