"""How long must the Rewards-Only reward fit train? One paper-preset cell under other fit budgets.

Runs the cell ``rewards-only/delip/nN/sS`` of the paper preset exactly as the sweep does (the same
rewarded episodes, the same evaluation episodes), from a pretraining the sweep already built, but
with the reward fit's SVI steps and the steps between redraws of the posterior paths given here.
Paired with the sweep's own cell (same evaluation episodes), it says whether the budget changes the
return, and whether what helps is more SVI steps or more redraws (the redraws cost most of the fit).

    python research/probe_reward_budget.py --pretrained runs/paper/shared/delip-pretrain-s0 \\
        --episodes 400 --steps 800 --redraw-steps 100 --out runs/probe_budget

``--fit-seed`` restarts the reward fit alone on the same cell (the same data and evaluation episodes).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from delip_pyro import __version__
from delip_pyro.experiments import methods
from delip_pyro.experiments.methods import preset
from delip_pyro.experiments.sweep import Cell
from delip_pyro.inference import training


def _with_fit_seed(trainer_cls, fit_seed: int):
    """``trainer_cls`` with its seed argument replaced by ``fit_seed`` (the data are drawn before it is called)."""

    class FitSeeded(trainer_cls):
        def __init__(self, data, out, seed, *a, **kw):
            super().__init__(data, out, fit_seed, *a, **kw)

    return FitSeeded


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pretrained", required=True, help="a sweep's shared/delip-pretrain-sS folder (holds model.pt)")
    p.add_argument("--episodes", type=int, default=400, help="rewarded episodes of the cell")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variant", default="rewards-only", choices=("rewards-only", "changed-reward"))
    p.add_argument("--steps", type=int, default=800, help="SVI steps of the reward fit")
    p.add_argument("--redraw-steps", type=int, default=50, help="SVI steps between redraws of the posterior paths")
    p.add_argument("--redraw-after", type=int, default=0, help="SVI steps at the reward-free paths before the first redraw")
    p.add_argument("--fit-seed", type=int, default=None,
                   help="seed of the reward fit alone (reward net's start, batches, path draws); default: the cell's seed. "
                        "The data and evaluation episodes stay the cell's, so restarts of one cell can be compared")
    p.add_argument("--out", required=True, help="a folder for the cell's checkpoint and record")
    args = p.parse_args()
    pre = Path(args.pretrained)
    if not (pre / "model.pt").is_file():
        raise SystemExit(f"{pre}: no model.pt here (a sweep's shared/delip-pretrain-sS folder)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    config = preset("paper", delip_reward_max_steps=args.steps)
    base = methods._delip_train_config
    methods._delip_train_config = lambda c, mode: replace(base(c, mode), reward_redraw_steps=args.redraw_steps,
                                                                    reward_redraw_after=args.redraw_after)
    if args.fit_seed is not None:
        training.Trainer = _with_fit_seed(training.Trainer, args.fit_seed)
    cell = Cell(args.variant, "delip", args.episodes, args.seed)
    record = methods.run_delip(cell, config, {"pretrain": pre}, out / "cell")
    record.update(cell_id=cell.cell_id, steps=args.steps, redraw_steps=args.redraw_steps, redraw_after=args.redraw_after, fit_seed=args.fit_seed,
                  version=__version__)
    tag = ("" if args.fit_seed is None else f"_fit{args.fit_seed}") + (f"_after{args.redraw_after}" if args.redraw_after else "")
    path = out / f"{args.variant}_n{args.episodes}_s{args.seed}_steps{args.steps}_redraw{args.redraw_steps}{tag}.json"
    path.write_text(json.dumps(record, default=str))
    print(f"{cell.cell_id} steps {args.steps} redraw {args.redraw_steps}: return {record['mean_return']:.2f} "
          f"+- {record['stderr_return']:.2f}, fit {record['train_seconds']:.0f} s -> {path}")


if __name__ == "__main__":
    main()
