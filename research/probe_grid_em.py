"""Is the task's world the model's maximum-likelihood optimum, and does exact EM find it from a flat start?

The latent is the position on a grid, the moves are the task's own (-1 / +1 / 0, optionally clipped
at the walls), and the observation and reward maps are free per grid cell (no network, so no
inductive bias). Baum-Welch fits the maps exactly; the held-out log-likelihood of the fit is set
beside that of the task's own signals under the same moves. Where the fit ends below the truth,
the likelihood landscape has local optima even with exact inference and the right dynamics.

    python research/probe_grid_em.py --seed 0                 # linear moves, as the paper's model
    python research/probe_grid_em.py --seed 0 --clip 15       # moves clipped at the walls
    python research/probe_grid_em.py --seed 0 --init truth --smooth-start 0   # start at the task's signals

    python research/probe_grid_em.py --seed 1 --clip 15 --init truth --smooth-start 0 --init-scale 0.9
    python research/probe_grid_em.py --seed 1 --learn-moves --restarts 4 --episodes 1000

``--smooth-start`` blurs the maps after each M-step with a Gaussian kernel whose width falls to 0
over ``--smooth-iters`` (coarse to fine). ``--init-scale`` / ``--init-shift`` start at the task's
maps stretched or shifted (how wide is the truth's basin?). ``--learn-moves`` learns each action's
shift as well; ``--restarts`` keeps the best training likelihood of several initialisations.
``--anchored-first N`` fits the first N iterations on the episodes that touch a wall (a wall signal
above 0.5), which hold an absolute position; ``--grow-from`` starts from a few episodes and doubles
them. Measured results: docs/findings.md#why-the-grid-em-start.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from delip_pyro import __version__
from delip_pyro.data import collect_random, data_tensors
from delip_pyro.diagnostics.alignment import align
from delip_pyro.diagnostics.quality import HELDOUT_SEED_OFFSET
from delip_pyro.diagnostics.regions import count_doors, goal_reward_peaks, on_centres
from delip_pyro.envs import DoorsPOMDP
from delip_pyro.inference.init.grid_em import GridEMConfig, emission_log_density, fit_grid_em, wall_anchored_maps
from delip_pyro.inference.init.grid_hmm import move_matrices, resolvable_scale, smooth


def em_config(args) -> GridEMConfig:
    """The library's grid-EM settings from this probe's options."""
    return GridEMConfig(
        points=args.grid, half_width=args.half_width, log_var=args.log_var, move_log_var=args.move_log_var, clip=args.clip,
        learn_moves=args.learn_moves, init_moves_std=args.init_moves_std, freeze_moves=args.freeze_moves, iters=args.iters,
        walls_at=args.walls_at, init_noise=args.init_noise, smooth_start=args.smooth_start, smooth_iters=args.smooth_iters,
    )


def fit_em(args, obs, act, rew, grid, log_p0, start_maps, true_moves, init_seed: int) -> dict:
    """One EM run from one initialisation (:func:`delip_pyro.inference.init.grid_em.fit_grid_em`), with this
    probe's starts (the truth; the walls, anchored with the task's moves) and episode schedules."""
    config = em_config(args)
    prior_o, prior_r = obs.reshape(-1, 3).mean(0), rew.mean()
    start = None
    if args.init == "truth":
        start = start_maps
    elif args.init == "walls":
        o_map, r_map, distance = wall_anchored_maps(obs, act, rew, true_moves, grid, prior_o, prior_r, config)
        print(f"wall-anchored start: walls' frames {distance:.1f} apart", flush=True)
        start = (o_map, r_map)
    anchored = ((obs[..., 0] > 0.5) | (obs[..., 1] > 0.5)).any(1)

    def episodes_at(it: int) -> torch.Tensor:
        sub = anchored if it < args.anchored_first else torch.ones_like(anchored)
        if args.grow_from:
            sub = sub & (torch.arange(len(sub)) < args.grow_from * 2 ** (it // args.grow_every))
        return sub

    fit = fit_grid_em(obs, act, rew, log_p0, config, moves=None if args.learn_moves else true_moves, start_maps=start, seed=init_seed, episodes_at=episodes_at,
                      log=lambda line: print(f"init {init_seed}, {line}", flush=True))
    P = move_matrices(grid, fit.moves, resolvable_scale(grid, config.move_scale()), args.clip)
    return {"o_map": fit.o_map, "r_map": fit.r_map, "moves": fit.moves, "P": P, "history": fit.history, "final_ll": fit.final_ll, "init_seed": init_seed}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=2000)
    p.add_argument("--heldout-episodes", type=int, default=2000)
    p.add_argument("--iters", type=int, default=40)
    p.add_argument("--grid", type=int, default=81, help="grid points over [-HALF_WIDTH, HALF_WIDTH]")
    p.add_argument("--half-width", type=float, default=20.0, help="the grid's extent; its edges bound the latent like walls")
    p.add_argument("--log-var", type=float, default=-3.0, help="every log-variance (the paper's clamp)")
    p.add_argument("--move-log-var", type=float, default=None, help="the moves' log-variance (default: --log-var); the grid adds half a cell")
    p.add_argument("--clip", type=float, default=None, help="clip the moves' mean at +-CLIP (default: linear moves)")
    p.add_argument("--init", choices=("flat", "truth", "walls"), default="flat",
                   help="flat: global means plus noise; truth: the task's maps; walls: placed by dead reckoning from wall sightings")
    p.add_argument("--init-noise", type=float, default=0.05)
    p.add_argument("--init-scale", type=float, default=1.0, help="with --init truth: start at the task's maps stretched by this factor")
    p.add_argument("--init-shift", type=float, default=0.0, help="with --init truth: and shifted by this much (how wide is the truth's basin?)")
    p.add_argument("--init-seed", type=int, default=None, help="seed of the first initialisation (default: --seed); the data follow --seed")
    p.add_argument("--restarts", type=int, default=1, help="initialisations (seeds init-seed, init-seed + 1, ...); the best training likelihood wins")
    p.add_argument("--smooth-start", type=float, default=4.0, help="kernel width after the first M-step (0: none)")
    p.add_argument("--smooth-iters", type=int, default=30)
    p.add_argument("--learn-moves", action="store_true", help="learn each action's shift by EM (default: the task's -1 / +1 / 0)")
    p.add_argument("--init-moves-std", type=float, default=1.0, help="with --learn-moves: std of the random initial shifts")
    p.add_argument("--freeze-moves", type=int, default=10, help="with --learn-moves: iterations before the shifts learn (maps first)")
    p.add_argument("--grow-from", type=int, default=0, help="fit iteration i on the first GROW_FROM * 2^(i / GROW_EVERY) episodes (0: all)")
    p.add_argument("--grow-every", type=int, default=2)
    p.add_argument("--walls-at", type=int, default=0,
                   help="rebuild the maps from the wall sightings (as --init walls) with the moves of iteration N (1-based; 0: never), e.g. after --learn-moves found them")
    p.add_argument("--anchored-first", type=int, default=0, help="iterations on wall-touching episodes only")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="also write the result as JSON here")
    args = p.parse_args(argv)
    for name in ("half_width", "init_scale", "grow_every"):
        if not getattr(args, name) > 0:
            p.error(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if args.grow_from < 0 or args.anchored_first < 0 or args.walls_at < 0:
        p.error("--grow-from, --anchored-first and --walls-at must be >= 0")
    for name in ("episodes", "heldout_episodes", "iters", "grid", "restarts"):
        if getattr(args, name) < 1 + (name == "grid"):
            p.error(f"--{name.replace('_', '-')} must be at least {1 + (name == 'grid')}, got {getattr(args, name)}")
    torch.set_num_threads(args.threads)
    dtype = torch.float64
    data = collect_random(args.episodes, seed=args.seed)
    env, pomdp = data.env_config, DoorsPOMDP(data.env_config)
    true_moves = (-env.step_size, env.step_size, 0.0)
    obs, act, rew = (v.to(dtype) if v.is_floating_point() else v for v in data_tensors(data))
    grid = torch.linspace(-args.half_width, args.half_width, args.grid, dtype=dtype)
    sd = float(np.exp(0.5 * args.log_var))
    log_p0 = torch.log_softmax(torch.distributions.Normal(env.init_mean, env.init_std).log_prob(grid), 0)
    def task_maps(x: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        x = np.clip(x, env.x_min, env.x_max)
        return (torch.as_tensor(pomdp.signal_means(x), dtype=dtype),
                torch.as_tensor(pomdp.reward_table(x), dtype=dtype))

    true_o, true_r = task_maps(grid.numpy())
    start_maps = task_maps((grid.numpy() - args.init_shift) / args.init_scale)
    t0 = time.perf_counter()
    first = args.seed if args.init_seed is None else args.init_seed
    fits = [fit_em(args, obs, act, rew, grid, log_p0, start_maps, true_moves, first + k) for k in range(args.restarts)]
    best = max(fits, key=lambda f: f["final_ll"])
    o_map, r_map, moves, P, history = best["o_map"], best["r_map"], best["moves"], best["P"], best["history"]

    held = collect_random(args.heldout_episodes, seed=HELDOUT_SEED_OFFSET + args.seed)
    ho, ha, hr = (v.to(dtype) if v.is_floating_point() else v for v in data_tensors(held))
    ll_fit, gamma = smooth(log_p0, P, emission_log_density(ho, ha, hr, o_map, r_map, sd), ha)
    P_true = move_matrices(grid, true_moves, resolvable_scale(grid, em_config(args).move_scale()), args.clip)
    ll_true, _ = smooth(log_p0, P_true, emission_log_density(ho, ha, hr, true_o, true_r, sd), ha)
    T = ha.shape[1]
    al = align((gamma @ grid).numpy()[..., None], held.positions)
    x = np.round(np.arange(env.x_min, env.x_max + 1e-9, 0.1), 6)
    s = al.to_latent(x)[:, 0]
    door = np.interp(s, grid.numpy(), o_map[:, 2].numpy())
    goal = np.interp(s, grid.numpy(), r_map[:, 2].numpy())
    goal_peak, goal_elsewhere = goal_reward_peaks(x, goal, env)
    result = {
        "seed": args.seed, "version": __version__, "config": vars(args),
        "train_log_likelihood_per_step": history,
        "restarts": [{"init_seed": f["init_seed"], "train_log_likelihood_per_step": f["final_ll"], "moves": list(f["moves"]),
                      "doors_along_latent": on_centres(grid.numpy(), f["o_map"][:, 2].numpy())} for f in fits],
        "chosen_init_seed": best["init_seed"],
        "heldout_log_likelihood_per_step": float(ll_fit.mean() / T),
        "true_signals_log_likelihood_per_step": float(ll_true.mean() / T),
        "moves_left_right_open": list(moves),
        "doors_along_latent": on_centres(grid.numpy(), o_map[:, 2].numpy()),
        "left_wall_below": float(grid[o_map[:, 0] > 0.5].max()) if bool((o_map[:, 0] > 0.5).any()) else None,
        "right_wall_above": float(grid[o_map[:, 1] > 0.5].min()) if bool((o_map[:, 1] > 0.5).any()) else None,
        "alignment": {"r2_position_on_latent": al.r2, "slope": al.slope, "intercept": al.intercept},
        **count_doors(x, door, env.doors),
        "goal_reward_found": bool(goal_peak > 0.5 and goal_elsewhere < 0.5),
        "seconds": time.perf_counter() - t0,
    }
    print(json.dumps({k: v for k, v in result.items() if k != "train_log_likelihood_per_step"}, indent=2))
    if args.out:
        from delip_pyro.io import atomic_write_json

        atomic_write_json(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
