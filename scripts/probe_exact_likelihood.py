"""Can the DELIP model find the doors when inference is exact? Fit a 1-D model by maximum likelihood.

The latent is discretised on a fixed grid, so the marginal likelihood ``log p(o, r | a)`` of a
trajectory is exact (forward algorithm, ``[batch, grid]`` per step) and differentiable: no guide,
no ELBO. If this fit also misses the doors, the failure lies in the model's likelihood landscape and
its initialisation, not in amortised inference (compare ``scripts/probe_guide.py``).

    python scripts/probe_exact_likelihood.py --seed 0 --budget-s 600
    python scripts/probe_exact_likelihood.py --seed 0 --budget-s 600 --init true-dynamics --fix-A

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
from delip_pyro.data import collect_random
from delip_pyro.diagnostics import HELDOUT_SEED_OFFSET, align, count_doors
from delip_pyro.model import N_ACTIONS, DelipModel, ModelConfig
from delip_pyro.training import data_tensors


def grid_filter(model: DelipModel, grid: torch.Tensor, obs, act, rew=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact ``log p(o, r | a)`` per trajectory ``[B]`` and filtering means ``[B, T]`` of a 1-D model
    on ``grid [G]``; ``obs [B, T, 3]``, ``act [B, T]``, ``rew [B, T]`` or None."""
    G, h = len(grid), float(grid[1] - grid[0])
    g = grid[:, None]
    loc0, scale0 = model.prior_params()
    log_p0 = torch.log_softmax(torch.distributions.Normal(loc0, scale0).log_prob(g).sum(-1), 0)
    mats = []
    for a in range(N_ACTIONS):
        loc, scale = model.transition_params(g, torch.full((G,), a))
        scale = torch.sqrt(scale**2 + (h / 2) ** 2)  # a transition narrower than a cell cannot be represented
        mats.append(torch.softmax(torch.distributions.Normal(loc, scale).log_prob(grid[None, :]), dim=1))
    P = torch.stack(mats)  # [A, G, G]
    o_loc, o_scale = model.observation_params(g)
    log_e = torch.distributions.Normal(o_loc, o_scale).log_prob(obs[:, :, None, :]).sum(-1)  # [B, T, G]
    if rew is not None:
        r_loc, r_scale = model.reward_params(g.repeat(N_ACTIONS, 1), torch.arange(N_ACTIONS).repeat_interleave(G))
        r_loc, r_scale = r_loc.view(N_ACTIONS, G), r_scale.view(N_ACTIONS, G)
        log_e = log_e + torch.distributions.Normal(r_loc[act], r_scale[act]).log_prob(rew[..., None])
    B, T = act.shape
    la = log_p0 + log_e[:, 0]
    total, means, alpha = torch.zeros(B), [], None
    for t in range(T):
        if alpha is not None:  # predict through the transition of the previous action, then weigh
            pred = torch.einsum("bi,kij->kbj", alpha, P).gather(0, act[:, t - 1].view(1, -1, 1).expand(1, B, G))[0]
            la = torch.log(pred.clamp_min(1e-30)) + log_e[:, t]
        c = torch.logsumexp(la, -1, keepdim=True)
        total = total + c[:, 0]
        alpha = torch.exp(la - c)
        means.append(alpha @ grid)
    return total, torch.stack(means, 1)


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
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="also write the result as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    data = collect_random(args.episodes, seed=args.seed)
    obs, act, rew = data_tensors(data)
    model = DelipModel(ModelConfig(latent_dim=1))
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
        loss = -grid_filter(model, grid, obs[idx], act[idx], rew[idx])[0].sum() / (100 * T)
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
        "r2_position_on_latent": al.r2, **doors, "seconds": time.perf_counter() - t0,
    }
    print(json.dumps(result, indent=2))
    if args.out:
        from delip_pyro.io import atomic_write_json

        atomic_write_json(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
