"""Where does the guide's R^2 fall short of the model's own exact posterior's? Per held-out episode,
the guide's squared error of position (its mean path, aligned) less the exact posterior means'
(aligned on their own), the share of that excess in the worst episodes, and for each of the worst
the first step at which the two part by more than ``--part`` units and their distance at a few steps.

    python research/probe_guide_misplaced.py runs/quality/seed4.pt:4 --episodes 500 --worst 12
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from delip_pyro import __version__
from delip_pyro.data import data_tensors
from delip_pyro.diagnostics.alignment import align
from delip_pyro.diagnostics.quality import exact_state_means

from _checkpoints import add_checkpoint_arguments, scored_checkpoints


def misplaced(model, guide, held, worst: int, part: float, points: int) -> dict:
    """The excess of the guide's per-episode squared error over the exact posterior's, and the worst episodes."""
    obs, act, rew = data_tensors(held, "cpu", with_rewards=True)
    g = guide.sample_states(obs, act, rew if guide.config.reward_input else None, mean=True)
    e, _ = exact_state_means(model, obs, act, rew, around=g, n_grid=points)
    ag, ae = align(g.numpy(), held.positions), align(e.numpy(), held.positions)
    pg, pe, x = ag.to_position(g.numpy()), ae.to_position(e.numpy()), held.positions
    excess = ((pg - x) ** 2).mean(1) - ((pe - x) ** 2).mean(1)
    ranked = np.sort(excess)[::-1]
    rows = []
    for i in np.argsort(-excess)[:worst]:
        d = pg[i] - pe[i]
        off = np.flatnonzero(np.abs(d) > part)
        rows.append({"episode": int(i), "excess": round(float(excess[i]), 1), "start": round(float(x[i, 0]), 1),
                     "first_step_apart": int(off[0]) if off.size else None,
                     "apart_at": {str(t): round(float(d[t]), 1) for t in (0, 10, 50, len(d) - 1)},
                     "pushes_a_wall": bool((held.rewards[i] < -0.5).any())})
    return {"guide_r2": round(ag.r2, 4), "exact_r2": round(ae.r2, 4),
            "worst_10_share": round(float(ranked[:10].sum() / excess.sum()), 2), "worst_25_share": round(float(ranked[:25].sum() / excess.sum()), 2),
            "worst": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_checkpoint_arguments(p, episodes=500)
    p.add_argument("--worst", type=int, default=12)
    p.add_argument("--part", type=float, default=2.0, help="units of position at which the two paths count as apart")
    p.add_argument("--points", type=int, default=481, help="grid points of the exact posterior")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    for path, seed, model, guide, held in scored_checkpoints(args):
        print(json.dumps({"checkpoint": path, "seed": seed, **misplaced(model, guide, held, args.worst, args.part, args.points),
                          "version": __version__}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
