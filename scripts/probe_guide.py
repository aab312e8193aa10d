"""How well can the guide infer the position when the model is already right?

Builds a DELIP model that matches the true task with latent = position (transition A = 1, offsets
-1 / +1 / 0, observation and reward nets fitted by regression on the dataset's true positions),
freezes it, trains only the guide by SVI, and prints the posterior's error against the true
positions on fresh episodes. It separates "the guide cannot infer" from "the model did not learn"
when a full training run fails to find the doors.

    python scripts/probe_guide.py --seed 0 --steps 1200 --combiner residual
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import pyro
import torch
from pyro.infer import Trace_ELBO

from delip_pyro import __version__
from delip_pyro.data import collect_random
from delip_pyro.guide import GuideConfig
from delip_pyro.model import ModelConfig
from delip_pyro.posterior import posterior_inference_data
from delip_pyro.training import build


def fit_true_model(model, data, steps: int = 1500, lr: float = 3e-3) -> float:
    """Set a 1-D model to the true dynamics and regress its observation and reward nets on positions."""
    x = torch.as_tensor(data.positions.reshape(-1, 1))
    o = torch.as_tensor(data.observations.reshape(-1, 3))
    a = torch.as_tensor(data.actions.reshape(-1))
    r = torch.as_tensor(data.rewards.reshape(-1))
    env = data.env_config
    with torch.no_grad():
        model.prior_loc.fill_(env.init_mean)
        model.prior_log_var.fill_(2 * math.log(env.init_std))
        model.transition.A.fill_(1.0)
        model.transition.offset.copy_(torch.tensor([[-env.step_size], [env.step_size], [0.0]]))
        model.transition.log_var.fill_(2 * math.log(max(env.motion_noise, 1e-2)))
    opt = torch.optim.Adam(list(model.observation.parameters()) + list(model.reward.parameters()), lr=lr)
    for _ in range(steps):
        idx = torch.randint(0, len(x), (512,))
        ol, os_ = model.observation_params(x[idx])
        rl, rs = model.reward_params(x[idx], a[idx])
        nll = -(torch.distributions.Normal(ol, os_).log_prob(o[idx]).sum(-1)
                + torch.distributions.Normal(rl, rs).log_prob(r[idx])).mean()
        opt.zero_grad()
        nll.backward()
        opt.step()
    model.requires_grad_(False)
    model.train(False)
    return float(nll)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=300, help="training episodes for the guide")
    p.add_argument("--steps", type=int, default=1200, help="guide SVI steps")
    p.add_argument("--batch", type=int, default=50)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--combiner", choices=("residual", "full"), default="residual")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="also write the figures as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    pyro.set_rng_seed(args.seed)
    t0 = time.perf_counter()
    model, guide = build(ModelConfig(latent_dim=1), GuideConfig(combiner=args.combiner))
    data = collect_random(args.episodes, seed=args.seed)
    nll = fit_true_model(model, data)
    obs, act, rew = (torch.as_tensor(v) for v in (data.observations, data.actions, data.rewards))
    opt = torch.optim.Adam(guide.parameters(), lr=args.lr)
    elbo = Trace_ELBO()
    steps_total = args.batch * data.n_steps
    for i in range(args.steps):
        idx = torch.randint(0, data.n_episodes, (args.batch,))
        loss = elbo.differentiable_loss(model.model, guide.guide, obs[idx], act[idx], rew[idx]) / steps_total
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (i + 1) % max(1, args.steps // 10) == 0:
            print(f"step {i + 1}: -ELBO per step {loss.item():.3f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    held = collect_random(20, seed=args.seed + 1000)
    s = posterior_inference_data(model, guide, held, n_draws=50, seed=args.seed).posterior["latent_path"].values[..., 0]
    err = np.abs(s.mean(axis=(0, 1)) - held.positions)
    result = {
        "seed": args.seed, "version": __version__, "config": vars(args), "model_fit_nll": nll,
        "abs_error_first_10_steps": float(err[:, :10].mean()), "abs_error_last_50_steps": float(err[:, 50:].mean()),
        "posterior_sd_last_50_steps": float(s.std(axis=(0, 1))[:, 50:].mean()), "seconds": time.perf_counter() - t0,
    }
    print(json.dumps(result, indent=2))
    if args.out:
        from delip_pyro.io import atomic_write_json

        atomic_write_json(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
