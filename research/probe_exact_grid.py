"""How many grid points does the exact likelihood need? For each ``delip train`` checkpoint (1-D
latent): the model's exact held-out log-likelihood per step, and its seconds, on grids of several
sizes, on the benchmark's fresh episodes of the checkpoint's seed.

    python research/probe_exact_grid.py runs/quality/seed0.pt:0 runs/quality/seed1.pt:1 --points 241 481 961 1921
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from delip_pyro import __version__
from delip_pyro.data import data_tensors
from delip_pyro.diagnostics.quality import exact_state_means

from _checkpoints import add_checkpoint_arguments, scored_checkpoints


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_checkpoint_arguments(p, episodes=500)
    p.add_argument("--points", type=int, nargs="+", default=[241, 481, 961, 1921])
    args = p.parse_args(argv)
    if min(args.points) < 3:
        p.error(f"--points must be >= 3, got {min(args.points)}")
    torch.set_num_threads(1)
    for path, seed, model, guide, held in scored_checkpoints(args):
        obs, act, rew = data_tensors(held, "cpu", with_rewards=True)
        around = guide.sample_states(obs, act, rew if guide.config.reward_input else None, mean=True)
        row = {"checkpoint": path, "seed": seed, "episodes": args.episodes, "version": __version__}
        for n in args.points:
            t0 = time.perf_counter()
            ll = exact_state_means(model, obs, act, rew, around=around, n_grid=n)[1]
            row[str(n)] = {"per_step": round(ll, 4), "seconds": round(time.perf_counter() - t0, 1)}
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
