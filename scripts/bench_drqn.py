#!/usr/bin/env python
"""Benchmark the DRQN baseline: training time on 8,000 random-policy episodes and the greedy policy's
mean return over 100 evaluation episodes, beside the uniform random agent on the same episodes.

``--mode full`` (Full-Env), ``rewards-only`` (pretrain on a reward-free dataset, then learn the
reward from ``--reward-episodes`` episodes), or ``both``. Figures go to stdout and, as JSON, to
``--out``. Run benchmarks whose numbers you report alone: ``flock /tmp/delip-bench.lock ...``.
Measured figures: docs/findings.md#drqn.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from delip_pyro import __version__
from delip_pyro.baselines.drqn.agent import DRQNAgent
from delip_pyro.baselines.drqn.network import DRQNConfig, DRQNNetwork, td_loss
from delip_pyro.baselines.drqn.train import pretrained_body, train_stage
from delip_pyro.config import add_dataclass_arguments, dataclass_from_arguments
from delip_pyro.data import collect_random
from delip_pyro.evaluation import evaluate_agent
from delip_pyro.io import atomic_write_json, run_metadata
from delip_pyro.planning.agents import RandomAgent


def seconds_per_update(config: DRQNConfig, repeats: int = 20) -> float:
    """One update (online forward and backward, target forward, Adam) on a [batch, 100, D] batch."""
    net, tgt = DRQNNetwork(config.input_dim, config.hidden, config.lstm_hidden), DRQNNetwork(config.input_dim)
    opt = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    x = torch.randn(config.batch_size, 100, config.input_dim)
    a = torch.randint(0, 3, (config.batch_size, 100))
    r = torch.randn(config.batch_size, 100, 1)
    for i in range(repeats + 3):
        if i == 3:
            t0 = time.perf_counter()
        q, _ = net(x)
        with torch.no_grad():
            qt, _ = tgt(x)
        loss = td_loss(q, qt, a, r, config.gamma)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return (time.perf_counter() - t0) / repeats


def evaluate(network: DRQNNetwork, config: DRQNConfig, episodes: int, seed: int) -> dict:
    """The greedy DRQN and the random agent on the same episodes, through the evaluation loop."""
    agent = DRQNAgent(network, config.prev_action_reward)
    keys = ("mean_return", "stderr_return", "mean_regret", "stderr_regret", "seconds_per_step")
    res = evaluate_agent(agent, episodes, seed, progress=False)
    rnd = evaluate_agent(RandomAgent(), episodes, seed, progress=False)
    out = {"drqn": {k: res[k] for k in keys}, "random": {k: rnd[k] for k in keys}}
    out["drqn"]["mean_full_information_return"] = float(np.mean([r["full_information_return"] for r in res["per_episode"]]))
    return out


def report(name: str, train_s: float, epochs: int, ev: dict) -> None:
    """Print a mode's training time and its evaluation beside the random agent's."""
    d, r = ev["drqn"], ev["random"]
    print(f"{name}: trained {epochs} epochs in {train_s:.1f} s ({train_s / max(1, epochs) * 1e3:.1f} ms/epoch)")
    print(f"{name}: DRQN mean return {d['mean_return']:.2f} +- {d['stderr_return']:.2f}, mean regret "
          f"{d['mean_regret']:.2f}; random agent {r['mean_return']:.2f} +- {r['stderr_return']:.2f}; "
          f"full-information {d['mean_full_information_return']:.2f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mode", choices=("full", "rewards-only", "both"), default="full")
    p.add_argument("--episodes", type=int, default=8000, help="training (and reward-free pretraining) episodes")
    p.add_argument("--reward-episodes", type=int, default=100, help="Rewards-Only: episodes with rewards")
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0, help="data and initialisation seed")
    p.add_argument("--eval-seed", type=int, default=0, help="evaluation seed (as `delip plan --seed`)")
    p.add_argument("--compare", nargs="*", default=[], help="`delip plan` result files to print beside (e.g. the Oracle's)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="runs/bench_drqn/result.json", help="JSON result file")
    p.add_argument("--pretrained", default=None, help="Rewards-Only: reuse this pretraining checkpoint")
    p.add_argument("--save-dir", default=None, help="also keep the checkpoints here")
    p.add_argument("--no-progress", action="store_true")
    add_dataclass_arguments(p, DRQNConfig, title="DRQN")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = dataclass_from_arguments(DRQNConfig, args)
    save = Path(args.save_dir) if args.save_dir else None
    progress = not args.no_progress
    result = run_metadata(args.seed, config.to_dict(), threads=args.threads, episodes=args.episodes,
                          eval_seed=args.eval_seed, mode=args.mode, reward_episodes=args.reward_episodes,
                          eval_episodes=args.eval_episodes, cpu_count=os.cpu_count(),
                          load_average=os.getloadavg(), torch=torch.__version__, package=__version__)
    spu = seconds_per_update(config)
    result["seconds_per_update"] = spu
    print(f"seconds per update (batch {config.batch_size} x 100 steps, {args.threads} thread): {spu * 1e3:.1f} ms; "
          f"{config.max_epochs} epochs ~ {spu * config.max_epochs / 60:.1f} min")

    if args.mode in ("full", "both"):
        data = collect_random(args.episodes, args.seed)
        t0 = time.perf_counter()
        res = train_stage(data, config, args.seed, "train", save / "full.pt" if save else None, progress=progress)
        train_s = time.perf_counter() - t0
        ev = evaluate(res.network, config, args.eval_episodes, args.eval_seed)
        result["full_env"] = {"train_seconds": train_s, "epochs": res.epochs, "stop_reason": res.stop_reason,
                              "history": res.history, **ev}
        report("Full-Env", train_s, res.epochs, ev)

    if args.mode in ("rewards-only", "both"):
        small = collect_random(args.reward_episodes, args.seed + 2)
        if args.pretrained:
            body, pre_s, pre_epochs = pretrained_body(args.pretrained, config), float("nan"), 0
        else:
            free = collect_random(args.episodes, args.seed + 1).without_rewards()
            t0 = time.perf_counter()
            pre = train_stage(free, config, args.seed, "pretrain", save / "pretrain.pt" if save else None,
                              progress=progress)
            pre_s, pre_epochs = time.perf_counter() - t0, pre.epochs
            body = {k: v for k, v in pre.network.state_dict().items() if not k.startswith("head.")}
        t0 = time.perf_counter()
        res = train_stage(small, config, args.seed, "train", save / "rewards_only.pt" if save else None,
                          init_body=body, progress=progress)
        train_s = time.perf_counter() - t0
        ev = evaluate(res.network, config, args.eval_episodes, args.eval_seed)
        result["rewards_only"] = {"pretrain_seconds": pre_s, "pretrain_epochs": pre_epochs,
                                  "pretrained": args.pretrained, "train_seconds": train_s,
                                  "epochs": res.epochs, "reward_episodes": args.reward_episodes,
                                  "stop_reason": res.stop_reason, "history": res.history, **ev}
        if args.pretrained:
            print(f"Rewards-Only: body from {args.pretrained}")
        else:
            print(f"Rewards-Only: pretrained {pre_epochs} epochs in {pre_s:.1f} s on {args.episodes} reward-free episodes")
        report(f"Rewards-Only ({args.reward_episodes} reward episodes)", train_s, res.epochs, ev)

    for path in args.compare:
        other = json.loads(Path(path).read_text())
        print(f"{other.get('method')} ({path}, seed {other.get('seed')}, {other.get('episodes')} episodes): mean return "
              f"{other['mean_return']:.2f} +- {other.get('stderr_return', float('nan')):.2f}, "
              f"mean regret {other['mean_regret']:.2f}")
        result.setdefault("compare", {})[path] = {k: other.get(k) for k in ("method", "seed", "episodes", "mean_return",
                                                                             "stderr_return", "mean_regret")}
    atomic_write_json(args.out, json.loads(json.dumps(result, default=float)))
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
