"""Can a larger step make the final phase of the guide alone shorter?

The model-quality benchmark with the guide's Adam step set to ``--final-guide-lr`` when that
phase starts.

Every argument but ``--final-guide-lr`` goes to ``scripts/bench_model_quality.py``; resuming a
copy of a finished default run with ``--train '{"final_guide_epochs": 1}'`` adds only the phase:

    cp -r runs/h64r_s2 runs/flr_s2
    python research/probe_final_guide_lr.py --final-guide-lr 9e-4 --seeds 2 --eval-episodes 500 --resume \\
        --out runs/flr_s2 --train '{"final_guide_epochs": 1, "final_teacher_weight": 0.3}'
"""

from __future__ import annotations

import argparse
import runpy
import sys
from pathlib import Path

import pyro

from delip_pyro.inference.training import Trainer

BENCH = Path(__file__).resolve().parents[1] / "scripts" / "bench_model_quality.py"


def set_guide_lr(trainer: Trainer, lr: float) -> None:
    """The guide's step size in every Adam state, built or still waiting to be loaded (after a resume)."""
    store = pyro.get_param_store()
    for param, optim in trainer.optim.optim_objs.items():
        if store.param_name(param).startswith("delip_guide"):
            for group in optim.param_groups:
                group["lr"] = lr
    for name, state in trainer.optim._state_waiting_to_be_consumed.items():
        if name.startswith("delip_guide"):
            for group in state["param_groups"]:
                group["lr"] = lr


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--final-guide-lr", type=float, required=True, help="the guide's step size in the final phase")
    args, rest = p.parse_known_args(argv)
    if not args.final_guide_lr > 0:
        p.error(f"--final-guide-lr must be > 0, got {args.final_guide_lr}")
    train_epoch = Trainer._train_epoch

    def at_the_phase_start(self, t_start):
        if self.joint_end is not None and self.epoch == self.joint_end["epoch"]:
            set_guide_lr(self, args.final_guide_lr)
            print(f"the final phase: the guide's lr {args.final_guide_lr:g}", file=sys.stderr)
        return train_epoch(self, t_start)

    Trainer._train_epoch = at_the_phase_start
    sys.argv = [str(BENCH), *rest]
    runpy.run_path(str(BENCH), run_name="__main__")


if __name__ == "__main__":
    main()
