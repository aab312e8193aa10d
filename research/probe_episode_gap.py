"""Where does a checkpoint's variational gap lie, episode by episode?

For each checkpoint, on the held-out episodes ``delip evaluate-model --seed S`` uses (or ``--data``):
the exact log-likelihood, the IWAE bound and the ELBO (the mean log-weight of the same ``--particles``
draws) per episode. It prints the gap's mean, its median episode, the share the worst ``--top``
episodes carry and the gap without them, the episodes that start against a wall, and the worst
episodes with their start positions and, per step, what each of the model's sites (observations,
rewards, transition) and the guide's entropy term adds to their ELBO, beside the median episode's
(where a misplaced draw's cost sits). Then the same for the position's error: each episode's mean
squared error of the aligned exact posterior mean and of the guide's mean path, and the share of
the R^2's shortfall the worst episodes carry.

    python research/probe_episode_gap.py --model runs/trv13/seed3.pt --seed 3

Measured: docs/findings.md#the-models-emission-at-the-first-step.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from delip_pyro import __version__
from delip_pyro.data import TrajectoryDataset, collect_random, data_tensors
from delip_pyro.diagnostics.alignment import align
from delip_pyro.diagnostics.quality import HELDOUT_SEED_OFFSET, exact_state_means
from delip_pyro.envs import DoorsConfig
from delip_pyro.inference.init.exact_guide import exact_log_likelihoods
from delip_pyro.inference.loading import load_model_and_guide
from delip_pyro.posterior import log_marginal_likelihood, log_weights_by_site


def position_errors(model, guide, data: TrajectoryDataset, top: int, tensors: tuple | None = None) -> dict:
    """Per episode, the squared error of the aligned exact posterior mean and of the guide's mean
    path: the R^2 of each, and the share of its shortfall the worst ``top`` episodes carry
    (``tensors``: ``data_tensors(data)``, if the caller has them)."""
    obs, act, rew = tensors or data_tensors(data)
    x = data.positions.reshape(len(act), -1).astype(np.float64)
    with torch.no_grad():
        guide_states = guide.sample_states(obs, act, rew if guide.config.reward_input else None, mean=True)
        exact_states, _ = exact_state_means(model, obs, act, rew, around=guide_states)
    out = {}
    for name, states in (("exact", exact_states), ("guide", guide_states)):
        s = states.numpy()
        coef = np.asarray(align(s, data.positions).position_coef)
        err = ((s @ coef[:-1] + coef[-1]) - x) ** 2
        per_episode = err.mean(1)
        worst = np.argsort(-per_episode)[:top]
        out[name] = {"r2": float(1 - err.mean() / x.var()), f"worst_{top}_share": float(per_episode[worst].sum() / per_episode.sum()),
                     "median_episode_mse": float(np.median(per_episode)),
                     "worst": [{"episode": int(i), "x0": round(float(x[i, 0]), 2), "mse": round(float(per_episode[i]), 1)} for i in worst]}
    return out


SITE_GROUPS = {"obs": "observations", "reward": "rewards", "s": "transition", "q:s": "entropy"}


@torch.no_grad()
def site_terms(model, guide, obs, act, rew, particles: int, seed: int) -> dict[str, np.ndarray]:
    """Per episode ``[B]``, the mean over ``particles`` guide draws of each model site group's log
    density (observations, rewards, the transition with the start) and of ``-log q`` (the guide's
    entropy term), in nats per step: the ELBO's parts, which sum to it."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        parts = log_weights_by_site(model, guide, obs, act, rew, particles, use_rewards=rew is not None)
    B, T = act.shape
    out = {group: torch.zeros(particles, B, dtype=torch.float64) for group in SITE_GROUPS.values()}  # a group without sites (no rewards) stays 0
    for name, lw in parts.items():
        out[SITE_GROUPS[name.split("_")[0]]] += lw
    return {k: (v.mean(0) / T).numpy() for k, v in out.items()}


def episode_gaps(path: str, seed: int, episodes: int, particles: int, top: int, data_path: str | None) -> dict:
    """The per-episode gaps of one checkpoint, summarised (nats per step)."""
    model, guide, ck = load_model_and_guide(path)
    if model.latent_dim != 1:
        raise SystemExit(f"{path}: the exact likelihood needs a 1-D latent; this model's has {model.latent_dim}")
    env = DoorsConfig.from_dict(ck.get("data", {}).get("env") or {})
    data = TrajectoryDataset.load(data_path) if data_path else collect_random(episodes, HELDOUT_SEED_OFFSET + seed, env)
    T = data.n_steps
    obs, act, rew = data_tensors(data)
    exact = exact_log_likelihoods(model, obs, act, rew).numpy() / T
    with torch.no_grad():
        lml = log_marginal_likelihood(model, guide, data, n_particles=particles, seed=seed)
    iwae, elbo = np.asarray(lml["iwae"]) / T, np.asarray(lml["elbo"]) / T
    gap = exact - elbo
    worst = np.argsort(-gap)[:top]
    # the worst episodes' sites, by fresh draws (the ELBO above is by the likelihood estimate's own)
    sites = site_terms(model, guide, obs[worst], act[worst], rew[worst] if rew is not None else None, particles, seed)
    typical = site_terms(model, guide, obs, act, rew, 1, seed)
    rest = np.setdiff1d(np.arange(len(gap)), worst)
    x0 = data.positions.reshape(len(gap), -1)[:, 0]
    at_wall = np.abs(x0) >= env.x_max - env.step_size
    return {
        "model": path, "episodes": len(gap), "particles": particles,
        "gap_mean": float(gap.mean()), "iwae_gap_mean": float((exact - iwae).mean()),
        "gap_median": float(np.median(gap)), "iwae_minus_elbo_median": float(np.median(iwae - elbo)),
        f"worst_{top}_share": float(gap[worst].sum() / gap.sum()), f"gap_without_worst_{top}": float(gap[rest].mean()),
        "wall_start_episodes": int(at_wall.sum()),
        "wall_start_gap_mean": float(gap[at_wall].mean()) if at_wall.any() else None,
        "gap_without_wall_starts": float(gap[~at_wall].mean()),
        "median_episode_sites": {k: float(np.median(v)) for k, v in typical.items()},
        "worst": [{"episode": int(i), "x0": round(float(x0[i]), 2), "gap": round(float(gap[i]), 2),
                   "iwae_gap": round(float(exact[i] - iwae[i]), 2), "sites": {k: round(float(v[j]), 2) for k, v in sites.items()}}
                  for j, i in enumerate(worst)],
        "position": position_errors(model, guide, data, top, (obs, act, rew)),
    }


def _rounded(obj):
    """``obj`` with every float rounded to 3 places, for printing."""
    if isinstance(obj, dict):
        return {k: _rounded(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_rounded(v) for v in obj]
    return round(obj, 3) if isinstance(obj, float) else obj


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", nargs="+", required=True, help="checkpoints written by `delip train` (1-D latents)")
    p.add_argument("--seed", type=int, default=0, help="the held-out episodes' seed, as evaluate-model's --seed")
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--data", default=None, help="held-out dataset (.npz) instead of fresh episodes")
    p.add_argument("--particles", type=int, default=64)
    p.add_argument("--top", type=int, default=5)
    p.add_argument("--num-threads", type=int, default=1)
    p.add_argument("--out", default=None, help="also write the results as JSON")
    args = p.parse_args(argv)
    for name in ("episodes", "particles", "top"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(args.num_threads)
    rows = []
    for path in args.model:
        r = episode_gaps(path, args.seed, args.episodes, args.particles, args.top, args.data)
        rows.append(r)
        print(json.dumps(_rounded(r)))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"version": __version__, "seed": args.seed, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
