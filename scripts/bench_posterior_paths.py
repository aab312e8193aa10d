"""Seconds for one redraw of Rewards-Only's posterior paths: the grid model, the forward pass, the draws.

    python scripts/bench_posterior_paths.py [--episodes 1600] [--paths 16] [--threads 1] [--seed 0]

A redraw is :func:`delip_pyro.inference.reward_states.posterior_paths` given the rewards, on a
known-good 1-D model of the task. Its parts are timed on the same episodes, and the draws two
ways: all paths at once (``sample_path_sets``, what the redraw uses) and one path at a time
(``sample_paths`` called ``--paths`` times). Measured figures: docs/findings.md#what-a-redraw-costs.
"""

from __future__ import annotations

import argparse
import time

import torch

from delip_pyro.data import collect_random, data_tensors
from delip_pyro.inference.init import grid_hmm
from delip_pyro.inference.init.exact_guide import latent_grid
from delip_pyro.inference.model import DelipModel
from delip_pyro.inference.reward_states import posterior_paths
from delip_pyro.testing import fit_reference_model


def timed(fn):
    """``(result, seconds)`` of one call of ``fn``."""
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=1600)
    p.add_argument("--paths", type=int, default=16)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.episodes < 1 or args.paths < 1 or args.threads < 1:
        p.error("--episodes, --paths and --threads must be positive")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    data = collect_random(args.episodes, seed=args.seed)
    model = DelipModel()
    fit_reference_model(model, data, steps=300, seed=args.seed)
    obs, act, rew = data_tensors(data)
    grid = latent_grid(model, 241)
    chunk = slice(0, min(500, args.episodes))  # posterior_paths works in chunks of 500 episodes
    with torch.no_grad():
        (log_p0, P, log_e), t_grid = timed(lambda: grid_hmm.model_on_grid(model, grid, obs[chunk].double(), act[chunk], rew[chunk].double()))
        alpha, t_fwd = timed(lambda: grid_hmm.forward(log_p0, P, log_e, act[chunk])[1])
        gen = torch.Generator().manual_seed(args.seed)
        _, t_sets = timed(lambda: grid_hmm.sample_path_sets(alpha, P, act[chunk], args.paths, gen))
        _, t_each = timed(lambda: [grid_hmm.sample_paths(alpha, P, act[chunk], gen) for _ in range(args.paths)])
    _, t_all = timed(lambda: posterior_paths(model, obs, act, args.paths, seed=args.seed, rew=rew))
    scale = args.episodes / (chunk.stop - chunk.start)
    print(f"episodes {args.episodes}, paths {args.paths}, threads {args.threads}, torch {torch.__version__}")
    print(f"grid model (emissions) s: {t_grid * scale:.2f}")
    print(f"forward pass s: {t_fwd * scale:.2f}")
    print(f"draws, all paths at once s: {t_sets * scale:.2f}")
    print(f"draws, one path at a time s: {t_each * scale:.2f}")
    print(f"redraw (posterior_paths) s: {t_all:.2f}")


if __name__ == "__main__":
    main()
