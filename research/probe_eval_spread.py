"""How much do a checkpoint's target figures depend on which held-out episodes score it?

The model-quality benchmark scores each seed on one set of 500 fresh episodes (seed ``1000003 + S``).
This probe scores the same checkpoint on that set and on ``--sets - 1`` more fresh sets of the same
size (seeds ``2000029 + 1000 j + S``), by the benchmark's own diagnostic with the IWAE bound and the
posterior-mean draws left out: the guide's R^2, the one-draw ELBO's gap to the exact likelihood, the
exact likelihood, and the doors. It prints one JSON line per checkpoint with each set's figures and
their mean, spread and range.

    python research/probe_eval_spread.py runs/quality/seed4.pt:4 --sets 5
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import numpy as np
import torch

from delip_pyro import __version__
from delip_pyro.data import collect_random
from delip_pyro.diagnostics.quality import HELDOUT_SEED_OFFSET, DiagnosticConfig, evaluate_model

from _checkpoints import add_checkpoint_arguments, scored_checkpoints

EXTRA_SEED_OFFSET = 2_000_029
KEYS = ("guide_r2", "elbo_gap", "exact", "doors", "spurious")


def set_seeds(seed: int, sets: int) -> list[int]:
    """The data seeds of the ``sets`` held-out sets for checkpoint seed ``seed``: the benchmark's first."""
    return [HELDOUT_SEED_OFFSET + seed] + [EXTRA_SEED_OFFSET + 1000 * j + seed for j in range(1, sets)]


def score(model, guide, held, seed: int, config: DiagnosticConfig) -> dict:
    """The target figures of one held-out set."""
    r = evaluate_model(model, guide, held, config, seed=seed)
    return {"guide_r2": round(r["alignment"]["guide_r2_position_on_latent"], 4), "elbo_gap": round(r["elbo_gap_per_step"], 3),
            "exact": round(r["heldout_log_likelihood_per_step"], 3), "doors": r["doors_found"], "spurious": r["spurious_door_regions"]}


def summarise(rows: list[dict]) -> dict:
    """Each figure's mean, standard deviation and range over the sets."""
    out = {}
    for k in KEYS:
        v = np.array([r[k] for r in rows], dtype=float)
        out[k] = {"mean": round(float(v.mean()), 4), "sd": round(float(v.std(ddof=1)) if len(v) > 1 else 0.0, 4),
                  "min": round(float(v.min()), 4), "max": round(float(v.max()), 4)}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_checkpoint_arguments(p, episodes=500)
    p.add_argument("--sets", type=int, default=5, help="held-out sets of --episodes each, the benchmark's first")
    args = p.parse_args(argv)
    if args.sets < 2 or args.episodes < 1:
        p.error(f"--sets must be >= 2 and --episodes >= 1, got {args.sets} and {args.episodes}")
    torch.set_num_threads(1)
    config = replace(DiagnosticConfig(), iwae_particles=0, guide_draws=0)
    for path, seed, model, guide, held in scored_checkpoints(args):
        first, *more = set_seeds(seed, args.sets)
        sets = [(first, held)] + [(s, collect_random(args.episodes, seed=s, config=held.env_config)) for s in more]
        rows = [{"data_seed": s, **score(model, guide, data, seed, config)} for s, data in sets]
        print(json.dumps({"checkpoint": path, "seed": seed, "episodes": args.episodes, "sets": rows, "summary": summarise(rows),
                          "version": __version__}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
