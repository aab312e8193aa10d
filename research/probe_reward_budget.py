"""How long must the Rewards-Only reward fit train? One paper-preset cell under other fit budgets.

Runs the cell ``rewards-only/delip/nN/sS`` of the paper preset exactly as the sweep does (the same
rewarded episodes, the same evaluation episodes), from a pretraining the sweep already built, but
with the reward fit's SVI steps and the steps between redraws of the posterior paths given here.
Paired with the sweep's own cell (same evaluation episodes), it says whether the budget changes the
return, and whether what helps is more SVI steps or more redraws (the redraws cost most of the fit).

    python research/probe_reward_budget.py --pretrained runs/paper/shared/delip-pretrain-s0 \\
        --episodes 400 --steps 800 --redraw-steps 100 --out runs/probe_budget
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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pretrained", required=True, help="a sweep's shared/delip-pretrain-sS folder (holds model.pt)")
    p.add_argument("--episodes", type=int, default=400, help="rewarded episodes of the cell")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variant", default="rewards-only", choices=("rewards-only", "changed-reward"))
    p.add_argument("--steps", type=int, default=800, help="SVI steps of the reward fit")
    p.add_argument("--redraw-steps", type=int, default=50, help="SVI steps between redraws of the posterior paths")
    p.add_argument("--out", required=True, help="a folder for the cell's checkpoint and record")
    args = p.parse_args()
    pre = Path(args.pretrained)
    if not (pre / "model.pt").is_file():
        raise SystemExit(f"{pre}: no model.pt here (a sweep's shared/delip-pretrain-sS folder)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    config = preset("paper", delip_reward_max_steps=args.steps)
    base = methods._delip_train_config
    methods._delip_train_config = lambda c, mode: replace(base(c, mode), reward_redraw_steps=args.redraw_steps)
    cell = Cell(args.variant, "delip", args.episodes, args.seed)
    record = methods.run_delip(cell, config, {"pretrain": pre}, out / "cell")
    record.update(cell_id=cell.cell_id, steps=args.steps, redraw_steps=args.redraw_steps, version=__version__)
    path = out / f"{args.variant}_n{args.episodes}_s{args.seed}_steps{args.steps}_redraw{args.redraw_steps}.json"
    path.write_text(json.dumps(record, default=str))
    print(f"{cell.cell_id} steps {args.steps} redraw {args.redraw_steps}: return {record['mean_return']:.2f} "
          f"+- {record['stderr_return']:.2f}, fit {record['train_seconds']:.0f} s -> {path}")


if __name__ == "__main__":
    main()
