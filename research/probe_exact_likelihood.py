"""Can the DELIP model find the doors when inference is exact? Fit a 1-D model by maximum likelihood.

The latent is discretised on a fixed grid, so the marginal likelihood ``log p(o, r | a)`` of a
trajectory is exact (forward algorithm, ``[batch, grid]`` per step) and differentiable: no guide,
no ELBO. If this fit also misses the doors, the failure lies in the model's likelihood landscape and
its initialisation, not in amortised inference (compare ``research/probe_guide.py``).

    python research/probe_exact_likelihood.py --seed 0 --budget-s 600
    python research/probe_exact_likelihood.py --seed 0 --budget-s 600 --init true-dynamics --fix-A

The diagnostic aligns the filtering means with the true positions of fresh episodes (affine) and
counts the doors of the observation model along the position grid, as ``delip evaluate-model`` does.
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
from delip_pyro.diagnostics.regions import count_doors
from delip_pyro.inference.init.grid_hmm import forward, model_on_grid, move_matrices, resolvable_scale
from delip_pyro.inference.model import DelipModel, ModelConfig


def grid_filter(model: DelipModel, grid: torch.Tensor, obs, act, rew=None, temperature: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact ``log p(o, r | a)`` per trajectory ``[B]`` and filtering means ``[B, T]`` of a 1-D model
    on ``grid [G]``; ``obs [B, T, 3]``, ``act [B, T]``, ``rew [B, T]`` or None. ``temperature`` < 1
    weighs the observations and rewards by it (deterministic annealing: a flatter posterior)."""
    log_p0, P, log_e = model_on_grid(model, grid, obs, act, rew)
    total, alpha = forward(log_p0, P, temperature * log_e, act)
    return total, alpha @ grid


@torch.no_grad()
def true_signals_log_likelihood(data, grid: torch.Tensor, log_var: float = -3.0) -> float:
    """The reference for the fit: exact ``log p(o, r | a)`` per step of the task's own signals and
    rewards (latent = position, the task's start distribution, linear moves -step / +step / 0 without the walls' clipping),
    every standard deviation at the clamp's ``exp(log_var / 2)``: the best the model class can do."""
    from delip_pyro.envs import DoorsPOMDP

    pomdp, env = DoorsPOMDP(data.env_config), data.env_config
    obs, act, rew = data_tensors(data)
    sd = float(np.exp(0.5 * log_var))
    x = np.clip(grid.numpy(), env.x_min, env.x_max)
    log_p0 = torch.log_softmax(torch.distributions.Normal(env.init_mean, env.init_std).log_prob(grid), 0)
    scale = resolvable_scale(grid, sd)
    P = move_matrices(grid, (-env.step_size, env.step_size, 0.0), scale)
    o_mean = torch.as_tensor(pomdp.signal_means(x), dtype=torch.float32)
    r_mean = torch.as_tensor(pomdp.reward_table(x).T, dtype=torch.float32)
    log_e = torch.distributions.Normal(o_mean, sd).log_prob(obs[:, :, None, :]).sum(-1)
    log_e = log_e + torch.distributions.Normal(r_mean[act], sd).log_prob(rew[..., None])
    return float(forward(log_p0, P, log_e, act)[0].mean() / act.shape[1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=8000)
    p.add_argument("--budget-s", type=float, default=600.0)
    p.add_argument("--grid", type=int, default=121, help="grid points over [-20, 20]")
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--no-clamp", action="store_true", help="free variances (default: every log-variance held at -3, the paper's clamp)")
    p.add_argument("--fix-A", action="store_true", help="hold the transition matrix at 1 (s' = s + b[a])")
    p.add_argument("--init", choices=("default", "random", "true-dynamics"), default="default",
                   help="default: ModelConfig's (zero offsets); random: offsets ~ N(0, 1); "
                        "true-dynamics: offsets -1, +1, 0 (the answer), to test the map alone")
    p.add_argument("--fix-prior", action="store_true", help="hold p(s_1) at N(0, 5): fixes the latent's scale (a gauge)")
    p.add_argument("--freeze-transition-steps", type=int, default=0,
                   help="hold the transition fixed for this many first steps, so the observation map forms first")
    p.add_argument("--temper-steps", type=int, default=0,
                   help="deterministic annealing: the likelihood's weight rises from --temper-start to 1 over this many steps")
    p.add_argument("--temper-start", type=float, default=0.1)
    p.add_argument("--wide-prior-std", type=float, default=0.0,
                   help="with --fix-prior: hold p(s_1) at N(0, this) for the first --wide-prior-steps, then N(0, 5)")
    p.add_argument("--wide-prior-steps", type=int, default=0)
    p.add_argument("--net-input-scale", type=float, default=1.0, help="ModelConfig.net_input_scale (1: the raw latent)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="also write the result as JSON here")
    p.add_argument("--save-model", default=None, help="also save the fitted model's state_dict here (torch.save)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    data = collect_random(args.episodes, seed=args.seed)
    obs, act, rew = data_tensors(data)
    # the settings of the runs in docs/findings.md#is-it-the-models-likelihood: zero offsets unless
    # --init, a learned prior unless --fix-prior, one clamp value for every part
    model = DelipModel(ModelConfig(latent_dim=1, init_action_offset=0.0, learn_prior=True, clamp_transition_log_var=None, net_input_scale=args.net_input_scale))
    model.set_variance_clamp(not args.no_clamp)
    if args.init == "random":
        with torch.no_grad():
            model.transition.offset.normal_()
    if args.init == "true-dynamics":
        with torch.no_grad():
            model.transition.offset.copy_(torch.tensor([[-1.0], [1.0], [0.0]]))
    if args.fix_A:
        model.transition.A.requires_grad_(False)
    if args.fix_prior:
        model.prior_loc.requires_grad_(False)
        model.prior_log_var.requires_grad_(False)
    grid = torch.linspace(-20.0, 20.0, args.grid)
    opt = torch.optim.Adam([q for q in model.parameters() if q.requires_grad], lr=args.lr)
    t0, step, N, T = time.perf_counter(), 0, data.n_episodes, data.n_steps
    while time.perf_counter() - t0 < args.budget_s:
        idx = torch.randint(0, N, (100,))
        if args.wide_prior_std and args.fix_prior:
            std = args.wide_prior_std if step < args.wide_prior_steps else model.config.init_prior_std
            model.prior_log_var.data.fill_(2 * np.log(std))
        beta = 1.0 if step >= args.temper_steps else args.temper_start + (1 - args.temper_start) * step / args.temper_steps
        loss = -grid_filter(model, grid, obs[idx], act[idx], rew[idx], temperature=beta)[0].sum() / (100 * T)
        opt.zero_grad()
        loss.backward()
        if step < args.freeze_transition_steps:
            for q in model.transition.parameters():
                q.grad = None
        torch.nn.utils.clip_grad_norm_([q for q in model.parameters() if q.grad is not None], 10.0)
        opt.step()
        step += 1
        if step % 100 == 0:
            off = model.transition.offset.detach().view(-1).tolist()
            print(f"step {step} ({time.perf_counter() - t0:.0f} s): -log p per step {loss.item():.3f}, A {model.transition.A.item():.3f}, "
                  f"offsets left/right/open {[round(v, 3) for v in off]}", flush=True)
    held = collect_random(200, seed=HELDOUT_SEED_OFFSET + args.seed)
    ho, ha, hr = data_tensors(held)
    with torch.no_grad():
        ll, means = grid_filter(model, grid, ho, ha, hr)
        al = align(means.numpy()[..., None], held.positions)
        x = np.round(np.arange(-15.0, 15.0 + 1e-9, 0.1), 6)
        door = model.observation_params(torch.as_tensor(al.to_latent(x), dtype=torch.float32))[0][:, 2].numpy()
    doors = count_doors(x, door, held.env_config.doors)
    result = {
        "seed": args.seed, "version": __version__, "config": vars(args), "steps": step,
        "heldout_log_likelihood_per_step": float(ll.mean() / T), "A": model.transition.A.item(),
        "offsets_left_right_open": model.transition.offset.detach().view(-1).tolist(),
        "true_signals_log_likelihood_per_step": true_signals_log_likelihood(held, grid),
        "r2_position_on_latent": al.r2, **doors, "seconds": time.perf_counter() - t0,
    }
    print(json.dumps(result, indent=2))
    if args.save_model:
        torch.save(model.state_dict(), args.save_model)
    if args.out:
        from delip_pyro.io import atomic_write_json

        atomic_write_json(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
