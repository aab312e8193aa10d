"""The evaluation loop (any agent on the true robot-doors environment) and the ``delip plan`` command.

Episode ``i`` of a run with seed ``S`` draws its environment and agent randomness from
``SeedSequence([S, i])``, so episodes are independent of each other: an interrupted run resumes
from its partial file and gives the same numbers as an uninterrupted one.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .config import add_dataclass_arguments, dataclass_from_arguments
from .envs import DoorsConfig, DoorsPOMDP, RobotDoorsEnv
from .io import atomic_write_json, run_metadata


def episode_seeds(seed: int, episode: int) -> tuple[int, np.random.Generator]:
    """The environment's seed and the agent's generator for one episode."""
    env_ss, agent_ss = np.random.SeedSequence([seed, episode]).spawn(2)
    return int(env_ss.generate_state(1)[0]), np.random.default_rng(agent_ss)


def run_episode(agent, episode: int, seed: int, config: DoorsConfig) -> dict:
    """One episode of ``config.horizon`` steps; returns its record (return, regret, timing, x0)."""
    env = RobotDoorsEnv(config)
    env_seed, agent_rng = episode_seeds(seed, episode)
    obs, info = env.reset(seed=env_seed)
    x0 = info["position"]
    agent_seconds = 0.0
    t0 = time.perf_counter()
    agent.reset(np.asarray(obs, dtype=np.float64), agent_rng)
    agent_seconds += time.perf_counter() - t0
    total, discount, actions = 0.0, 1.0, []
    for _ in range(config.horizon):
        t0 = time.perf_counter()
        a = int(agent.act())
        agent_seconds += time.perf_counter() - t0
        obs, r, _term, _trunc, info = env.step(a)
        t0 = time.perf_counter()
        agent.observe(a, np.asarray(obs, dtype=np.float64), float(r))
        agent_seconds += time.perf_counter() - t0
        total += discount * r
        discount *= config.gamma
        actions.append(a)
    best = float(DoorsPOMDP(config).full_information_return(np.array([x0]))[0])
    return {"episode": episode, "return": total, "regret": best - total, "full_information_return": best,
            "x0": x0, "steps": config.horizon, "agent_seconds": agent_seconds,
            "action_counts": np.bincount(actions, minlength=3).tolist()}


def summarise(agent, records: list[dict], seed: int, config: DoorsConfig) -> dict:
    """The result file's content from per-episode records."""
    returns = np.array([r["return"] for r in records])
    regrets = np.array([r["regret"] for r in records])
    steps = sum(r["steps"] for r in records)
    describe = getattr(agent, "describe", None)
    n = len(records)
    result = run_metadata(seed, {"env": config.to_dict(), "agent": describe() if callable(describe) else {}})
    result.update({
        "method": agent.name,
        "episodes": n,
        "mean_return": float(returns.mean()),
        "stderr_return": float(returns.std(ddof=1) / math.sqrt(n)) if n > 1 else 0.0,
        "mean_regret": float(regrets.mean()),
        "stderr_regret": float(regrets.std(ddof=1) / math.sqrt(n)) if n > 1 else 0.0,
        "seconds_per_step": float(sum(r["agent_seconds"] for r in records) / steps),
        "simulations_per_step": getattr(agent, "simulations_per_step", None),
        "returns": returns.tolist(),
        "regrets": regrets.tolist(),
        "per_episode": records,
    })
    return result


def evaluate_agent(agent, episodes: int, seed: int, env_config: DoorsConfig | None = None,
                   progress: bool = True, completed: list[dict] | None = None,
                   on_episode: Callable[[list[dict]], None] | None = None) -> dict:
    """Run ``agent`` for ``episodes`` episodes on the true environment and summarise.

    Keys: method, episodes, seed, mean_return, stderr_return, mean_regret, seconds_per_step,
    simulations_per_step, config, version, returns and regrets (per episode), per_episode records.
    ``completed`` holds records of episodes already run (resume); ``on_episode(records)`` is called
    after every episode (to save progress).
    """
    if not (isinstance(episodes, int) and episodes >= 1):
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    config = env_config if env_config is not None else DoorsConfig()
    records = sorted(completed or [], key=lambda r: r["episode"])
    done = {r["episode"] for r in records}
    todo = [i for i in range(episodes) if i not in done]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=episodes, initial=episodes - len(todo), desc=f"evaluating {agent.name}", unit="episode")
    try:
        for i in todo:
            records.append(run_episode(agent, i, seed, config))
            records.sort(key=lambda r: r["episode"])
            if on_episode is not None:
                on_episode(records)
            if bar is not None:
                rets = [r["return"] for r in records]
                regs = [r["regret"] for r in records]
                spp = sum(r["agent_seconds"] for r in records) / sum(r["steps"] for r in records)
                bar.set_postfix(ret=f"{np.mean(rets):.2f}", regret=f"{np.mean(regs):.2f}", s_step=f"{spp:.4f}")
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return summarise(agent, [r for r in records if r["episode"] < episodes], seed, config)


# --- the `delip plan` command -------------------------------------------------------------------
def _make_agent(args: argparse.Namespace, config: DoorsConfig):
    from .agents import DELIPAgent, OracleAgent, RandomAgent
    from .cli import CommandError
    from .filtering import FilterConfig
    from .learned_simulator import LearnedSimulatorConfig
    from .planning import POMCPConfig

    pomcp = dataclass_from_arguments(POMCPConfig, args, prefix="pomcp")
    filt = dataclass_from_arguments(FilterConfig, args, prefix="filter")
    if args.random:
        return RandomAgent()
    if args.oracle:
        return OracleAgent(config, pomcp, filt)
    if args.model:
        try:  # the Pyro-free loader first; the training module's is the same function
            from .model import load_model
        except ImportError:
            try:
                from .training import load_model
            except ImportError as e:
                raise CommandError(f"--model needs delip_pyro.training.load_model, which is unavailable: {e}") from None
        model = load_model(args.model)
        learned = dataclass_from_arguments(LearnedSimulatorConfig, args, prefix="learned")
        return DELIPAgent(model, pomcp, filt, learned, seed=args.seed)
    try:
        from .baselines.drqn import DRQNAgent
    except ImportError as e:
        raise CommandError(f"--drqn needs delip_pyro.baselines.drqn.DRQNAgent, which is unavailable: {e}") from None
    return DRQNAgent.from_checkpoint(args.drqn)


def _plan(args: argparse.Namespace) -> int:
    from .cli import CommandError

    out = Path(args.out)
    partial = out.with_name(out.name + ".partial.json")
    if out.exists() and not args.force:
        raise CommandError(f"{out}: already exists; pass --force to replace it")
    if args.episodes < 1:
        raise CommandError(f"--episodes must be >= 1, got {args.episodes}")
    if args.threads < 1:
        raise CommandError(f"--threads must be >= 1, got {args.threads}")
    try:
        import torch

        torch.set_num_threads(args.threads)
    except ImportError:  # torch is a dependency; only --model and --drqn need it
        pass
    config = dataclass_from_arguments(DoorsConfig, args, prefix="env")
    agent = _make_agent(args, config)
    describe = getattr(agent, "describe", None)
    fingerprint = {"method": agent.name, "seed": args.seed, "env": config.to_dict(),
                   "agent": describe() if callable(describe) else {}, "source": args.model or args.drqn}
    fingerprint = json.loads(json.dumps(fingerprint, default=str))
    completed = []
    if partial.exists():
        state = json.loads(partial.read_text())
        if not args.resume:
            raise CommandError(f"{partial}: a partial run exists; pass --resume to continue it or delete it")
        if state.get("fingerprint") != fingerprint:
            raise CommandError(f"{partial}: was written with other settings (method, seed, env or agent); "
                               "it cannot be resumed with these")
        completed = state["records"]
        print(f"resuming: {len(completed)} episodes already done")

    def save(records):
        atomic_write_json(partial, {"fingerprint": fingerprint, "records": records})

    result = evaluate_agent(agent, args.episodes, args.seed, config, progress=not args.no_progress,
                            completed=completed, on_episode=save)
    result["source"] = args.model or args.drqn
    atomic_write_json(out, result)
    if partial.exists():
        partial.unlink()
    print(f"{result['method']}: mean return {result['mean_return']:.2f} +- {result['stderr_return']:.2f}, "
          f"mean regret {result['mean_regret']:.2f}, {result['seconds_per_step'] * 1e3:.2f} ms per step "
          f"over {result['episodes']} episodes -> {out}")
    return 0


def register(subparsers) -> None:
    """Add ``delip plan``."""
    from .filtering import FilterConfig
    from .learned_simulator import LearnedSimulatorConfig
    from .planning import POMCPConfig

    p = subparsers.add_parser("plan", help="evaluate an agent (oracle, DELIP model, DRQN, random) on the true task")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--oracle", action="store_true", help="POMCP with the true simulator")
    which.add_argument("--model", metavar="CKPT", help="DELIP: POMCP with a fitted model checkpoint")
    which.add_argument("--drqn", metavar="CKPT", help="a trained DRQN checkpoint")
    which.add_argument("--random", action="store_true", help="the uniform random policy")
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes (default: 100)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--out", required=True, help="result JSON file")
    p.add_argument("--force", action="store_true", help="replace an existing result file")
    p.add_argument("--resume", action="store_true", help="continue from OUT.partial.json")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default: 1)")
    add_dataclass_arguments(p, POMCPConfig, prefix="pomcp", title="POMCP")
    add_dataclass_arguments(p, FilterConfig, prefix="filter", title="particle filter")
    add_dataclass_arguments(p, LearnedSimulatorConfig, prefix="learned", title="learned simulator (--model)")
    add_dataclass_arguments(p, DoorsConfig, prefix="env", title="environment (shared/spec/doors.md)")
    p.set_defaults(func=_plan)
