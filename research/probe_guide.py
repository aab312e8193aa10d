"""How well can the guide infer the position when the model is already right?

Builds a DELIP model that matches the true task with latent = position (transition A = 1, offsets
-1 / +1 / 0, observation and reward nets fitted by regression on the dataset's true positions),
freezes it, trains only the guide by SVI, and prints the posterior's error against the true
positions on fresh episodes. It separates "the guide cannot infer" from "the model did not learn"
when a full training run fails to find the doors.

    python research/probe_guide.py --seed 0 --steps 1200 --combiner residual
    python research/probe_guide.py --seed 0 --steps 3000 --batch 100 --elbo-weight 0 --sleep-weight 1   # sleep phase only
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import pyro
import torch
from pyro.infer import Trace_ELBO

from delip_pyro import __version__
from delip_pyro.data import collect_random
from delip_pyro.inference.guide import GuideConfig
from delip_pyro.inference.loading import build
from delip_pyro.inference.model import ModelConfig
from delip_pyro.inference.objectives import sleep_term
from delip_pyro.planning.filtering import FilterConfig, ParticleFilter
from delip_pyro.planning.simulator import OracleSimulator
from delip_pyro.posterior import posterior_inference_data
from delip_pyro.testing import fit_reference_model


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=300, help="training episodes for the guide")
    p.add_argument("--steps", type=int, default=1200, help="guide SVI steps")
    p.add_argument("--batch", type=int, default=50)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--combiner", choices=("residual", "full"), default="residual")
    p.add_argument("--elbo-weight", type=float, default=1.0, help="weight of the ELBO (wake) term for the guide")
    p.add_argument("--sleep-weight", type=float, default=0.0, help="weight of the sleep term: -log q of trajectories simulated by the model")
    p.add_argument("--rnn-hidden", type=int, default=GuideConfig.rnn_hidden)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="also write the figures as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    pyro.set_rng_seed(args.seed)
    t0 = time.perf_counter()
    model, guide = build(ModelConfig(latent_dim=1), GuideConfig(combiner=args.combiner, rnn_hidden=args.rnn_hidden))
    data = collect_random(args.episodes, seed=args.seed)
    nll = fit_reference_model(model, data, seed=args.seed)
    obs, act, rew = (torch.as_tensor(v) for v in (data.observations, data.actions, data.rewards))
    opt = torch.optim.Adam(guide.parameters(), lr=args.lr)
    elbo = Trace_ELBO()
    steps_total = args.batch * data.n_steps
    for i in range(args.steps):
        idx = torch.randint(0, data.n_episodes, (args.batch,))
        loss = torch.zeros(())
        if args.elbo_weight:
            loss = loss + args.elbo_weight * elbo.differentiable_loss(model.model, guide.guide, obs[idx], act[idx], rew[idx]) / steps_total
        if args.sleep_weight:
            loss = loss + args.sleep_weight * sleep_term(model, guide, act[idx]).sum() / steps_total
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (i + 1) % max(1, args.steps // 10) == 0:
            print(f"step {i + 1}: -ELBO per step {loss.item():.3f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    held = collect_random(20, seed=args.seed + 1000)
    s = posterior_inference_data(model, guide, held, n_draws=50, seed=args.seed).posterior["latent_path"].values[..., 0]
    err = np.abs(s.mean(axis=(0, 1)) - held.positions)
    # the reference: the exact-model particle filter's belief at the last step (filtering = smoothing there)
    rng = np.random.default_rng(args.seed)
    pf_err = []
    for i in range(held.n_episodes):
        pf = ParticleFilter(OracleSimulator(held.env_config), FilterConfig(n_particles=2000))
        pf.reset(held.observations[i, 0], rng)
        for t in range(held.n_steps - 1):
            pf.update(int(held.actions[i, t]), held.observations[i, t + 1], float(held.rewards[i, t]), rng)
        pf_err.append(float(np.sum(pf.weights * np.abs(pf.particles - held.positions[i, -1]))))
    result = {
        "seed": args.seed, "version": __version__, "config": vars(args), "model_fit_nll": nll,
        "abs_error_first_10_steps": float(err[:, :10].mean()), "abs_error_last_50_steps": float(err[:, 50:].mean()),
        "posterior_sd_last_50_steps": float(s.std(axis=(0, 1))[:, 50:].mean()),
        "expected_abs_error_last_step": float(np.abs(s[..., -1] - held.positions[:, -1]).mean()),
        "filter_expected_abs_error_last_step": float(np.mean(pf_err)), "seconds": time.perf_counter() - t0,
    }
    print(json.dumps(result, indent=2))
    if args.out:
        from delip_pyro.io import atomic_write_json

        atomic_write_json(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
