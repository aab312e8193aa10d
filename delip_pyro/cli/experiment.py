"""``delip experiment`` (and ``scripts/run_experiment.py``): run a sweep from a preset and options."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

from ..config import add_dataclass_arguments
from ..experiments.methods import PRESETS, REGISTRY, ExperimentConfig, preset
from ..experiments.sweep import plan_cells, run_sweep, write_summaries
from . import CommandError, check_writable_folder
from . import main as cli_main


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``delip experiment``: preset, output folder, seed, backend, and overrides of every sweep setting."""
    p.add_argument("--preset", choices=sorted(PRESETS), default="quick", help="starting settings (default: quick)")
    p.add_argument("--out", help="the sweep's folder (results.jsonl, summary.csv, figures)")
    p.add_argument("--status", metavar="OUT", help="summarise the sweep in folder OUT (cells finished, failed, left, time left) and run nothing")
    p.add_argument("--summarise", metavar="OUT", help="rebuild the tables and figure of the sweep in folder OUT from its results.jsonl and run nothing")
    p.add_argument("--seed", type=int, default=None, help="run this one seed (overrides --exp-seeds)")
    p.add_argument("--resume", action="store_true", help="continue a sweep in --out: finished cells are kept")
    p.add_argument("--backend", choices=("local", "ray"), default="local", help="local process pool or a Ray cluster")
    p.add_argument("--ray-address", default=None, help="ray.init(address=...); default: a local Ray instance")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    # every ExperimentConfig field, defaulting to None so that only what is given overrides the preset
    add_dataclass_arguments(p, ExperimentConfig, prefix="exp", title="sweep settings (override the preset)")
    for action in p._actions:
        if action.dest.startswith("exp_"):
            action.default = None
            action.help = "(default: from the preset)"


def config_from_args(args: argparse.Namespace) -> ExperimentConfig:
    """The preset with the options given on the command line (and ``--seed``) applied."""
    overrides = {}
    for f in dataclasses.fields(ExperimentConfig):
        v = getattr(args, "exp_" + f.name)
        if v is not None:
            overrides[f.name] = tuple(v) if isinstance(v, list) else v
    if args.seed is not None:
        overrides["seeds"] = (args.seed,)
    return preset(args.preset, **overrides)


def run(args: argparse.Namespace) -> int:
    """Run the sweep's unfinished cells, then print where its results, summary and figure are
    (with ``--status``: only say where the sweep stands)."""
    if args.status is not None:
        from ..experiments.status import format_status, sweep_status

        print(format_status(sweep_status(args.status)))  # a folder with no sweep: a ValueError, one line
        return 0
    if args.summarise is not None:
        return _summarise(Path(args.summarise))
    if args.out is None:
        raise CommandError("--out is required (the sweep's folder), or --status OUT to summarise one")
    check_writable_folder(args.out)
    config = config_from_args(args)
    cells = plan_cells(config.variants, config.methods, config.train_episodes, config.seeds, REGISTRY)
    workers = min(config.workers, os.cpu_count() or 1)
    print(f"sweep: {len(cells)} cells ({args.preset} preset), {workers} workers, backend {args.backend} -> {args.out}")
    outcome = run_sweep(
        config, cells, REGISTRY, args.out, resume=args.resume, backend=args.backend, workers=workers,
        ray_address=args.ray_address, progress=not args.no_progress, log=lambda line: print(line, flush=True),
    )
    out = Path(args.out)
    print(f"ran {outcome.ran} cells, kept {outcome.skipped} finished ones, {len(outcome.failed)} failed")
    for cell_id in outcome.failed:
        print(f"  failed: {cell_id} (see {out / 'results.jsonl'})")
    print(f"summary: {out / 'summary.csv'}")
    if outcome.figure:
        print(f"figure:  {outcome.figure}")
    return 1 if outcome.failed else 0


def _summarise(out: Path) -> int:
    """``--summarise OUT``: the tables and figure of a sweep folder, rebuilt from its records."""
    if not (out / "results.jsonl").is_file():
        raise CommandError(f"{out}: no results.jsonl here, so there is no sweep to summarise")
    check_writable_folder(out)
    rows, figure = write_summaries(out)
    print(f"summary: {out / 'summary.csv'} ({len(rows)} rows)")
    if figure:
        print(f"figure:  {figure}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``delip experiment ARGV`` with the command line's error handling (one line, exit 2)."""
    return cli_main(["experiment", *(sys.argv[1:] if argv is None else argv)])
