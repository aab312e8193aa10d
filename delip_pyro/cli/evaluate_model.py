"""``delip evaluate-model``: the model-quality diagnostic of a ``delip train`` checkpoint, as JSON and a figure."""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ..checkpoint import CheckpointError
from ..config import add_dataclass_arguments, dataclass_from_arguments
from ..data import TrajectoryDataset, collect_random
from ..diagnostics.plots import plot_diagnostic
from ..diagnostics.quality import HELDOUT_SEED_OFFSET, DiagnosticConfig, evaluate_model
from ..envs import DoorsConfig
from ..inference.loading import load_model_and_guide
from ..io import atomic_write_json, run_metadata
from . import CommandError, check_output


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``delip evaluate-model``: checkpoint, outputs, held-out data, and the diagnostic's settings."""
    p.add_argument("--model", required=True, help="checkpoint written by `delip train`")
    p.add_argument("--out", required=True, help="result JSON file")
    p.add_argument("--data", default=None, help="held-out dataset (.npz); default: fresh random-policy episodes")
    p.add_argument("--seed", type=int, default=0, help="seed of the ELBO estimate and of the fresh episodes (collected with seed 1000003 + SEED)")
    p.add_argument("--figure", default=None, help="PNG of predicted vs true signals and rewards (default: OUT with .png)")
    p.add_argument("--num-threads", type=int, default=1)
    p.add_argument("--force", action="store_true", help="replace existing outputs")
    add_dataclass_arguments(p, DiagnosticConfig, title="diagnostic")


def run(args: argparse.Namespace) -> int:
    """Score the checkpoint on held-out episodes, write the result and its figure, print the headline."""
    config = dataclass_from_arguments(DiagnosticConfig, args)
    out = check_output(args.out, args.force)
    fig = check_output(args.figure if args.figure else out.with_suffix(".png"), args.force)
    torch.set_num_threads(args.num_threads)
    try:
        model, guide, ck = load_model_and_guide(args.model)
    except CheckpointError as e:
        raise CommandError(str(e)) from None
    data = _heldout_data(args, config, ck)
    result = evaluate_model(model, guide, data, config, seed=args.seed, use_rewards=ck.get("mode") != "pretrain")
    result["mode"] = ck.get("mode")
    result["metadata"] = run_metadata(args.seed, config.to_dict(), model_checkpoint=str(args.model), data=str(args.data or "fresh random-policy episodes"))
    plot_diagnostic(result, fig)
    result["figure"] = str(fig)
    atomic_write_json(out, result)
    k = result["k_step_accuracy"]
    print(
        f"doors_found {result['doors_found']}/4, goal_reward_found {result['goal_reward_found']}, "
        f"R2 {result['alignment']['r2_position_on_latent']:.3f}, held-out ELBO/step {result['heldout_elbo_per_step']:.3f}, "
        f"k-step accuracy {', '.join(f'{a}: {b:.3f}' for a, b in k.items())} (no-door {result['no_door_baseline_accuracy']:.3f}); "
        f"wrote {out} and {fig}"
    )
    print(bounds_line(result))
    print(guide_line(result["alignment"]))
    return 0


def guide_line(alignment: dict) -> str:
    """The guide's R^2 of position in one line: on its posterior mean (its draws) and on its mean path."""
    mean = alignment.get("guide_posterior_mean_r2")
    line = f"guide R2: {alignment['guide_r2_position_on_latent']:.3f} on its mean path"
    return line + ("" if mean is None else f", {mean:.3f} on its posterior mean")


def bounds_line(result: dict) -> str:
    """The guide's gap in one line: ELBO <= IWAE <= exact per step, or the particle smoother's
    figures where no exact value exists."""
    iwae, exact = result["heldout_iwae_per_step"], result["heldout_log_likelihood_per_step"]
    bounds = [f"held-out ELBO {result['heldout_elbo_per_step']:.3f}"]
    if iwae is not None:
        bounds[0] += f" (from {result['iwae_particles']} draws an episode: {result['heldout_elbo_many_draws_per_step']:.3f})"
        bounds.append(f"IWAE (K={result['iwae_particles']}) {iwae:.3f}")
    if exact is not None:
        bounds.append(f"exact log-likelihood {exact:.3f}")
    line = "per step: " + " <= ".join(bounds)
    if exact is not None:
        se = result.get("elbo_gap_se_per_step")
        line += (f"; gap: ELBO {result['elbo_gap_per_step']:.3f}" + ("" if se is None else f" +- {se:.3f}")
                 + ("" if iwae is None else f", IWAE {result['iwae_gap_per_step']:.3f}"))
    if iwae is None:
        line += " (IWAE skipped)"
    sm = result.get("smoother")
    if sm is not None:
        line += (
            f"; particle smoother ({sm['particles']} particles, first {sm['episodes']} episodes): log-likelihood "
            f"{sm['log_likelihood_per_step']:.3f}, R2 {sm['r2_position_on_latent']:.3f} (guide's {sm['guide_r2_position_on_latent']:.3f})"
        )
    return line


def _heldout_data(args: argparse.Namespace, config: DiagnosticConfig, ck: dict) -> TrajectoryDataset:
    """``--data``, or fresh random-policy episodes of the checkpoint's task, seeded far from the
    small seeds datasets are usually collected with (so never the training data)."""
    if args.data:
        return TrajectoryDataset.load(args.data)
    env = DoorsConfig.from_dict(ck.get("data", {}).get("env") or {})
    return collect_random(config.episodes, HELDOUT_SEED_OFFSET + args.seed, env)
