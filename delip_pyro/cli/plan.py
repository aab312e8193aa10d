"""``delip plan``: evaluate an agent (the Oracle, a DELIP model, a DRQN, random) on the true task.

An interrupted run keeps its finished episodes in ``OUT.partial.json``; ``--resume`` continues it
to the same numbers.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from ..config import add_dataclass_arguments, dataclass_from_arguments
from ..envs import DoorsConfig
from ..evaluation import evaluate_agent
from ..io import atomic_write_json
from ..planning.filtering import FilterConfig
from ..planning.learned_simulator import LearnedSimulatorConfig
from ..planning.pomcp import POMCPConfig
from . import CommandError, check_output


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``delip plan``: the agent, episodes, seed, output, and the planner's, filter's,
    learned simulator's and task's settings."""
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
    add_dataclass_arguments(p, DoorsConfig, prefix="env", title="environment (docs/task.md)")


def run(args: argparse.Namespace) -> int:
    """Evaluate the agent episode by episode (saving progress), then write the result file."""
    out = check_output(args.out, args.force)
    partial = check_output(out.with_name(out.name + ".partial.json"), force=True)
    if args.episodes < 1:
        raise CommandError(f"--episodes must be >= 1, got {args.episodes}")
    if args.threads < 1:
        raise CommandError(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    config = dataclass_from_arguments(DoorsConfig, args, prefix="env")
    agent = make_agent(args, config)
    fingerprint = _fingerprint(args, agent, config)
    completed = _completed_episodes(partial, fingerprint, args.resume)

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


def make_agent(args: argparse.Namespace, config: DoorsConfig):
    """The agent the options ask for, with its planner's and filter's settings."""
    from ..planning.agents import DELIPAgent, OracleAgent, RandomAgent

    pomcp = dataclass_from_arguments(POMCPConfig, args, prefix="pomcp")
    filt = dataclass_from_arguments(FilterConfig, args, prefix="filter")
    if args.random:
        return RandomAgent()
    if args.oracle:
        return OracleAgent(config, pomcp, filt)
    if args.model:
        from ..inference.loading import load_model

        learned = dataclass_from_arguments(LearnedSimulatorConfig, args, prefix="learned")
        return DELIPAgent(load_model(args.model), pomcp, filt, learned, seed=args.seed)
    from ..baselines.drqn.agent import DRQNAgent

    return DRQNAgent.from_checkpoint(args.drqn)


def _fingerprint(args: argparse.Namespace, agent, config: DoorsConfig) -> dict:
    """What a partial run must share with this one to be resumed: method, seed, task, agent, source."""
    describe = getattr(agent, "describe", None)
    fingerprint = {"method": agent.name, "seed": args.seed, "env": config.to_dict(),
                   "agent": describe() if callable(describe) else {}, "source": args.model or args.drqn}
    return json.loads(json.dumps(fingerprint, default=str))


def _completed_episodes(partial: Path, fingerprint: dict, resume: bool) -> list[dict]:
    """The records of a partial run to continue (none if there is no partial file)."""
    if not partial.exists():
        return []
    state = json.loads(partial.read_text())
    if not resume:
        raise CommandError(f"{partial}: a partial run exists; pass --resume to continue it or delete it")
    if state.get("fingerprint") != fingerprint:
        raise CommandError(f"{partial}: was written with other settings (method, seed, env or agent); "
                           "it cannot be resumed with these")
    print(f"resuming: {len(state['records'])} episodes already done")
    return state["records"]
