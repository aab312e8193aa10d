"""Does the reward's sharp variance decide where the model's exact posterior puts the robot?

The task's rewards are deterministic, so a trained model's reward sd falls to its bound. For each
checkpoint, on the held-out episodes ``delip evaluate-model --seed S`` uses, the model's exact
posterior is scored with its reward sd raised to each ``--floors`` value at evaluation only (0:
as trained), and without the rewards at all: the R^2 of the position, the exact log-likelihood per
step, and, for the ``--top`` episodes the trained model places worst, the posterior's mass on the
true half of the corridor.

    python research/probe_reward_scale.py --model runs/first4/seed4.pt --seed 4

Measured: docs/findings.md#the-rewards-variance.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from delip_pyro.data import collect_random, data_tensors
from delip_pyro.diagnostics.alignment import align
from delip_pyro.diagnostics.quality import HELDOUT_SEED_OFFSET, exact_grid
from delip_pyro.envs import DoorsConfig
from delip_pyro.inference.init.grid_hmm import model_on_grid, smooth
from delip_pyro.inference.loading import load_model_and_guide


def floored(model, floor: float):
    """``model.reward_params`` with its sd raised to at least ``floor``."""
    reward_params = type(model).reward_params.__get__(model)

    def params(s, a):
        loc, scale = reward_params(s, a)
        return loc, scale.clamp_min(floor)

    return params


def posterior(model, grid, obs, act, rew):
    """The exact smoothing posteriors ``[N, T, G]`` and the log-likelihood per step."""
    log_p0, P, log_e = model_on_grid(model, grid, obs, act, rew)
    logp, gamma = smooth(log_p0, P, log_e, act)
    return gamma, float(logp.mean()) / act.shape[1]


def scale_rows(path: str, seed: int, episodes: int, floors: list[float], top: int) -> list[dict]:
    """One row per reward-sd floor (and one without rewards) for the checkpoint at ``path``."""
    model, _, ck = load_model_and_guide(path)
    if model.latent_dim != 1:
        raise SystemExit(f"{path}: the exact posterior needs a 1-D latent; this model's has {model.latent_dim}")
    env = DoorsConfig.from_dict(ck.get("data", {}).get("env") or {})
    data = collect_random(episodes, seed=HELDOUT_SEED_OFFSET + seed, config=env)
    obs, act, rew = data_tensors(data)
    x = data.positions.astype(np.float64)
    grid = exact_grid(model, torch.tensor([[-env.x_max], [env.x_max]]))
    trained = posterior(model, grid, obs, act, rew)
    mean = (trained[0] @ grid).numpy()
    coef = align(mean[..., None], data.positions).position_coef
    true_half = np.sign(coef[0] * grid.numpy() + coef[1])[None, None, :] == np.sign(x)[..., None]  # [N, T, G]
    worst = np.argsort(-((mean * coef[0] + coef[1] - x) ** 2).mean(1))[:top]
    rows = []
    for floor in [*floors, None]:
        if floor == 0:  # the trained model's own sd
            gamma, ll = trained
        else:
            if floor is not None:
                model.reward_params = floored(model, floor)
            gamma, ll = posterior(model, grid, obs, act, None if floor is None else rew)
            model.__dict__.pop("reward_params", None)
        r2 = align((gamma @ grid).numpy()[..., None], data.positions).r2
        mass = (gamma.numpy() * true_half).sum(-1).mean(1)
        rows.append({"model": path, "seed": seed, "reward_sd_floor": "no rewards" if floor is None else floor, "exact_r2": round(r2, 4),
                     "exact_per_step": round(ll, 3), f"worst_{top}_true_half": [round(float(mass[i]), 3) for i in worst]})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", nargs="+", required=True, help="1-D checkpoints")
    p.add_argument("--seed", type=int, nargs="+", required=True, help="the held-out seed of each checkpoint (evaluate-model's --seed)")
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--floors", type=float, nargs="+", default=[0.0, 0.02, 0.05, 0.1])
    p.add_argument("--top", type=int, default=5)
    p.add_argument("--out", default=None, help="also write the rows as JSON")
    args = p.parse_args(argv)
    if len(args.seed) != len(args.model):
        p.error(f"--seed needs one value per --model ({len(args.model)}), got {len(args.seed)}")
    if any(f < 0 for f in args.floors):
        p.error("--floors must be >= 0")
    torch.set_num_threads(1)
    rows = []
    for path, seed in zip(args.model, args.seed):
        for row in scale_rows(path, seed, args.episodes, args.floors, args.top):
            print(json.dumps(row), flush=True)
            rows.append(row)
    if args.out:
        from delip_pyro.io import atomic_write_json, run_metadata

        atomic_write_json(args.out, {"rows": rows, **run_metadata(args.seed[0], vars(args))})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
