"""The evaluation loop: any agent on the true robot-doors environment, episode by episode.

Episode ``i`` of a run with seed ``S`` draws its environment and agent randomness from
``SeedSequence([S, i])``, so episodes are independent of each other: an interrupted run resumes
from its partial file and gives the same numbers as an uninterrupted one.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

from .envs import DoorsConfig, DoorsPOMDP, RobotDoorsEnv
from .io import run_metadata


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
