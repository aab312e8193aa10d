"""Where the guide's variational gap lies: the exact KL of a 1-D guide from the model's posterior,
step by step. For a Markov posterior the gap is a sum of conditional KLs,

    log p(x) - ELBO = KL(q(s_{1:T}) || p(s_{1:T} | x)) = sum_t E_q KL(q(s_t | s_{t-1}) || p(s_t | s_{t-1}, x)),

and ``p(s_t | s_{t-1}, x)`` is the model's move times ``p(x_{t:T} | s_t)``. Each term is integrated on
a fine window around the move (the emission at ``t`` exactly, the rest of the episode's message from
the 241-point grid, interpolated), at states drawn from the guide. Prints one JSON line per
checkpoint: the sum against the measured gap, and the KL by action and by where the robot is.

    python research/probe_gap.py runs/drift/s3/lr3e-4.pt runs/drift/s3/model_move.pt --seed 3

Measured: docs/findings.md#where-is-the-guides-gap.
"""

from __future__ import annotations

import argparse
import json
import math

import torch

from delip_pyro.data import collect_random, data_tensors
from delip_pyro.diagnostics.quality import HELDOUT_SEED_OFFSET
from delip_pyro.envs import DoorsConfig
from delip_pyro.inference.init.exact_guide import exact_log_likelihood, latent_grid
from delip_pyro.inference.init.grid_hmm import backward_messages, model_on_grid
from delip_pyro.inference.loading import load_model_and_guide
from delip_pyro.inference.objectives import evaluate_elbo


def emission_log_density(model, s: torch.Tensor, obs: torch.Tensor, act: torch.Tensor, rew: torch.Tensor) -> torch.Tensor:
    """``log p(o, r | s, a)`` at points ``s [n, F]`` for one step's ``obs [n, K]``, ``act``, ``rew [n]``: ``[n, F]``."""
    n, F = s.shape
    flat = s.reshape(-1, 1)
    o_loc, o_scale = model.observation_params(flat)
    lo = torch.distributions.Normal(o_loc, o_scale).log_prob(obs.repeat_interleave(F, 0)).sum(-1)
    a = act.repeat_interleave(F)
    r_loc, r_scale = model.reward_params(flat, a)
    lr = torch.distributions.Normal(r_loc, r_scale).log_prob(rew.repeat_interleave(F))
    return (lo + lr).view(n, F)


def interp_log(grid: torch.Tensor, log_f: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Piecewise-linear interpolation of ``log_f [n, G]`` on ``grid [G]`` at ``x [n, F]``."""
    i = torch.bucketize(x.clamp(grid[0], grid[-1]), grid).clamp(1, len(grid) - 1)
    w = (x - grid[i - 1]) / (grid[i] - grid[i - 1])
    return torch.lerp(log_f.gather(1, i - 1), log_f.gather(1, i), w.clamp(0, 1))


@torch.no_grad()
def step_kls(model, guide, obs, act, rew, grid, n_window: int = 321, half_width_sd: float = 8.0) -> dict:
    """Per step ``E_q KL(q(s_t|s_{t-1}) || p(s_t|s_{t-1}, x))`` ``[B, T]`` (one guide path per episode),
    t >= 2 on a window that spans the move and q to ``half_width_sd`` sds; t = 1 on a fine global grid."""
    B, T = act.shape
    log_p0, P, log_e = model_on_grid(model, grid, obs.double(), act, rew.double())
    beta = backward_messages(P, log_e, act)  # p(x_{t:T} | s_t), normalised over the grid
    # the rest of the episode's message, p(x_{t+1:T} | s_t) = sum_j P[a_t](s_t, j) beta_{t+1}(j)
    rest = torch.ones(B, T, len(grid), dtype=torch.float64)
    for t in range(T - 1):
        rest[:, t] = torch.einsum("bj,bij->bi", beta[:, t + 1], P[act[:, t]])
    log_rest = torch.log(rest.clamp_min(1e-300)).float()
    states = guide.sample_states(obs, act, rew)
    prev = states[:, :-1, 0]
    kl = torch.zeros(B, T)
    pre = guide._pre_activations(obs, act, rew)
    # t = 1: the prior times the message, against q(s_1), on 4,001 points over the grid's span
    x1 = torch.linspace(float(grid[0]), float(grid[-1]), 4001).expand(B, -1)
    loc0, scale0 = model.prior_params()
    logp = torch.distributions.Normal(loc0[0], scale0[0]).log_prob(x1) + emission_log_density(model, x1, obs[:, 0], act[:, 0], rew[:, 0]) + interp_log(grid.float(), log_rest[:, 0], x1)
    maps = guide.emission_maps()  # None unless the guide holds the model's emission
    q1 = guide.start_distribution(obs, act, rew, pre)
    logq = q1.log_prob(x1.T[..., None]).T
    kl[:, 0] = _kl_on_points(logq, logp, x1)
    # t >= 2: a window around the model's move from the guide's s_{t-1}
    a_prev = act[:, :-1]
    loc, scale = model.transition_params(prev.reshape(-1, 1), a_prev.reshape(-1))
    q = guide.step_distribution(pre[:, 1:], states[:, :-1], prev_action=a_prev, evidence=guide.evidence(maps, obs, act, rew, slice(1, None)))
    # the window spans the move and q, each to half_width_sd of its sd
    q_mean, q_sd = q.mean.reshape(-1, 1), q.variance.sqrt().reshape(-1, 1)
    lo = torch.minimum(loc - half_width_sd * scale, q_mean - half_width_sd * q_sd)
    hi = torch.maximum(loc + half_width_sd * scale, q_mean + half_width_sd * q_sd)
    x = (lo + (hi - lo) * torch.linspace(0, 1, n_window)).view(B, T - 1, n_window)
    logq = q.log_prob(x.permute(2, 0, 1)[..., None]).permute(1, 2, 0)  # [B, T-1, F]
    for t in range(1, T):
        xt = x[:, t - 1]
        lp = torch.distributions.Normal(loc.view(B, T - 1, 1)[:, t - 1], scale.view(B, T - 1, 1)[:, t - 1]).log_prob(xt)
        lp = lp + emission_log_density(model, xt, obs[:, t], act[:, t], rew[:, t]) + interp_log(grid.float(), log_rest[:, t], xt)
        kl[:, t] = _kl_on_points(logq[:, t - 1], lp, xt)
    return {"kl": kl, "states": states}


def places(held, env: DoorsConfig) -> dict:
    """Masks ``[B, T-1]`` of steps 2..T by where the robot truly is: near a door's edge, in a wall's
    signal, elsewhere; and the steps with a reward."""
    x = torch.as_tensor(held.positions[:, 1:], dtype=torch.float32)
    d = (x[..., None] - torch.tensor(env.doors, dtype=torch.float32)).abs().min(-1).values
    edge = (d - env.door_halfwidth).abs() < 0.5
    wall = (x <= env.x_min + env.wall_signal_width) | (x >= env.x_max - env.wall_signal_width)
    rewarded = torch.as_tensor(held.rewards[:, 1:], dtype=torch.float32).abs() > 0.05
    return {"door_edge": edge & ~wall, "wall": wall, "elsewhere": ~edge & ~wall, "rewarded": rewarded}


def _kl_on_points(logq: torch.Tensor, logp: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``KL(q || p)`` ``[n]`` of two unnormalised log-densities on evenly spaced points ``x [n, F]``,
    each normalised on the points."""
    dx = (x[:, 1] - x[:, 0]).unsqueeze(-1)
    lq = logq - torch.logsumexp(logq + dx.log(), -1, keepdim=True)
    lp = logp - torch.logsumexp(logp + dx.log(), -1, keepdim=True)
    return (torch.exp(lq) * (lq - lp) * dx).sum(-1)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--seed", type=int, required=True, help="the checkpoints' training seed (its held-out episodes)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--draws", type=int, default=2, help="guide paths per episode")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    env = DoorsConfig()
    held = collect_random(args.episodes, seed=HELDOUT_SEED_OFFSET + args.seed, config=env)
    obs, act, rew = data_tensors(held)
    for path in args.checkpoints:
        model, guide, _ = load_model_and_guide(path)
        grid = latent_grid(model, 241)
        torch.manual_seed(0)
        kls = torch.stack([step_kls(model, guide, obs, act, rew, grid)["kl"] for _ in range(args.draws)]).mean(0)
        exact = exact_log_likelihood(model, obs, act, rew)
        elbo = float(evaluate_elbo(model, guide, held, seed=0, use_rewards=True))
        T = act.shape[1]
        kind = {"left": act[:, :-1] == 0, "right": act[:, :-1] == 1, "open": act[:, :-1] == 2}
        row = {"checkpoint": path, "exact": round(exact, 3), "elbo": round(elbo, 3), "gap": round(exact - elbo, 3),
               "kl_sum_per_step": round(float(kls.sum(1).mean()) / T, 3), "kl_first_step": round(float(kls[:, 0].mean()), 2)}
        row.update({f"kl_after_{k}": round(float(kls[:, 1:][m].mean()), 3) for k, m in kind.items()})
        q = torch.quantile(kls[:, 1:].reshape(-1), torch.tensor([0.5, 0.9, 0.99]))
        row["kl_step_quantiles_50_90_99"] = [round(float(v), 3) for v in q]
        share = kls[:, 1:].reshape(-1).sort(descending=True).values
        row["share_of_kl_in_top_5pct_steps"] = round(float(share[: max(1, len(share) // 20)].sum() / share.sum()), 3)
        row["steps_and_kl_share_by_place"] = {k: [round(float(m.float().mean()), 3), round(float(kls[:, 1:][m].sum() / kls[:, 1:].sum()), 3)]
                                              for k, m in places(held, env).items()}
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
