"""Does the diagnostic's door count depend on how the latent is aligned with position? For each
trained checkpoint, the doors, spurious regions and goal under the affine map fitted by least
squares ("mean") and by least absolute deviations ("median"), on the benchmark's fresh episodes,
with the model's learned landmarks in its own latent beside them.

    python research/probe_alignment_fit.py runs/quality/seed0.pt:0 --layout second
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import numpy as np
import torch

from delip_pyro import __version__
from delip_pyro.diagnostics.quality import DiagnosticConfig, evaluate_model
from delip_pyro.diagnostics.regions import on_regions

from _checkpoints import add_checkpoint_arguments, scored_checkpoints


def latent_landmarks(model, threshold: float = 0.5, points: int = 4001) -> list[list[float]]:
    """The centres of each signal's "on" regions along the model's own 1-D latent (its box, widened)."""
    tr = model.transition
    lo, hi = float(tr.low.detach().reshape(-1)[0]), float(tr.high.detach().reshape(-1)[0])
    grid = np.linspace(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo), points)
    with torch.no_grad():
        mu = model.observation_params(torch.as_tensor(grid, dtype=torch.float32)[:, None])[0].numpy()
    return [[round(0.5 * (a + b), 2) for a, b in on_regions(grid, mu[:, k], threshold)] for k in range(mu.shape[1])]


def read(model, guide, held, config: DiagnosticConfig) -> dict:
    out = {}
    for fit in ("mean", "median"):
        r = evaluate_model(model, guide, held, replace(config, alignment_fit=fit))
        a = r["alignment"]
        out[fit] = {"doors": r["doors_found"], "spurious": r["spurious_door_regions"], "goal": r["goal_reward_found"],
                    "door_regions": r["predicted_door_regions"], "position_slope": round(1.0 / a["slope"][0], 4) if a["slope"][0] else None,
                    "r2": round(a["r2_position_on_latent"], 4)}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_checkpoint_arguments(p, episodes=500)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    config = DiagnosticConfig(iwae_particles=0, guide_draws=0)
    for path, seed, model, guide, held in scored_checkpoints(args):
        row = {"checkpoint": path, "seed": seed, "layout": args.layout, **read(model, guide, held, config),
               "moves": [round(float(v), 4) for v in model.transition.offset.detach().reshape(-1)],
               "latent_landmarks": latent_landmarks(model) if model.latent_dim == 1 else None, "version": __version__}
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
