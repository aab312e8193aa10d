"""The model-quality target: Full-Env on 8,000 random-policy episodes, per seed: doors found, goal
reward found, minutes. Each seed collects its own data, trains within a wall-clock budget and is
scored on fresh held-out episodes by ``delip_pyro.diagnostics.quality.evaluate_model``.

    flock /tmp/delip-bench.lock python scripts/bench_model_quality.py --seeds 0 1 2 3 4 --budget-s 900 --out runs/quality

Training options not given here keep the defaults of ``delip train``, except that the budget, not
a step limit, ends training; pass others as JSON, e.g.
``--train '{"lr": 0.003}' --model '{"latent_dim": 2}'``; the start: ``--init '{"method": "grid-em"}'``
and the grid EM's settings ``--grid '{"iters": 50}'``. The budget covers the start and SVI together.
Measured figures: docs/findings.md#why-the-grid-em-start.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import torch

from delip_pyro.data import collect_random
from delip_pyro.envs import LAYOUTS, layout
from delip_pyro.diagnostics.plots import plot_diagnostic
from delip_pyro.diagnostics.quality import HELDOUT_SEED_OFFSET, DiagnosticConfig, evaluate_model
from delip_pyro.inference.guide import GuideConfig
from delip_pyro.inference.init.grid_em import GridEMConfig
from delip_pyro.inference.init.start import InitConfig
from delip_pyro.inference.loading import load_model_and_guide
from delip_pyro.inference.model import ModelConfig
from delip_pyro.inference.training import TrainConfig, Trainer
from delip_pyro.io import atomic_write_json, run_metadata, source_commit


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--episodes", type=int, default=8000)
    p.add_argument("--budget-s", type=float, default=0.0, help="training wall-clock budget per seed (default 0: delip train's own step limit)")
    p.add_argument("--layout", choices=sorted(LAYOUTS), default="task", help="the task's doors, or doors at -9, -2, 5, 10 with the goal at index 3")
    p.add_argument("--out", default="runs/quality", help="folder for checkpoints and results")
    p.add_argument("--train", default="{}", help="JSON of TrainConfig overrides")
    p.add_argument("--model", default="{}", help="JSON of ModelConfig overrides")
    p.add_argument("--guide", default="{}", help="JSON of GuideConfig overrides")
    p.add_argument("--init", default="{}", help="JSON of InitConfig overrides (the start)")
    p.add_argument("--grid", default="{}", help="JSON of GridEMConfig overrides (a grid-em start)")
    p.add_argument("--eval-episodes", type=int, default=500)
    p.add_argument("--resume", action="store_true", help="continue seeds whose checkpoints exist")
    p.add_argument("--force", action="store_true")
    args = p.parse_args(argv)
    warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
    source_commit()  # read (and cached) now: the results record the code the runs started from, not a later checkout's
    out = Path(args.out)
    # a wall-clock budget, if given, replaces the step limit (unless --train sets one)
    budget = {"time_budget_s": args.budget_s, "max_steps": 0} if args.budget_s else {}
    tc = TrainConfig(**{**budget, **json.loads(args.train)})
    env = layout(args.layout)
    mc, gc = ModelConfig(**json.loads(args.model)), GuideConfig(**json.loads(args.guide))
    ic, grc = InitConfig(**json.loads(args.init)), GridEMConfig(**json.loads(args.grid))
    rows = []
    dc = DiagnosticConfig()
    for seed in args.seeds:
        ck = out / f"seed{seed}.pt"
        data = collect_random(args.episodes, seed=seed, config=env)
        t0 = time.perf_counter()
        resume = args.resume and ck.exists()
        summary = Trainer(data, ck, seed, mc, gc, tc, resume=resume, force=args.force, progress=True, init_config=ic, grid_config=grc).run()
        minutes = (time.perf_counter() - t0) / 60
        model, guide, _ = load_model_and_guide(ck)
        held = collect_random(args.eval_episodes, seed=HELDOUT_SEED_OFFSET + seed, config=env)
        res = evaluate_model(model, guide, held, dc, seed=seed)
        plot_diagnostic(res, out / f"seed{seed}.png")
        res.pop("grid")
        row = {
            "seed": seed,
            "doors_found": res["doors_found"],
            "goal_reward_found": res["goal_reward_found"],
            "r2": round(res["alignment"]["r2_position_on_latent"], 3),
            "spurious_door_regions": res["spurious_door_regions"],
            "guide_r2": round(res["alignment"]["guide_r2_position_on_latent"], 3),
            "guide_posterior_mean_r2": _round(res["alignment"]["guide_posterior_mean_r2"]),
            "heldout_elbo_per_step": round(res["heldout_elbo_per_step"], 3),
            "heldout_iwae_per_step": res.get("heldout_iwae_per_step"),
            "exact_log_likelihood_per_step": res["heldout_log_likelihood_per_step"],
            "elbo_gap_per_step": None if res["heldout_log_likelihood_per_step"] is None else round(res["heldout_log_likelihood_per_step"] - res["heldout_elbo_per_step"], 3),
            # the same gap with the ELBO from the IWAE's 64 draws an episode (one draw is heavy-tailed)
            "elbo_many_draws_gap_per_step": _round(res["elbo_many_draws_gap_per_step"]),
            # their standard errors over the held-out episodes
            "elbo_gap_se_per_step": _round(res["elbo_gap_se_per_step"]),
            "elbo_many_draws_gap_se_per_step": _round(res["elbo_many_draws_gap_se_per_step"]),
            # the model's exact held-out log-likelihood after training less the start's (the trainer's episodes)
            "exact_vs_start": _exact_vs_start(summary),
            "k_step_accuracy": res["k_step_accuracy"],
            "no_door_baseline_accuracy": res["no_door_baseline_accuracy"],
            "minutes": round(minutes, 2),
            "epochs": summary["epochs"],
            "s_per_step": round(summary["seconds_per_step"], 3),
            "stop_reason": summary["stop_reason"],
            "init": summary["init"],
        }
        rows.append(row)
        atomic_write_json(out / f"seed{seed}.json", res)
        print(json.dumps(row), flush=True)
    ok = sum(r["doors_found"] == 4 and r["goal_reward_found"] and not r["spurious_door_regions"] for r in rows)
    print(f"all 4 doors, the goal reward and no spurious door: {ok} of {len(rows)} seeds; doors per seed {[r['doors_found'] for r in rows]}")
    print(f"guide_r2_min: {_worst(rows, 'guide_r2', min)} elbo_gap_max: {_worst(rows, 'elbo_gap_per_step', max)} "
          f"exact_vs_start_min: {_worst(rows, 'exact_vs_start', min)} guide_posterior_mean_r2_min: {_worst(rows, 'guide_posterior_mean_r2', min)} "
          f"elbo_many_draws_gap_max: {_worst(rows, 'elbo_many_draws_gap_per_step', max)}")
    atomic_write_json(out / "summary.json", {"rows": rows, "successes": ok, **run_metadata(None, {"train": tc.to_dict(), "model": mc.to_dict(), "guide": gc.to_dict(), "init": ic.to_dict(), "grid": grc.to_dict(), "diagnostic": dc.to_dict()}, seeds=args.seeds)})
    return 0


def _round(v: float | None) -> float | None:
    return None if v is None else round(v, 3)


def _exact_vs_start(summary: dict) -> float | None:
    """The exact held-out log-likelihood per step after training less the start's (None without a grid-em start or a 1-D latent)."""
    start = (summary.get("init") or {}).get("exact_heldout_per_step")
    end = summary.get("exact_heldout_per_step")
    return None if start is None or end is None else round(end - start, 3)


def _worst(rows: list[dict], key: str, pick) -> float | None:
    """The worst value of ``key`` over the seeds (None if no seed has one)."""
    values = [r[key] for r in rows if r.get(key) is not None]
    return pick(values) if values else None


if __name__ == "__main__":
    raise SystemExit(main())
