"""How often does a posterior's 90 % band hold the true position? The guide's, its model's exact
posterior's and the task's own model's, on the same fresh held-out episodes, beside the model's
motion noise in units of position (the task's is 0.1).

A guide whose band covers less than its model's exact posterior does is the guide's fault; a model
whose exact posterior covers less than the task's own model does is overconfident.

    python research/probe_band_coverage.py runs/quality/seed0.pt:0 --episodes 100

Measured: docs/findings.md#how-wide-the-bands-should-be.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import torch

from delip_pyro import __version__
from delip_pyro.envs.doors import layout
from delip_pyro.posterior import band_coverage, exact_inference_data, position_map, posterior_inference_data

from _checkpoints import add_checkpoint_arguments, scored_checkpoints
from probe_true_posterior import task_posterior


def task_model_inference_data(held, env, n_draws: int, points: int, seed: int):
    """Draws from the task's own model's exact marginals ``p(x_t | episode)``, laid out as
    :func:`exact_inference_data`'s (the latent is the position)."""
    import arviz as az

    grid, gamma = task_posterior(held, env, rewards=True, points=points)
    g, G = grid.numpy(), grid.numel()
    cdf = np.cumsum(gamma.numpy(), -1).reshape(-1, G)  # [B T, G]
    rows = np.arange(len(cdf))[:, None]
    # one sorted array for every step: step i's normalised cdf lies in (i, i + 1]
    flat = (cdf / cdf[:, -1:] + rows).ravel()
    rng = np.random.default_rng(seed)
    u = rng.random((len(cdf), n_draws)) + rows
    cells = np.minimum(np.searchsorted(flat, u) - rows * G, G - 1)  # [B T, n_draws]
    shape = gamma.shape[:-1] + (n_draws,)
    draws = g[cells].reshape(shape) + (g[1] - g[0]) * (rng.random(shape) - 0.5)  # [B, T, n_draws]
    B, T = held.actions.shape
    return az.from_dict(
        posterior={"latent_path": np.moveaxis(draws, -1, 0)[None, ..., None]},
        constant_data={"positions": held.positions, "actions": held.actions},
        coords={"episode": np.arange(B), "time": np.arange(T), "latent": [0]},
        dims={"latent_path": ["episode", "time", "latent"], "positions": ["episode", "time"], "actions": ["episode", "time"]},
    )


def summary(cover: dict) -> dict:
    per = cover["coverage_per_episode"]
    return {"coverage": round(cover["coverage"], 3), "episode_min": min(per), "episode_median": float(np.median(per)),
            "median_width": round(cover["median_width"], 3), "median_error_of_mean": round(cover["median_error_of_mean"], 3)}


def set_motion_sd(model, held, sd: float, points: int, seed: int) -> None:
    """Set the model's transition sd (every action) to ``sd`` units of position, by the slope of its
    exact posterior's alignment on ``held``: what a model's overconfident move costs its band."""
    slope = abs(float(position_map(exact_inference_data(model, held, n_draws=20, points=points, seed=seed))[0][0]))
    with torch.no_grad():
        model.transition.log_var.fill_(2 * math.log(sd / slope))


def coverages(model, guide, held, env, hdi_prob: float, n_draws: int, points: int, seed: int) -> dict:
    """The three bands' coverage on ``held``, and the model's motion noise per action in position units."""
    guide_data = posterior_inference_data(model, guide, held, n_draws=n_draws, seed=seed)
    exact_data = exact_inference_data(model, held, n_draws=n_draws, points=points, seed=seed)
    task_data = task_model_inference_data(held, env, n_draws, points, seed)
    slope = abs(float(position_map(exact_data)[0][0]))
    with torch.no_grad():
        s = torch.zeros(model.config.n_actions, 1)
        sd = model.transition_params(s, torch.arange(s.shape[0]))[1][:, 0]
    return {"guide": summary(band_coverage(guide_data, hdi_prob)), "exact": summary(band_coverage(exact_data, hdi_prob)),
            "task_model": summary(band_coverage(task_data, hdi_prob)),
            "motion_sd_in_position": [round(float(v) * slope, 4) for v in sd], "task_motion_sd": env.motion_noise}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_checkpoint_arguments(p, episodes=100)
    p.add_argument("--hdi-prob", type=float, default=0.9)
    p.add_argument("--draws", type=int, default=100, help="posterior draws per episode")
    p.add_argument("--points", type=int, default=961, help="grid points of the exact posteriors")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--motion-sd", type=float, default=None,
                   help="set the model's motion noise to this sd in units of position first (evaluation only; the guide reads the model's move)")
    args = p.parse_args(argv)
    if not 0 < args.hdi_prob < 1:
        p.error(f"--hdi-prob must be in (0, 1), got {args.hdi_prob}")
    if args.draws < 2:
        p.error(f"--draws must be >= 2, got {args.draws}")
    if args.motion_sd is not None and not args.motion_sd > 0:
        p.error(f"--motion-sd must be > 0, got {args.motion_sd}")
    torch.set_num_threads(1)
    env = layout(args.layout)
    for path, seed, model, guide, held in scored_checkpoints(args):
        if args.motion_sd is not None:
            set_motion_sd(model, held, args.motion_sd, args.points, args.seed)
        row = coverages(model, guide, held, env, args.hdi_prob, args.draws, args.points, args.seed)
        print(json.dumps({"checkpoint": path, "seed": seed, "layout": args.layout, "episodes": args.episodes,
                          "hdi_prob": args.hdi_prob, "motion_sd_set": args.motion_sd, **row, "version": __version__}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
