"""How the guide's exact start fares with each move: a saved start's model, its guide started afresh
by each variant on the start's 2,000 episodes, judged on 300 fresh episodes (the guide's R^2, the
held-out ELBO and IWAE bound, the model's exact log-likelihood). Prints one JSON line per variant.

    python research/probe_guide_start.py --start runs/drift/s3/start.pt --seed 3 --variants learned model model_message

Measured: docs/findings.md#the-models-move-in-the-guide.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from dataclasses import replace

import torch

from delip_pyro.data import collect_random, data_tensors
from delip_pyro.diagnostics.quality import HELDOUT_SEED_OFFSET, DiagnosticConfig, evaluate_model
from delip_pyro.envs import LAYOUTS, layout
from delip_pyro.inference.guide import DelipGuide
from delip_pyro.inference.init.exact_guide import GridPosterior, fit_guide_to_posterior
from delip_pyro.inference.loading import load_model_and_guide

# variant -> (the guide's move, fit the exact paths' log q as well as the messages)
VARIANTS = {"learned": ("learned", True), "model": ("model", True), "model_message": ("model", False),
            "learned_message": ("learned", False)}


def _progress(variant: str, step: int, loss: float) -> None:
    if step % 250 == 0:
        print(f"{variant}: step {step}, loss {loss:.2f}", file=sys.stderr, flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--start", required=True, help="a saved start (probe_svi_drift.py's start.pt)")
    p.add_argument("--seed", type=int, required=True, help="the seed the start was trained with (its data)")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=sorted(VARIANTS))
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--episodes", type=int, default=2000)
    p.add_argument("--layout", choices=sorted(LAYOUTS), default="task")
    args = p.parse_args(argv)
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    env = layout(args.layout)
    data = collect_random(args.episodes, seed=args.seed, config=env)
    held = collect_random(300, seed=HELDOUT_SEED_OFFSET + args.seed, config=env)
    model, saved_guide, _ = load_model_and_guide(args.start)
    obs, act, rew = data_tensors(data)
    posterior = GridPosterior(model, obs, act, rew)
    for v in args.variants:
        move, fit_paths = VARIANTS[v]
        torch.manual_seed(args.seed)
        guide = DelipGuide(model.config.latent_dim, replace(saved_guide.config, move=move), model.config)
        guide.bind_model(model)
        guide.set_variance_clamp(bool(saved_guide.clamp_on))
        t0 = time.time()
        losses = fit_guide_to_posterior(guide, posterior, obs, act, rew, args.steps, seed=args.seed, fit_paths=fit_paths,
                                        on_step=lambda loss, n=iter(range(1, args.steps + 1)): _progress(v, next(n), loss))
        guide.eval()
        r = evaluate_model(model, guide, held, DiagnosticConfig(iwae_particles=16, k_steps=(1,)), seed=args.seed)
        print(json.dumps({"seed": args.seed, "variant": v, "seconds": round(time.time() - t0),
                          "loss_first_last": [round(losses[0], 2), round(sum(losses[-50:]) / 50, 2)],
                          "guide_r2": round(r["alignment"]["guide_r2_position_on_latent"], 3),
                          "elbo": round(r["heldout_elbo_per_step"], 3), "iwae": round(r["heldout_iwae_per_step"], 3),
                          "exact": round(r["heldout_log_likelihood_per_step"], 3)}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
