"""Can the guide catch up with a held model? Its family's limit against its training's lag.

Loads a ``delip train`` checkpoint, holds its model, and trains only the guide by Pyro's
``Trace_ELBO`` with ``--draws`` guide draws per episode (the batch repeated, one array), at
``--lr``. Every ``--every`` steps it prints the held-out one-draw ELBO (``--eval-episodes``
fresh episodes) against the model's exact log-likelihood on the same episodes. A gap that stays
wide while the ELBO has stopped rising is the family's; one that closes was the training's.
``--refit mixture|knots`` first replaces the guide by a fresh one with that message (and
``--message-frame``), fitted as the
exact start fits it (the messages' cross-entropy with the model's exact grid messages on the
first 2,000 training episodes, ``--fit-steps`` steps): the two families against the same model.

    python research/probe_guide_catchup.py runs/hyb_s0/seed0.pt --seed 0 --steps 1200 --draws 4 --lr 1e-3
"""

from __future__ import annotations

import argparse
import json
import time

import pyro
import torch
from pyro.infer import SVI, Trace_ELBO
from pyro.optim import ClippedAdam

from delip_pyro import __version__
from delip_pyro.data import collect_random, data_tensors
from delip_pyro.diagnostics.alignment import align
from delip_pyro.envs.doors import layout
from delip_pyro.diagnostics.quality import HELDOUT_SEED_OFFSET
from delip_pyro.inference.init.exact_guide import exact_log_likelihood
from delip_pyro.inference.loading import load_model_and_guide
from delip_pyro.inference.objectives import evaluate_elbo


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--seed", type=int, default=0, help="the checkpoint's data seed")
    p.add_argument("--episodes", type=int, default=8000)
    p.add_argument("--layout", default="task")
    p.add_argument("--eval-episodes", type=int, default=200)
    p.add_argument("--steps", type=int, default=1200)
    p.add_argument("--every", type=int, default=100)
    p.add_argument("--draws", type=int, default=1, help="guide draws per episode in each step's ELBO")
    p.add_argument("--batch", type=int, default=100)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--refit", choices=["mixture", "knots"], default=None, help="a fresh guide with this message, fitted by the exact start")
    p.add_argument("--fit-steps", type=int, default=1500)
    p.add_argument("--message-spacing", type=float, default=0.25)
    p.add_argument("--message-frame", choices=["absolute", "reckoned"], default="absolute",
                   help="with --refit mixture: the fresh guide's message frame (GuideConfig.message_frame)")
    p.add_argument("--out", default=None, help="JSON lines of the figures")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    model, guide, _ = load_model_and_guide(args.checkpoint)
    model.requires_grad_(False)
    guide.train()
    env = layout(args.layout)
    data = collect_random(args.episodes, seed=args.seed, config=env)
    held = collect_random(args.eval_episodes, seed=HELDOUT_SEED_OFFSET + args.seed, config=env)
    obs, act, rew = data_tensors(data, "cpu", with_rewards=True)
    ho, ha, hr = data_tensors(held, "cpu", with_rewards=True)
    exact = exact_log_likelihood(model, ho, ha, hr)
    n = len(act)
    if args.refit:
        guide = _refit(model, guide, args, obs, act, rew)

    def model_fn(o, a, r, index):
        return model.model(o, a, r, index=index, n_total=n, register=False)

    def guide_fn(o, a, r, index):
        return guide.guide(o, a, r, index=index, n_total=n)

    pyro.clear_param_store()
    svi = SVI(model_fn, guide_fn, ClippedAdam({"lr": args.lr, "clip_norm": 10.0}), Trace_ELBO())
    out = open(args.out, "a") if args.out else None
    t0 = time.perf_counter()
    for step in range(args.steps + 1):
        if step % args.every == 0:
            guide.eval()
            elbo = evaluate_elbo(model, guide, held, seed=args.seed)
            r2 = align(guide.sample_states(ho, ha, hr if guide.config.reward_input else None, mean=True).numpy(), held.positions).r2
            guide.train()
            row = {"step": step, "elbo": round(elbo, 3), "exact": round(exact, 3), "gap": round(exact - elbo, 3), "guide_r2": round(r2, 4),
                   "s": round(time.perf_counter() - t0, 1)}
            print(json.dumps(row), flush=True)
            if out:
                out.write(json.dumps({**row, **vars(args), "version": __version__}) + "\n")
                out.flush()
        if step == args.steps:
            break
        idx = torch.randint(0, n, (args.batch,)).repeat(args.draws)
        svi.step(obs[idx], act[idx], rew[idx], idx)
    return 0


def _refit(model, guide, args, obs, act, rew):
    """A fresh guide like ``guide`` with the message ``args.refit``, fitted to the model's exact messages."""
    from dataclasses import replace

    from delip_pyro.inference.guide import DelipGuide
    from delip_pyro.inference.init.exact_guide import GridPosterior, fit_guide_to_posterior

    config = replace(guide.config, message=args.refit, message_spacing=args.message_spacing, message_frame=args.message_frame)
    fresh = DelipGuide(1, config, model.config)
    fresh.bind_model(model)
    m = 2000
    post = GridPosterior.for_guide(model, config, obs[:m], act[:m], rew[:m])
    t0 = time.perf_counter()
    losses = fit_guide_to_posterior(fresh, post, obs[:m], act[:m], rew[:m], args.fit_steps, fit_paths=False, seed=args.seed)
    print(json.dumps({"refit": args.refit, "message_frame": args.message_frame, "fit_loss_first": round(losses[0], 3), "fit_loss_last": round(sum(losses[-50:]) / 50, 3),
                      "s": round(time.perf_counter() - t0, 1)}), flush=True)
    return fresh


if __name__ == "__main__":
    raise SystemExit(main())
