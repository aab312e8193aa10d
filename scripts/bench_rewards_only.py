"""Rewards-Only and the moved goal against their targets: one pretrained model per seed (8,000
reward-free episodes), the reward learned from few rewarded episodes, DELIP against DRQN
Rewards-Only on the same data, 100 evaluation episodes at 2,000 simulations.

    python scripts/bench_rewards_only.py --out runs/rewards_only --resume

It runs through the sweep engine (``delip experiment``'s), so an interrupted run continues with
``--resume`` and the finished cells are kept. It prints one line per cell, then the targets:
Rewards-Only DELIP at each size against 80 and against DRQN + 10, the moved goal (``--moved-sizes``,
goal at door 1) against the standard goal, and the reward fit's minutes. Measured figures:
docs/findings.md#where-rewards-only-learns-the-reward.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from delip_pyro.experiments.methods import REGISTRY, ExperimentConfig
from delip_pyro.experiments.summary import finished, read_results
from delip_pyro.experiments.sweep import Cell, plan_cells, run_sweep


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--sizes", type=int, nargs="+", default=[100, 400], help="rewarded episodes of the Rewards-Only cells")
    p.add_argument("--moved-sizes", type=int, nargs="*", default=[400], help="rewarded episodes of the moved-goal cells")
    p.add_argument("--methods", nargs="+", default=["delip", "drqn"])
    p.add_argument("--reward-states", choices=("posterior", "guide"), default="posterior", help="where DELIP learns the reward")
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--simulations", type=int, default=2000)
    p.add_argument("--pretrain-episodes", type=int, default=8000)
    p.add_argument("--drqn-epochs", type=int, default=1500, help="DRQN's update budget, pretraining and each cell")
    p.add_argument("--workers", type=int, default=1, help="cells (and pretrainings) run at once")
    p.add_argument("--out", default="runs/rewards_only")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--results", type=Path, help="run nothing: read the cells from this sweep folder's results.jsonl "
                   "(e.g. results/paper, the paper preset's) and print their lines and the targets")
    args = p.parse_args(argv)
    if args.results is not None:
        return _report_from(args.results, args)
    config = ExperimentConfig(
        variants=("rewards-only", "changed-reward"), methods=tuple(args.methods), train_episodes=tuple(sorted(set(args.sizes) | set(args.moved_sizes))),
        seeds=tuple(args.seeds), eval_episodes=args.eval_episodes, simulations=args.simulations, pretrain_episodes=args.pretrain_episodes,
        # delip train's own step limits; the budgets are safety nets only
        delip_max_steps=400, delip_pretrain_max_steps=400, delip_reward_max_steps=800, delip_time_budget_s=1800.0, delip_pretrain_time_budget_s=3600.0,
        delip_reward_states=args.reward_states, drqn_max_epochs=args.drqn_epochs, drqn_pretrain_max_epochs=args.drqn_epochs,
        drqn_time_limit_s=1800.0, workers=args.workers,
    )
    cells = _cells(args)
    print(f"{len(cells)} cells -> {args.out}", flush=True)
    outcome = run_sweep(config, cells, REGISTRY, args.out, resume=args.resume, workers=args.workers, progress=True)
    _report(cells, _finished(Path(args.out) / "results.jsonl"), args)
    return 1 if outcome.failed else 0


def _cells(args) -> list[Cell]:
    """The cells of the targets for ``--methods`` and ``--seeds``."""
    sizes = tuple(sorted(set(args.sizes) | set(args.moved_sizes)))
    return [c for c in plan_cells(("rewards-only", "changed-reward"), tuple(args.methods), sizes, tuple(args.seeds), REGISTRY) if _wanted(c, args)]


def _finished(path: Path) -> dict[str, dict]:
    """The latest finished record of each cell in the ``results.jsonl`` at ``path``."""
    return finished(read_results(path))


def _report_from(folder: Path, args) -> int:
    """The targets read from a finished sweep's records: the wanted cells of ``--seeds`` and ``--methods``."""
    path = folder / "results.jsonl"
    if not path.exists():
        print(f"{path}: not found; --results takes a sweep's folder", file=sys.stderr)
        return 2
    cells = _cells(args)
    print(f"{len(cells)} cells from {path}", flush=True)
    _report(cells, _finished(path), args)
    return 0


def _report(cells: list[Cell], ok: dict[str, dict], args) -> None:
    """One line per cell, then the targets."""
    for c in cells:
        r = ok.get(c.cell_id)
        if r is None:
            print(f"{c.cell_id}: failed or missing")
            continue
        print(f"{c.cell_id}: return {r['mean_return']:.2f} +- {r['stderr_return']:.2f}, regret {r['mean_regret']:.2f}, "
              f"train {r['train_seconds'] / 60:.2f} min")
    _targets([ok[c.cell_id] for c in cells if c.cell_id in ok], args)


def _wanted(cell: Cell, args) -> bool:
    """The cells of the targets: Rewards-Only at ``--sizes``, the moved goal at ``--moved-sizes``."""
    return cell.train_episodes in (args.sizes if cell.variant == "rewards-only" else args.moved_sizes)


def _targets(records: list[dict], args) -> None:
    """Mean over seeds (+- standard error over seeds) per cell kind, and the targets' verdicts."""
    by = defaultdict(list)
    for r in records:
        by[(r["variant"], r["method"], r["train_episodes"])].append(r)
    mean = {}
    for key, rs in sorted(by.items()):
        x = np.array([r["mean_return"] for r in rs])
        se = x.std(ddof=1) / math.sqrt(len(x)) if len(x) > 1 else float("nan")
        mean[key] = x.mean()
        fit = max(r["train_seconds"] for r in rs) / 60
        print(f"{key[0]} {key[1]} n={key[2]}: {x.mean():.2f} +- {se:.2f} over {len(x)} seeds {np.round(x, 2).tolist()}; slowest fit {fit:.2f} min")
    returns = {(r["variant"], r["method"], r["train_episodes"], r["seed"]): r["mean_return"] for r in records}
    for n in args.sizes:
        d = [returns[k] for k in returns if k[:3] == ("rewards-only", "delip", n)]
        if d:
            print(f"target rewards-only n={n}: DELIP {np.mean(d):.2f} over {len(d)} seeds (target >= 80: {'met' if np.mean(d) >= 80 else 'not met'})"
                  + _paired(returns, ("rewards-only", "drqn", n), ("rewards-only", "delip", n), "against DRQN", lambda x: x.mean() >= 10, "mean >= +10"))
    for n in args.moved_sizes:
        print(f"target moved goal n={n}: DELIP"
              + _paired(returns, ("rewards-only", "delip", n), ("changed-reward", "delip", n), "against the standard goal",
                        lambda x: abs(x.mean()) <= 10, "mean within 10"))


def _paired(returns: dict, base: tuple, other: tuple, what: str, passes, rule: str) -> str:
    """``other - base`` on the seeds that have both: mean +- standard error over seeds, each seed's, the verdict."""
    seeds = sorted(k[3] for k in returns if k[:3] == other and (*base, k[3]) in returns)
    if not seeds:
        return f" ({what}: no seed has both)"
    x = np.array([returns[(*other, s)] - returns[(*base, s)] for s in seeds])
    se = x.std(ddof=1) / math.sqrt(len(x)) if len(x) > 1 else float("nan")
    per_seed = ", ".join(f"s{s} {v:+.2f}" for s, v in zip(seeds, x))
    return f", {x.mean():+.2f} +- {se:.2f} {what} over {len(x)} seeds ({per_seed}; target {rule}: {'met' if passes(x) else 'not met'})"

if __name__ == "__main__":
    raise SystemExit(main())
