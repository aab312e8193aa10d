"""Does a baseline for the regions' score term move ``q(s_1)``'s mass off the starts the episode rules out?

The model-quality benchmark with, in the final epochs of the guide alone (the model held), the
score term of ``q(s_1)``'s region learned against ``log w - b`` instead of ``log w``, where ``b`` is
the held model's exact log-likelihood of the episode (a 1-D grid; it does not depend on the draw,
so the estimator stays unbiased). It is the best a baseline of the episode alone can do: where it
does not help, neither would a learned one.

Every argument but ``--points`` goes to ``scripts/bench_model_quality.py``; resume a copy of a run
that ends in joint training to add only the final epochs:

    cp -r runs/h64r_second_s0 runs/sb_second_s0
    python research/probe_score_baseline.py --seeds 0 --layout second --eval-episodes 500 --resume \\
        --out runs/sb_second_s0 --train '{"final_guide_epochs": 2}'
"""

from __future__ import annotations

import argparse
import runpy
import sys
import time
from pathlib import Path

import torch
from pyro.distributions.score_parts import ScoreParts

from delip_pyro.inference import tilted
from delip_pyro.inference.init.exact_guide import exact_log_likelihoods
from delip_pyro.inference.training import Trainer

BENCH = Path(__file__).resolve().parents[1] / "scripts" / "bench_model_quality.py"
_BASELINE: dict = {"b": None}  # the batch's baselines [B] while a final-phase step runs


def baselined_score_parts(self, value: torch.Tensor) -> ScoreParts:
    """The regions' score parts with ``-b * score`` folded into the entropy term: Trace_ELBO's
    surrogate ``log_r * score - entropy`` then reads ``(log_r - b) * score - log q`` (both scaled alike)."""
    parts = ORIGINAL(self, value)
    b = _BASELINE["b"]
    if not self.regions or b is None or b.shape != parts.score_function.shape:
        return parts
    return ScoreParts(parts.log_prob, parts.score_function, parts.entropy_term + b.to(parts.log_prob.dtype) * parts.score_function)


ORIGINAL = tilted.TiltedNormal.score_parts


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=241, help="the exact grid's points for the baseline")
    args, rest = p.parse_known_args(argv)
    train_epoch, svi_step = Trainer._train_epoch, Trainer._svi_step
    cache: dict = {}

    def at_the_phase_start(self, t_start):
        if self.joint_end is not None and "L" not in cache:
            t0 = time.perf_counter()
            with torch.no_grad():
                cache["L"] = exact_log_likelihoods(self.model, self.obs, self.act, self.rew, points=args.points).float()
            print(f"the final phase: the score term's baseline, the exact log-likelihood of {len(cache['L'])} episodes "
                  f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
        return train_epoch(self, t_start)

    def step(self, idx, ann, temper):
        _BASELINE["b"] = cache["L"][torch.as_tensor(idx)] if self.joint_end is not None and "L" in cache else None
        try:
            return svi_step(self, idx, ann, temper)
        finally:
            _BASELINE["b"] = None

    tilted.TiltedNormal.score_parts = baselined_score_parts
    Trainer._train_epoch, Trainer._svi_step = at_the_phase_start, step
    sys.argv = [str(BENCH), *rest]
    runpy.run_path(str(BENCH), run_name="__main__")


if __name__ == "__main__":
    main()
