"""Where does the guide's R^2 fall short of the model's own exact posterior's? Per held-out episode,
the guide's squared error of position (its mean path, aligned) less the exact posterior means'
(aligned on their own), the share of that excess in the worst episodes, and for each of the worst
the first step at which the two part by more than ``--part`` units and their distance at a few steps.
With ``--start``, also where the episode starts: the total-variation distance between the guide's
q(s_1) and the model's exact p(s_1 | the whole episode) on the grid, over all episodes and for each
of the worst, with the exact posterior's modes.

    python research/probe_guide_misplaced.py runs/quality/seed4.pt:4 --episodes 500 --worst 12 --start
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from delip_pyro import __version__
from delip_pyro.data import collect_random, data_tensors
from delip_pyro.diagnostics.alignment import align
from delip_pyro.diagnostics.quality import exact_grid, exact_state_means
from delip_pyro.envs.doors import OPEN, layout
from delip_pyro.inference.init.grid_hmm import model_on_grid, smooth

from _checkpoints import add_checkpoint_arguments, scored_checkpoints


@torch.no_grad()
def start_posteriors(model, guide, obs, act, rew, around: torch.Tensor, points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid ``[G]``, the model's exact p(s_1 | o, r, a) ``[B, G]`` and the guide's q(s_1) ``[B, G]``
    (its density on the grid, normalised there), for a 1-D model."""
    grid = exact_grid(model, around, points)
    _, gamma = smooth(*model_on_grid(model, grid, obs, act, rew), act)
    q = guide.start_distribution(obs, act, rew)
    log_q = q.log_prob(grid.to(guide.s0.dtype)[:, None, None]).T.double()  # [B, G]
    return grid.numpy(), gamma[:, 0].numpy(), torch.softmax(log_q, -1).numpy()


def _modes(grid: np.ndarray, p: np.ndarray, floor: float = 0.05) -> list[list[float]]:
    """The local maxima of ``p [G]`` that hold at least ``floor`` of the mass within 1 unit, as ``[at, mass]``."""
    peaks = np.flatnonzero((p[1:-1] >= p[:-2]) & (p[1:-1] > p[2:])) + 1
    out = [[round(float(grid[i]), 1), round(float(p[np.abs(grid - grid[i]) <= 1.0].sum()), 2)] for i in peaks]
    return [m for m in out if m[1] >= floor]


def start_rows(grid, exact, q, order) -> tuple[dict, list[dict]]:
    """Total variation between q(s_1) and the exact p(s_1 | all) over every episode, and per episode of ``order``."""
    tv = 0.5 * np.abs(exact - q).sum(-1)
    mean = lambda p: p @ grid  # noqa: E731
    rows = [{"episode": int(i), "tv": round(float(tv[i]), 3), "exact_modes": _modes(grid, exact[i]),
             "guide_modes": _modes(grid, q[i]), "means_apart": round(float(mean(q[i]) - mean(exact[i])), 2)} for i in order]
    return {"tv_median": round(float(np.median(tv)), 3), "tv_mean": round(float(tv.mean()), 3),
            "tv_over_0_5": round(float((tv > 0.5).mean()), 3)}, rows


def cues(positions: np.ndarray, actions: np.ndarray, rewards: np.ndarray, doors, halfwidth: float) -> dict:
    """What one episode (``positions [T]``, ``actions [T]``, ``rewards [T]``) can be placed by: the doors
    it stands in front of, how often it opens at one, and whether it meets the goal or a wall."""
    at = np.abs(positions[:, None] - np.asarray(doors)[None]) < halfwidth  # [T, doors]
    return {"doors_visited": [float(d) for d, seen in zip(doors, at.any(0)) if seen],
            "opens_at_a_door": int(((actions == OPEN) & at.any(1)).sum()),
            "goal_reward": bool((rewards > 0.5).any()), "pushes_a_wall": bool((rewards < -0.5).any())}


def misplaced(model, guide, held, worst: int, part: float, points: int, start: bool = False, env=None) -> dict:
    """The excess of the guide's per-episode squared error over the exact posterior's, and the worst
    episodes (with their :func:`cues` where the layout ``env`` is given); ``start``: with
    :func:`start_rows` beside them."""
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
                     "apart_at": {str(t): round(float(d[t]), 1) for t in sorted({0, 10, 50, len(d) - 1}) if t < len(d)},
                     **({"pushes_a_wall": bool((held.rewards[i] < -0.5).any())} if env is None else
                        cues(x[i], held.actions[i], held.rewards[i], env.doors, env.door_halfwidth))})
    out = {"guide_r2": round(ag.r2, 4), "exact_r2": round(ae.r2, 4),
           "worst_10_share": round(float(ranked[:10].sum() / excess.sum()), 2), "worst_25_share": round(float(ranked[:25].sum() / excess.sum()), 2),
           "worst": rows}
    if start:
        out["start_all"], out["start_worst"] = start_rows(*start_posteriors(model, guide, obs, act, rew, g, points),
                                                          [r["episode"] for r in rows])
    return out


def training_episodes(seed: int, n: int, env, episodes: int = 8000, holdout: float = 0.1):
    """The first ``n`` training episodes of a benchmark run of ``seed``: its ``episodes`` collected as
    ``scripts/bench_model_quality.py`` does, split as ``delip train`` splits them (``holdout``)."""
    train, _ = collect_random(episodes, seed=seed, config=env).split(holdout, seed=seed)
    return train.subset(slice(0, n))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_checkpoint_arguments(p, episodes=500)
    p.add_argument("--worst", type=int, default=12)
    p.add_argument("--part", type=float, default=2.0, help="units of position at which the two paths count as apart")
    p.add_argument("--points", type=int, default=481, help="grid points of the exact posterior")
    p.add_argument("--start", action="store_true", help="also compare q(s_1) with the exact p(s_1 | the episode)")
    p.add_argument("--training", type=int, default=0, metavar="N",
                   help="score the first N of the checkpoint's own training episodes instead (the benchmark's "
                        "8,000 of its seed, less delip train's held-out tenth), to tell a fit from a generalisation")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    for path, seed, model, guide, held in scored_checkpoints(args):
        if args.training:
            held = training_episodes(seed, args.training, layout(args.layout))
        print(json.dumps({"checkpoint": path, "seed": seed, **misplaced(model, guide, held, args.worst, args.part, args.points, args.start, layout(args.layout)),
                          "version": __version__}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
