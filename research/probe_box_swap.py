"""Where does a trained guide's gap sit, and how much of it is the transition's box?

For each ``delip train`` checkpoint (1-D latent, bounded transition): the held-out gap per episode
(exact log-likelihood on a fine grid less the ELBO, the mean of ``--draws`` guide draws), its
share in the worst tenth of episodes and in episodes where the robot pushes against a wall
(a reward of -1). Then the start's box fit (``init.start.fit_box``, on training episodes 2,000-2,500
of the checkpoint's seed) moves the walls in, nothing retrained, and the same figures are printed
again. The guide reads its move from the model, so it follows the new walls at once.

    python research/probe_box_swap.py runs/hyb_s0/seed0.pt:0 runs/hyb_s1/seed1.pt:1 --episodes 200
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from delip_pyro import __version__
from delip_pyro.data import collect_random, data_tensors
from delip_pyro.envs.doors import layout
from delip_pyro.inference.init.exact_guide import exact_log_likelihoods
from delip_pyro.inference.init.start import InitConfig, fit_box
from delip_pyro.posterior import log_marginal_likelihood

from _checkpoints import add_checkpoint_arguments, scored_checkpoints


def figures(model, guide, held, pressed, draws: int, points: int, seed: int) -> dict:
    """Exact, ELBO (the mean of ``draws`` guide draws per episode) and gap per step, the median
    episode's gap per step and where the gap sits."""
    obs, act, rew = data_tensors(held, "cpu", with_rewards=True)
    exact = exact_log_likelihoods(model, obs, act, rew, points=points, chunk=50).numpy()
    with torch.no_grad():
        gap = exact - log_marginal_likelihood(model, guide, held, n_particles=draws, seed=seed)["elbo"]
    n, T = act.shape
    worst = np.sort(gap)[::-1][: max(1, n // 10)]
    return {"exact": round(exact.sum() / (n * T), 3), "elbo": round((exact - gap).sum() / (n * T), 3), "gap": round(gap.sum() / (n * T), 3),
            "median_episode_gap": round(float(np.median(gap)) / T, 3), "worst_tenth_share": round(float(worst.sum() / gap.sum()), 2),
            "wall_episodes_share": round(float(gap[pressed].sum() / gap.sum()), 2), "wall_episodes": round(float(pressed.mean()), 2)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_checkpoint_arguments(p, episodes=200)
    p.add_argument("--draws", type=int, default=2)
    p.add_argument("--points", type=int, default=961, help="grid points of the exact likelihood (241 is coarse for a transition sd of 0.08)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    env = layout(args.layout)
    for path, seed, model, guide, held in scored_checkpoints(args):
        pressed = (held.rewards < -0.5).any(1)
        row = {"checkpoint": path, "seed": seed, "walls": [float(model.transition.low.detach()[0]), float(model.transition.high.detach()[0])]}
        row["before"] = figures(model, guide, held, pressed, args.draws, args.points, seed)
        train = collect_random(2500, seed=seed, config=env)
        to, ta, tr = data_tensors(train, "cpu", with_rewards=True)
        box = fit_box(model, to[2000:].double(), ta[2000:], tr[2000:].double(), InitConfig())
        row["fitted_walls"] = [box["low"], box["high"]]
        row["after"] = figures(model, guide, held, pressed, args.draws, args.points, seed)
        row["version"] = __version__
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
