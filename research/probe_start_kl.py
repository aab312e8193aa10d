"""Does the exact reverse KL of ``q(s_1)`` keep the guide's first step off the starts the episode rules out?

The model-quality benchmark with, in the final epochs of the guide alone (the model held), the
term ``--start-kl`` times ``KL(q(s_1) || p(s_1 | episode))`` beside the ELBO, both on the grid:
the held model's exact ``p(s_1 | episode)`` for every training episode once when the phase starts
(forward-backward, ``--points`` points), the guide's ``q(s_1)`` for the batch at each step. The
ELBO's own gradient for the mass of a start region is a score term, noisy; this one is exact.

Every argument but ``--start-kl`` and ``--points`` goes to ``scripts/bench_model_quality.py``;
resume a copy of a run that ends in joint training to add only the final epochs:

    cp -r runs/h64r_second_s0 runs/skl_second_s0
    python research/probe_start_kl.py --start-kl 1 --seeds 0 --layout second --eval-episodes 500 --resume \\
        --out runs/skl_second_s0 --train '{"final_guide_epochs": 2}'
"""

from __future__ import annotations

import argparse
import runpy
import sys
import time
from pathlib import Path

import torch

from delip_pyro.inference.init.exact_guide import latent_grid
from delip_pyro.inference.init.grid_hmm import model_on_grid, smooth
from delip_pyro.inference.objectives import auxiliary_svi
from delip_pyro.inference.training import Trainer

BENCH = Path(__file__).resolve().parents[1] / "scripts" / "bench_model_quality.py"
LOG_FLOOR = -69.0  # log 1e-30: where the exact posterior has no mass


@torch.no_grad()
def exact_starts(model, obs, act, rew, points: int, chunk: int = 400) -> tuple[torch.Tensor, torch.Tensor]:
    """The grid ``[G]`` and the model's exact ``log p(s_1 | episode)`` on it ``[N, G]`` (normalised there)."""
    grid = latent_grid(model, points)
    out = []
    for i in range(0, len(act), chunk):
        sl = slice(i, i + chunk)
        _, gamma = smooth(*model_on_grid(model, grid, obs[sl].double(), act[sl], None if rew is None else rew[sl].double()), act[sl])
        out.append(torch.log(gamma[:, 0].clamp_min(1e-300)).clamp_min(LOG_FLOOR).float())
    return grid, torch.cat(out)


def start_kl(guide, grid: torch.Tensor, log_p: torch.Tensor, obs, act, rew) -> torch.Tensor:
    """``KL(q(s_1) || p(s_1 | episode))`` per episode ``[B]``, both normalised on ``grid``."""
    q = guide.start_distribution(obs, act, rew if guide.config.reward_input else None)
    log_q = torch.log_softmax(q.log_prob(grid.to(obs.dtype)[:, None, None]).T, -1)  # [B, G]
    return (log_q.exp() * (log_q - log_p)).sum(-1)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--start-kl", type=float, required=True, help="the term's weight")
    p.add_argument("--points", type=int, default=241, help="the exact grid's points")
    args, rest = p.parse_known_args(argv)
    if not args.start_kl > 0 or args.points < 11:
        p.error("--start-kl must be > 0 and --points >= 11")
    make_svi, svi_step = Trainer._make_svi, Trainer._svi_step
    state: dict = {}

    def phase_svi(self):
        if self.joint_end is None:
            return make_svi(self)
        self._svi_exact, self._svi_final = self._exact_phase(), True
        if "log_p" not in state:
            t0 = time.perf_counter()
            state["grid"], state["log_p"] = exact_starts(self.model, self.obs, self.act, self.rew, args.points)
            print(f"the final phase: exact p(s_1 | episode) of {len(state['log_p'])} episodes ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)

        def extra(act, n_total):
            i = state["index"]
            kl = start_kl(self.guide, state["grid"], state["log_p"][i], self.obs[i], self.act[i], None if self.rew is None else self.rew[i])
            return (n_total / len(i)) * kl.sum()

        return auxiliary_svi(self._model_fn, self._guide_fn, self.optim, extra, args.start_kl)

    def step(self, idx, ann, temper):
        state["index"] = torch.as_tensor(idx)
        return svi_step(self, idx, ann, temper)

    Trainer._make_svi, Trainer._svi_step = phase_svi, step
    sys.argv = [str(BENCH), *rest]
    runpy.run_path(str(BENCH), run_name="__main__")


if __name__ == "__main__":
    main()
