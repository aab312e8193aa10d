"""Is the one-draw gap's tail a lottery at the first step? For each checkpoint (a 1-D latent), on
the held-out episodes ``delip evaluate-model --seed S`` scores: ``--draws`` guide paths per episode,
each split by where its ``s_1`` lands. A draw is *stray* when the model's exact ``p(s_1 | the
episode)`` holds less than ``--floor`` of its mass within ``--near`` units of that ``s_1``. It prints
the share of draws that stray, the share of the gap (exact log-likelihood less the mean log weight)
they carry, the gap without them, and the episodes where the guide's ``q(s_1)`` puts mass the exact
posterior does not: how much, and what a stray draw costs there.

    python research/probe_start_draws.py runs/h64_s3/seed3.pt:3 --draws 64

``--training N`` scores the first N of the checkpoint's own training episodes instead.

Measured: docs/findings.md#the-first-steps-lottery.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from delip_pyro import __version__
from delip_pyro.data import data_tensors
from delip_pyro.inference.init.exact_guide import exact_log_likelihoods
from delip_pyro.posterior import draws_by_site

from _checkpoints import add_checkpoint_arguments, scored_checkpoints
from delip_pyro.envs.doors import layout
from probe_guide_misplaced import start_posteriors, training_episodes


def _near_mass(grid: np.ndarray, exact: np.ndarray, at: np.ndarray, near: float) -> np.ndarray:
    """The exact posterior's mass within ``near`` of each point ``at [k, B]``: ``exact [B, G]`` -> ``[k, B]``."""
    cdf = np.concatenate([np.zeros((exact.shape[0], 1)), np.cumsum(exact, -1)], -1)  # [B, G + 1]
    lo = np.searchsorted(grid, at - near, side="left")  # [k, B]
    hi = np.searchsorted(grid, at + near, side="right")
    rows = np.arange(exact.shape[0])[None, :]
    return cdf[rows, hi] - cdf[rows, lo]


def draws_by_start(model, guide, obs, act, rew, draws: int, seed: int, points: int, near: float, floor: float) -> dict:
    """Per draw: its log weight and whether its ``s_1`` strays; per episode: the exact log-likelihood
    and ``q(s_1)``'s mass where the exact posterior has (almost) none."""
    B = act.shape[0]
    around = guide.sample_states(obs, act, rew if guide.config.reward_input else None, mean=True)
    grid, exact, q = start_posteriors(model, guide, obs, act, rew, around, points)
    near_each = _near_mass(grid, exact, np.broadcast_to(grid[:, None], (grid.size, B)), near).T  # [B, G]
    stray_q = (q * (near_each < floor)).sum(-1)
    torch.manual_seed(seed)
    log_w, s1 = [], []
    chunk = max(1, 2048 // draws)
    for b in range(0, B, chunk):
        sl = slice(b, b + chunk)
        parts, first = _weights_and_starts(model, guide, obs[sl], act[sl], None if rew is None else rew[sl], draws)
        log_w.append(parts)
        s1.append(first)
    log_w, s1 = np.concatenate(log_w, 1), np.concatenate(s1, 1)  # [k, B]
    stray = _near_mass(grid, exact, s1, near) < floor
    exact_ll = exact_log_likelihoods(model, obs, act, rew, points=points).numpy()
    return {"log_w": log_w, "stray": stray, "exact": exact_ll, "stray_q": stray_q}


@torch.no_grad()
def _weights_and_starts(model, guide, obs, act, rew, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``k`` draws per episode: their log weights ``log p(o, r, s | a) - log q(s | o, r, a)`` and
    their ``s_1``, each ``[k, B]``."""
    parts, states = draws_by_site(model, guide, obs, act, rew, k, use_rewards=rew is not None)
    return sum(parts.values()).numpy(), states[:, :, 0, 0].double().numpy()


def summarise(path: str, r: dict, T: int, top: int) -> dict:
    """The gap split by stray draws (nats per step), and the episodes whose ``q(s_1)`` strays most."""
    gap_draws = (r["exact"][None, :] - r["log_w"]) / T  # [k, B]
    k = gap_draws.shape[0]
    gap = gap_draws.mean(0)
    stray = r["stray"]
    kept = np.where(stray, np.nan, gap_draws)
    order = np.argsort(-gap)[:top]
    return {
        "model": path, "episodes": int(gap.size), "draws": int(k),
        "gap_mean": round(float(gap.mean()), 3),
        "stray_draws": round(float(stray.mean()), 4),
        "episodes_with_a_stray_draw": int(stray.any(0).sum()),
        "stray_share_of_gap": round(float((gap_draws * stray).sum() / gap_draws.sum()), 3),
        # the mean over episodes of their draws that land where the exact posterior is (episodes with none left out)
        "gap_of_kept_draws": round(float(np.nanmean(np.nanmean(kept[:, ~stray.all(0)], 0))), 3),
        "q_stray_mass": {"mean": round(float(r["stray_q"].mean()), 4), "episodes_over_1pct": int((r["stray_q"] > 0.01).sum())},
        "worst": [{"episode": int(i), "gap": round(float(gap[i]), 2), "stray_draws": int(stray[:, i].sum()),
                   "q_stray_mass": round(float(r["stray_q"][i]), 3),
                   "stray_draw_gap": round(float(gap_draws[stray[:, i], i].mean()), 1) if stray[:, i].any() else None,
                   "kept_draw_gap": round(float(gap_draws[~stray[:, i], i].mean()), 2) if (~stray[:, i]).any() else None}
                  for i in order],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_checkpoint_arguments(p, 500)
    p.add_argument("--draws", type=int, default=64)
    p.add_argument("--points", type=int, default=961, help="the exact grid's points")
    p.add_argument("--near", type=float, default=1.0, help="a draw's neighbourhood, in latent units")
    p.add_argument("--floor", type=float, default=1e-3, help="a stray draw's neighbourhood holds less exact mass than this")
    p.add_argument("--top", type=int, default=8)
    p.add_argument("--training", type=int, default=0, metavar="N",
                   help="score the first N of the checkpoint's own training episodes instead (a fit, or a generalisation?)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.draws < 1 or args.episodes < 1 or args.training < 0:
        p.error("--draws and --episodes must be >= 1, --training >= 0")
    rows = []
    for path, seed, model, guide, held in scored_checkpoints(args):
        if model.latent_dim != 1:
            raise SystemExit(f"{path}: the exact posterior needs a 1-D latent; this model's has {model.latent_dim}")
        if args.training:
            held = training_episodes(seed, args.training, layout(args.layout))
        obs, act, rew = data_tensors(held, "cpu", with_rewards=True)
        r = draws_by_start(model, guide, obs, act, rew, args.draws, seed, args.points, args.near, args.floor)
        rows.append(summarise(path, r, held.n_steps, args.top))
        print(json.dumps(rows[-1]), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"rows": rows, "args": vars(args), "version": __version__}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
