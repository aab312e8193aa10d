"""Seconds per SVI step (batch 100, T = 100) and per epoch over 8,000 episodes, Trace vs JitTrace ELBO.

    flock /tmp/delip-bench.lock python scripts/bench_svi.py [--steps 20] [--threads 1] [--combiner smoother residual full] [--move model learned] [--emission auto learned model first] [--rnn-hidden 10 32] [--elbo trace jit]
    flock /tmp/delip-bench.lock python scripts/bench_svi.py --trainer-objective elbo elbo-teacher exact-paths exact-elbo [--emission model] [--rnn-hidden 10 32]

With no options it times the guide ``delip train`` uses (the smoother with the model's move and
``emission="auto"``) under Trace_ELBO.

An epoch is measured directly (one pass of balanced mini-batches over 8,000 episodes) unless
--no-epoch. JIT runs under ``torch.jit.optimized_execution(False)`` (the default executor spent
minutes optimising the unrolled graph). Measured figures: docs/findings.md#svi-step-time.
"""

from __future__ import annotations

import argparse
import itertools
import time
import warnings

import pyro
import torch
from pyro.infer import SVI, JitTrace_ELBO, Trace_ELBO
from pyro.optim import ClippedAdam

from delip_pyro.data import BalancedBatchSampler, collect_random, data_tensors
from delip_pyro.inference.guide import GuideConfig
from delip_pyro.inference.loading import build
from delip_pyro.inference.model import ModelConfig


def bench(elbo_name: str, combiner: str, latent_dim: int, data, steps: int, epoch: bool, seed: int, move: str = "learned",
          emission: str = "learned", rnn_hidden: int = 10, n_components: int = 4) -> dict:
    torch.manual_seed(seed)
    pyro.clear_param_store()
    model, guide = build(ModelConfig(latent_dim=latent_dim),
                         GuideConfig(combiner=combiner, move=move, emission=emission, rnn_hidden=rnn_hidden, n_components=n_components))
    model.set_variance_clamp(True)
    guide.set_variance_clamp(True)
    obs, act, rew = data_tensors(data)
    N = obs.shape[0]
    ann = torch.tensor(1.0)

    def m(o, a, idx, an, r, *, n_total):
        return model.model(o, a, r, index=idx, n_total=n_total, annealing=an)

    def g(o, a, idx, an, r, *, n_total):
        return guide.guide(o, a, r, index=idx, n_total=n_total, annealing=an)

    svi = SVI(m, g, ClippedAdam({"lr": 1e-3, "clip_norm": 10.0}), JitTrace_ELBO() if elbo_name == "jit" else Trace_ELBO())
    sampler = BalancedBatchSampler(data.returns(), 100, 5, seed=seed)

    def step():
        idx = torch.as_tensor(sampler.sample())
        return svi.step(obs[idx], act[idx], idx, ann, rew[idx], n_total=N)

    with torch.jit.optimized_execution(False):
        t0 = time.perf_counter()
        step()
        first = time.perf_counter() - t0
        for _ in range(2):
            step()
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        per_step = (time.perf_counter() - t0) / steps
        out = {"elbo": elbo_name, "combiner": combiner, "move": move, "emission": guide.config.emission, "rnn_hidden": rnn_hidden, "n_components": n_components, "latent_dim": latent_dim, "first_step_s": round(first, 3), "s_per_step": round(per_step, 4)}
        if epoch:
            t0 = time.perf_counter()
            for _ in range(len(sampler)):
                step()
            out["s_per_epoch_8000"] = round(time.perf_counter() - t0, 2)
            out["steps_per_epoch"] = len(sampler)
    return out


TRAINER_OBJECTIVES = {
    "elbo": {"teacher_weight": 0.0},  # the Trainer's Trace_ELBO step (model and guide by the ELBO alone)
    "elbo-teacher": {},  # the default: the ELBO with the exact messages as the guide's teacher (auto weight)
    "exact-paths": {"model_states": "exact", "exact_guide": "paths"},
    "exact-elbo": {"model_states": "exact", "exact_guide": "elbo"},
}


def bench_trainer(objective: str, data, steps: int, seed: int, move: str, emission: str, rnn_hidden: int, n_components: int,
                  start_gradient: str = "auto") -> dict:
    """Seconds per SVI step of the Trainer's own objective (``TRAINER_OBJECTIVES``), from a random
    start (the step's cost does not depend on the start, and the grid-EM start takes minutes)."""
    import tempfile
    from pathlib import Path

    from delip_pyro.inference.init.start import InitConfig
    from delip_pyro.inference.training import TrainConfig, Trainer

    torch.manual_seed(seed)
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(data, Path(tmp) / "m.pt", seed=seed, guide_config=GuideConfig(move=move, emission=emission, rnn_hidden=rnn_hidden, n_components=n_components,
                                                                         start_gradient=start_gradient),
                     config=TrainConfig(**TRAINER_OBJECTIVES[objective]), init_config=InitConfig(method="random"), progress=False)
        one = torch.tensor(1.0)
        refresh_s = 0.0
        if tr.config.teacher_weight:  # the teacher's messages, recomputed at each epoch's start
            t0 = time.perf_counter()
            tr._refresh_teacher()
            refresh_s = time.perf_counter() - t0
        for _ in range(2):
            tr._svi_step(tr.sampler.sample(), one, one)
        t0 = time.perf_counter()
        for _ in range(steps):
            tr._svi_step(tr.sampler.sample(), one, one)
        per_step = (time.perf_counter() - t0) / steps
    # the refresh spread over an epoch's steps: what a step costs in training
    per_epoch_step = per_step + refresh_s / max(1, len(tr.sampler))
    return {"objective": objective, "move": move, "emission": tr.guide.config.emission, "rnn_hidden": rnn_hidden, "n_components": n_components,
            "start_gradient": tr.guide.config.start_gradient, "teacher_weight": tr.config.teacher_weight, "s_per_step": round(per_step, 4),
            "teacher_refresh_s": round(refresh_s, 3), "s_per_step_with_refresh": round(per_epoch_step, 4)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--episodes", type=int, default=8000)
    p.add_argument("--latent-dim", type=int, default=1)
    p.add_argument("--combiner", nargs="+", default=["smoother"], choices=["residual", "full", "smoother"])
    p.add_argument("--move", nargs="+", default=["model"], choices=["learned", "model"], help="the smoother's move (GuideConfig.move)")
    p.add_argument("--emission", nargs="+", default=["auto"], choices=["auto", "learned", "model", "first"],
                   help="the smoother's emission (GuideConfig.emission; 'model' and 'first' need --move model)")
    p.add_argument("--rnn-hidden", nargs="+", type=int, default=[GuideConfig().rnn_hidden], help="the guide's BiLSTM units (GuideConfig.rnn_hidden)")
    p.add_argument("--components", nargs="+", type=int, default=[GuideConfig().n_components],
                   help="the guide's mixture components (GuideConfig.n_components)")
    p.add_argument("--start-gradient", nargs="+", default=[GuideConfig().start_gradient], choices=["auto", "pathwise", "regions"],
                   help="how q(s_1)'s draw passes gradients, with --trainer-objective (GuideConfig.start_gradient)")
    p.add_argument("--elbo", nargs="+", default=["trace"], choices=["trace", "jit"], help="'jit' cannot trace the model's move")
    p.add_argument("--no-epoch", action="store_true", help="skip the full-epoch measurement")
    p.add_argument("--trainer-objective", nargs="+", default=[], choices=sorted(TRAINER_OBJECTIVES),
                   help="time the Trainer's own step instead (the smoother with --move and --emission): the ELBO alone, the "
                        "ELBO with the exact messages as the guide's teacher (the default), or the model's gradient at exact grid-posterior paths with the guide by log q of them or by its ELBO")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    pyro.enable_validation(False)
    warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
    data = collect_random(args.episodes, seed=args.seed)
    rows = []
    print(f"batch 100, T = {data.n_steps}, {args.threads} thread(s), {args.episodes} episodes per epoch")
    runs = [(c, m, e) for c in args.combiner for m in (args.move if c == "smoother" else ["learned"])
            for e in (args.emission if (c, m) == ("smoother", "model") else ["learned"])]
    for e in set(args.emission) - {"learned", "auto"}:
        if not any(e == used for _, _, used in runs):
            p.error(f"--emission {e} needs --combiner smoother and --move model")
    if min(args.rnn_hidden) < 1:
        p.error(f"--rnn-hidden must be >= 1, got {min(args.rnn_hidden)}")
    if min(args.components) < 1:
        p.error(f"--components must be >= 1, got {min(args.components)}")
    if "jit" in args.elbo and any(m == "model" for c, m, _ in runs if c == "smoother"):
        p.error("--elbo jit cannot trace the model's move (--move model); pass --elbo trace with it")
    if args.trainer_objective:
        for objective, move, emission, hidden, k, sg in itertools.product(args.trainer_objective, args.move, args.emission, args.rnn_hidden,
                                                                          args.components, args.start_gradient):
            r = bench_trainer(objective, data, args.steps, args.seed, move, emission, hidden, k, sg)
            rows.append(r)
            print(f"trainer {objective:12s} {move:7s} {r['emission']:7s} {hidden:3d} units {k} components {r['start_gradient']} {r['s_per_step']:.4f} s/step"
                  + (f" ({r['s_per_step_with_refresh']:.4f} with the teacher's refresh of {r['teacher_refresh_s']:.1f} s an epoch)"
                     if r["teacher_refresh_s"] else ""), flush=True)
    bare_runs = [] if args.trainer_objective else runs  # the bare SVI's timings, unless the Trainer's were asked for
    for (combiner, move, emission), hidden, k, elbo in itertools.product(bare_runs, args.rnn_hidden, args.components, args.elbo):
        r = bench(elbo, combiner, args.latent_dim, data, args.steps, not args.no_epoch, args.seed, move, emission, hidden, k)
        rows.append(r)
        print(
            f"{combiner:9s} {move:7s} {r['emission']:7s} {hidden:3d} units {k} components {elbo:6s} {r['s_per_step']:.4f} s/step (first step {r['first_step_s']:.2f} s)"
            + (f", {r['s_per_epoch_8000']:.1f} s/epoch ({r['steps_per_epoch']} steps)" if "s_per_epoch_8000" in r else ""),
            flush=True,
        )
    if args.json:
        from delip_pyro.io import atomic_write_json, run_metadata

        atomic_write_json(args.json, {"results": rows, **run_metadata(args.seed, vars(args))})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
