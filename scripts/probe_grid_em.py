"""Is the task's world the model's maximum-likelihood optimum, and does exact EM find it from a flat start?

The latent is the position on a grid, the moves are the task's own (-1 / +1 / 0, optionally clipped
at the walls), and the observation and reward maps are free per grid cell (no network, so no
inductive bias). Baum-Welch fits the maps exactly; the held-out log-likelihood of the fit is set
beside that of the task's own signals under the same moves. Where the fit ends below the truth,
the likelihood landscape has local optima even with exact inference and the right dynamics.

    python scripts/probe_grid_em.py --seed 0                 # linear moves, as the paper's model
    python scripts/probe_grid_em.py --seed 0 --clip 15       # moves clipped at the walls
    python scripts/probe_grid_em.py --seed 0 --init truth --smooth-start 0   # start at the task's signals

    python scripts/probe_grid_em.py --seed 1 --clip 15 --init truth --smooth-start 0 --init-scale 0.9
    python scripts/probe_grid_em.py --seed 1 --learn-moves --restarts 4 --episodes 1000

``--smooth-start`` blurs the maps after each M-step with a Gaussian kernel whose width falls to 0
over ``--smooth-iters`` (coarse to fine). ``--init-scale`` / ``--init-shift`` start at the task's
maps stretched or shifted (how wide is the truth's basin?). ``--learn-moves`` learns each action's
shift as well; ``--restarts`` keeps the best training likelihood of several initialisations.
``--anchored-first N`` fits the first N iterations on the episodes that touch a wall (a wall signal
above 0.5), which hold an absolute position; ``--grow-from`` starts from a few episodes and doubles
them. Measured results: README, model section, "Session 4".
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from delip_pyro import __version__
from delip_pyro.data import collect_random
from delip_pyro.diagnostics import HELDOUT_SEED_OFFSET, align, count_doors, goal_reward_peaks, on_regions
from delip_pyro.envs import DoorsPOMDP
from delip_pyro.grid_hmm import move_matrices, resolvable_scale, smooth
from delip_pyro.training import data_tensors


def emission_log_density(obs, act, rew, o_map, r_map, sd: float) -> torch.Tensor:
    """``log p(o_t, r_t | s_t = cell)`` ``[B, T, G]`` for per-cell signal means ``o_map [G, 3]`` and
    reward means ``r_map [G, A]``, every standard deviation ``sd``."""
    log_e = torch.distributions.Normal(o_map, sd).log_prob(obs[:, :, None, :]).sum(-1)
    return log_e + torch.distributions.Normal(r_map.T[act], sd).log_prob(rew[..., None])


def m_step(gamma, obs, act, rew, prior_o, prior_r, n_actions: int, pseudo: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior-weighted means per cell from ``gamma [B, T, G]``; ``pseudo`` counts of the global
    means keep unvisited cells defined."""
    w = gamma.sum((0, 1))
    o_map = (torch.einsum("btg,btk->gk", gamma, obs) + pseudo * prior_o) / (w[:, None] + pseudo)
    onehot = torch.nn.functional.one_hot(act, n_actions).to(gamma.dtype)
    wa = torch.einsum("btg,bta->ga", gamma, onehot)
    r_map = (torch.einsum("btg,bta,bt->ga", gamma, onehot, rew) + pseudo * prior_r) / (wa + pseudo)
    return o_map, r_map


def blur(grid: torch.Tensor, values: torch.Tensor, width: float) -> torch.Tensor:
    """``values [G, K]`` smoothed along the grid by a normalised Gaussian kernel of ``width``."""
    if width <= 0:
        return values
    k = torch.exp(-0.5 * ((grid[:, None] - grid[None, :]) / width) ** 2)
    return (k / k.sum(1, keepdim=True)) @ values


def door_regions(grid: np.ndarray, signal: np.ndarray, threshold: float = 0.5) -> list:
    """Centres of the grid's runs with ``signal > threshold``."""
    return [round(0.5 * (a + b), 2) for a, b in on_regions(grid, signal, threshold)]


def move_sd(args) -> float:
    """The moves' standard deviation before the grid's widening."""
    return float(np.exp(0.5 * (args.log_var if args.move_log_var is None else args.move_log_var)))


def wall_anchored_maps(obs, act, rew, moves, grid, prior_o, prior_r, bin_width: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """An informed start ``(o_map [G, 3], r_map [G, A])`` from the wall signals, the task's only
    unambiguous landmarks: each episode's steps are placed by dead reckoning (``moves``) from its
    last left-wall or right-wall sighting (or back from its first), one frame per wall; the
    frames' distance is the one under which their signals agree best, and the corridor is
    centred on 0 (the prior's gauge). Signals and rewards are then averaged per grid cell."""
    B, T = act.shape
    disp = torch.cat([torch.zeros(B, 1, dtype=grid.dtype), torch.as_tensor(moves, dtype=grid.dtype)[act[:, :-1]].cumsum(1)], 1)
    wall = obs[..., :2] > 0.5  # [B, T, 2]: left, right
    t_idx = torch.arange(T).expand(B, T)
    frames = []  # per wall: offsets from the wall sighting [B, T] and a mask of the steps placed
    for k in range(2):
        seen = wall[..., k]
        has = seen.any(1)
        first = torch.where(has, seen.int().argmax(1), torch.full((B,), T))
        last = torch.where(has, T - 1 - seen.flip(1).int().argmax(1), torch.full((B,), -1))
        any_wall = wall.any(-1)
        # after the last sighting, until the next contact with either wall; before the first, back to t = 1
        nxt = torch.where(any_wall & (t_idx > last[:, None]), t_idx, torch.full_like(t_idx, T)).min(1).values
        after = has[:, None] & (t_idx > last[:, None]) & (t_idx < nxt[:, None])
        prev = torch.where(any_wall & (t_idx < first[:, None]), t_idx, torch.full_like(t_idx, -1)).max(1).values
        before = has[:, None] & (t_idx < first[:, None]) & (t_idx > prev[:, None])
        ref = torch.where(after, disp.gather(1, last.clamp(0, T - 1)[:, None]).expand(B, T), disp.gather(1, first.clamp(0, T - 1)[:, None]).expand(B, T))
        frames.append((disp - ref, after | before | seen))
    # moves learned mirrored (left = +) put the left wall on the latent's right: search in the mirror
    orient = 1.0 if float(frames[0][0][frames[0][1]].mean()) >= 0 else -1.0
    frames = [(orient * off, mask) for off, mask in frames]
    edges = torch.arange(-45.0, 45.0 + 1e-9, bin_width, dtype=grid.dtype)

    def binned(offset, mask, values):  # per-bin sums and counts of values [B, T, K]
        i = torch.bucketize(offset[mask], edges).clamp(1, len(edges) - 1) - 1
        sums = torch.zeros(len(edges) - 1, values.shape[-1], dtype=grid.dtype).index_add_(0, i, values[mask])
        return sums, torch.bincount(i, minlength=len(edges) - 1).to(grid.dtype)

    sig_l, n_l = binned(*frames[0], obs)  # every signal: a wrong distance puts one wall inside the other's frame
    sig_r, n_r = binned(*frames[1], obs)
    centres = 0.5 * (edges[1:] + edges[:-1])
    best, best_w = -float("inf"), None
    for shift in range(int(8 / bin_width), int(60 / bin_width)):  # right frame = left frame + shift bins
        a, b = slice(shift, None), slice(None, len(centres) - shift)
        w = torch.minimum(n_l[a], n_r[b])
        if w.sum() < 50:
            continue
        diff = ((sig_l[a] / n_l[a, None].clamp_min(1) - sig_r[b] / n_r[b, None].clamp_min(1)) ** 2).sum(-1)
        score = -float((w * diff).sum() / w.sum())
        if score > best:
            best, best_w = score, shift * bin_width
    if best_w is None:
        raise ValueError("too few episodes touch both walls' frames to place them; use more episodes")
    x_left, x_right = -best_w / 2, best_w / 2
    pos = torch.full((B, T), float("nan"), dtype=grid.dtype)
    pos = torch.where(frames[0][1], x_left + frames[0][0], pos)
    pos = torch.where(frames[1][1] & torch.isnan(pos), x_right + frames[1][0], pos)
    placed = ~torch.isnan(pos)
    pos = orient * pos
    cell = (pos[placed] - grid[0]) / (grid[1] - grid[0])
    cell = cell.round().long().clamp(0, len(grid) - 1)
    G = len(grid)
    onehot = torch.nn.functional.one_hot(act[placed], 3).to(grid.dtype)
    # sums and counts per cell, spread over a cell's width: dead-reckoned positions from one wall
    # all share one fraction of a cell, and would leave every other cell empty
    sums = blur(grid, torch.zeros(G, 3, dtype=grid.dtype).index_add_(0, cell, obs[placed]), bin_width)
    n = blur(grid, torch.bincount(cell, minlength=G).to(grid.dtype)[:, None], bin_width)
    r_sums = blur(grid, torch.zeros(G, 3, dtype=grid.dtype).index_add_(0, cell, onehot * rew[placed][:, None]), bin_width)
    na = blur(grid, torch.zeros(G, 3, dtype=grid.dtype).index_add_(0, cell, onehot), bin_width)
    o_map = (sums + prior_o) / (n + 1)
    r_map = (r_sums + prior_r) / (na + 1)
    print(f"wall-anchored start: walls' frames {best_w:.1f} apart, {int(placed.sum())} of {B * T} steps placed", flush=True)
    return o_map, r_map


def fit_em(args, obs, act, rew, grid, log_p0, prior_o, prior_r, start_maps, true_moves, init_seed: int) -> dict:
    """One EM run from one initialisation: the maps ``[G, 3]``, ``[G, A]``, the moves, their
    matrices and the training log-likelihood per step of each iteration."""
    torch.manual_seed(init_seed)
    dtype, G = grid.dtype, len(grid)
    sd = float(np.exp(0.5 * args.log_var))
    moves = true_moves
    if args.init == "truth":
        o_map, r_map = (m.clone() for m in start_maps)
    elif args.init == "walls":
        o_map, r_map = wall_anchored_maps(obs, act, rew, moves, grid, prior_o, prior_r)
    else:
        o_map = prior_o + args.init_noise * torch.randn(G, 3, dtype=dtype)
        r_map = prior_r + args.init_noise * torch.randn(G, len(moves), dtype=dtype)
    if args.learn_moves:
        moves = tuple((args.init_moves_std * torch.randn(len(moves), dtype=dtype)).tolist())
    P = move_matrices(grid, moves, resolvable_scale(grid, move_sd(args)), args.clip)
    anchored = ((obs[..., 0] > 0.5) | (obs[..., 1] > 0.5)).any(1)
    history = []
    for it in range(args.iters):
        sub = anchored if it < args.anchored_first else torch.ones_like(anchored)
        if args.grow_from:
            sub = sub & (torch.arange(len(sub)) < args.grow_from * 2 ** (it // args.grow_every))
        if args.walls_at and it + 1 == args.walls_at:
            o_map, r_map = wall_anchored_maps(obs, act, rew, moves, grid, prior_o, prior_r)
        o, a, r = obs[sub], act[sub], rew[sub]
        ll, gamma = smooth(log_p0, P, emission_log_density(o, a, r, o_map, r_map, sd), a)
        o_map, r_map = m_step(gamma, o, a, r, prior_o, prior_r, len(moves))
        if args.learn_moves and it >= args.freeze_moves:
            # a Gaussian shift's M-step: the mean expected displacement E[s_t+1] - E[s_t] of each action
            step = (gamma @ grid).diff(dim=1)
            moves = tuple(float(step[a[:, :-1] == k].mean()) if bool((a[:, :-1] == k).any()) else moves[k] for k in range(len(moves)))
            P = move_matrices(grid, moves, resolvable_scale(grid, move_sd(args)), args.clip)
        width = args.smooth_start * (1 - it / args.smooth_iters) if args.smooth_iters > 0 else 0.0
        o_map, r_map = blur(grid, o_map, width), blur(grid, r_map, width)
        history.append(float(ll.mean() / act.shape[1]))
        print(f"init {init_seed}, iteration {it + 1}/{args.iters}: log p per step {history[-1]:.4f} ({int(sub.sum())} episodes), "
              f"doors along the latent {door_regions(grid.numpy(), o_map[:, 2].numpy())}, moves {[round(m, 2) for m in moves]}", flush=True)
    # the fit's own score: one more E-step on every episode, with the final maps and moves
    ll, _ = smooth(log_p0, P, emission_log_density(obs, act, rew, o_map, r_map, sd), act)
    return {"o_map": o_map, "r_map": r_map, "moves": moves, "P": P, "history": history, "final_ll": float(ll.mean() / act.shape[1]), "init_seed": init_seed}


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
                torch.as_tensor(np.stack([pomdp.reward(x, np.full(len(x), a)) for a in range(3)], 1), dtype=dtype))

    true_o, true_r = task_maps(grid.numpy())
    start_maps = task_maps((grid.numpy() - args.init_shift) / args.init_scale)
    prior_o, prior_r = obs.reshape(-1, 3).mean(0), rew.mean()

    t0 = time.perf_counter()
    first = args.seed if args.init_seed is None else args.init_seed
    fits = [fit_em(args, obs, act, rew, grid, log_p0, prior_o, prior_r, start_maps, true_moves, first + k) for k in range(args.restarts)]
    best = max(fits, key=lambda f: f["final_ll"])
    o_map, r_map, moves, P, history = best["o_map"], best["r_map"], best["moves"], best["P"], best["history"]

    held = collect_random(args.heldout_episodes, seed=HELDOUT_SEED_OFFSET + args.seed)
    ho, ha, hr = (v.to(dtype) if v.is_floating_point() else v for v in data_tensors(held))
    ll_fit, gamma = smooth(log_p0, P, emission_log_density(ho, ha, hr, o_map, r_map, sd), ha)
    P_true = move_matrices(grid, true_moves, resolvable_scale(grid, move_sd(args)), args.clip)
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
                      "doors_along_latent": door_regions(grid.numpy(), f["o_map"][:, 2].numpy())} for f in fits],
        "chosen_init_seed": best["init_seed"],
        "heldout_log_likelihood_per_step": float(ll_fit.mean() / T),
        "true_signals_log_likelihood_per_step": float(ll_true.mean() / T),
        "moves_left_right_open": list(moves),
        "doors_along_latent": door_regions(grid.numpy(), o_map[:, 2].numpy()),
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
