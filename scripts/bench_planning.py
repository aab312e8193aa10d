"""Time this POMCP against pomdp_py's POMCP on the true robot-doors simulator, same settings.

Both planners get the same episodes (the evaluation loop's seeds), simulations, depth, UCB
constant, discount and particle count; pomdp_py is given the reward as part of its observation
(state carries the last reward), since its belief update conditions only on observations. Also
timed: DELIP's planner on a learned simulator, tabulated (compiled) and calling the networks.
Prints seconds per planning step and mean returns; the last line is ``speedup_vs_pomdp_py: X``.
Measured figures: docs/findings.md#planning-speed.

    flock /tmp/delip-bench.lock .venv/bin/python scripts/bench_planning.py --episodes 10
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import random
import sys
import time

import numpy as np

from delip_pyro.envs import DoorsConfig, DoorsPOMDP, RobotDoorsEnv
from delip_pyro.evaluation import episode_seeds, evaluate_agent
from delip_pyro.io import atomic_write_json, run_metadata
from delip_pyro.planning import POMCP, POMCPConfig
from delip_pyro.planning.agents import DELIPAgent, OracleAgent
from delip_pyro.planning.filtering import FilterConfig
from delip_pyro.planning.learned_simulator import LearnedSimulator
from delip_pyro.testing import DoorsReferenceModel


# --- the doors task written for pomdp_py ------------------------------------------------------
def pomdp_py_doors(config: DoorsConfig):
    """pomdp_py models of the doors task; observations are (signal bits, reward class) keys."""
    import pomdp_py

    c = config
    doors = c.doors

    class State(pomdp_py.State):
        def __init__(self, x, r=0.0):
            self.x, self.r = x, r

        def __hash__(self):
            return hash((self.x, self.r))

        def __eq__(self, other):
            return isinstance(other, State) and self.x == other.x and self.r == other.r

    class Action(pomdp_py.Action):
        def __init__(self, a):
            self.a = a

        def __hash__(self):
            return self.a

        def __eq__(self, other):
            return isinstance(other, Action) and self.a == other.a

    class Observation(pomdp_py.Observation):
        def __init__(self, key):
            self.key = key

        def __hash__(self):
            return self.key

        def __eq__(self, other):
            return isinstance(other, Observation) and self.key == other.key

    def reward(x, a):
        if a == 2:
            return c.goal_reward if abs(x - c.goal_position) < c.door_halfwidth else 0.0
        if (a == 0 and x - c.step_size < c.x_min) or (a == 1 and x + c.step_size > c.x_max):
            return c.wall_penalty
        return 0.0

    def reward_class(r):
        return 0 if r < -0.5 else (2 if r > 0.5 else 1)

    class Transition(pomdp_py.TransitionModel):
        def sample(self, state, action):
            x, a = state.x, action.a
            r = reward(x, a)
            if a != 2:
                x = x + (-1.0 if a == 0 else 1.0) * c.step_size + random.gauss(0.0, c.motion_noise)
                x = min(max(x, c.x_min), c.x_max)
            return State(x, r)

    class Observe(pomdp_py.ObservationModel):
        def sample(self, next_state, action):
            x = next_state.x
            means = (x <= c.x_min + c.wall_signal_width, x >= c.x_max - c.wall_signal_width,
                     any(abs(x - d) < c.door_halfwidth for d in doors))
            bits = sum(1 << j for j, m in enumerate(means) if m + random.gauss(0.0, c.obs_noise) > 0.5)
            return Observation(bits * 3 + reward_class(next_state.r))

    class Reward(pomdp_py.RewardModel):
        def sample(self, state, action, next_state):
            return next_state.r

    class Policy(pomdp_py.RolloutPolicy):
        ACTIONS = [Action(0), Action(1), Action(2)]

        def sample(self, state):
            return random.choice(self.ACTIONS)

        def rollout(self, state, history=None):
            return random.choice(self.ACTIONS)

        def get_all_actions(self, state=None, history=None):
            return self.ACTIONS

    def key(obs, r):
        bits = sum(1 << j for j in range(3) if obs[j] > 0.5)
        return Observation(bits * 3 + reward_class(r))

    return pomdp_py, State, Policy, Transition, Observe, Reward, key


def run_pomdp_py(episodes, seed, config, pomcp: POMCPConfig, n_particles: int) -> dict:
    """pomdp_py's POMCP through the same episodes as :func:`evaluate_agent`."""
    pomdp_py, State, Policy, Transition, Observe, Reward, key = pomdp_py_doors(config)
    truth = DoorsPOMDP(config)
    returns, regrets, seconds, steps, reseeds = [], [], 0.0, 0, 0
    for ep in range(episodes):
        env_seed, agent_rng = episode_seeds(seed, ep)
        random.seed(int(agent_rng.integers(2**31)))
        env = RobotDoorsEnv(config)
        obs, info = env.reset(seed=env_seed)

        def prior_particles(o):
            xs = truth.sample_initial(4 * n_particles, agent_rng)
            w = np.exp(truth.obs_log_likelihood(np.asarray(o, dtype=float), xs) + 0.0)
            idx = agent_rng.choice(len(xs), size=n_particles, p=w / w.sum())
            return pomdp_py.Particles([State(float(x)) for x in xs[idx]])

        t0 = time.perf_counter()
        agent = pomdp_py.Agent(prior_particles(obs), Policy(), Transition(), Observe(), Reward())
        planner = pomdp_py.POMCP(max_depth=pomcp.max_depth, discount_factor=pomcp.discount,
                                 num_sims=pomcp.simulations, exploration_const=pomcp.c,
                                 rollout_policy=agent.policy_model, show_progress=False)
        seconds += time.perf_counter() - t0
        total = 0.0
        for _ in range(config.horizon):
            t0 = time.perf_counter()
            action = planner.plan(agent)
            seconds += time.perf_counter() - t0
            obs, r, *_ = env.step(action.a)
            total += r
            t0 = time.perf_counter()
            o = key(obs, r)
            agent.update_history(action, o)
            try:
                with contextlib.redirect_stdout(io.StringIO()):  # it prints every particle reinvigoration
                    planner.update(agent, action, o)
            except Exception:  # particle deprivation: no simulated history matched the real one
                reseeds += 1
                agent.set_belief(prior_particles(obs))
                if hasattr(agent, "tree"):
                    agent.tree = None
            seconds += time.perf_counter() - t0
            steps += 1
        best = float(truth.full_information_return(np.array([info["position"]]))[0])
        returns.append(total)
        regrets.append(best - total)
        print(f"  pomdp_py episode {ep}: return {total:.0f}, regret {best - total:.0f}", file=sys.stderr)
    return {"mean_return": float(np.mean(returns)), "mean_regret": float(np.mean(regrets)),
            "stderr_return": float(np.std(returns, ddof=1) / math.sqrt(len(returns))) if len(returns) > 1 else 0.0,
            "seconds_per_step": seconds / steps, "returns": returns, "belief_reseeds": reseeds}


def time_network_search(model, pomcp: POMCPConfig, sims: int, repeats: int, seed: int) -> float:
    """Seconds per planning step of the generic (Python) search calling the networks, at ``sims``."""
    sim = LearnedSimulator(model, seed=seed)
    planner = POMCP(sim, POMCPConfig(simulations=sims, max_depth=pomcp.max_depth, c=pomcp.c,
                                     discount=pomcp.discount, backend="python"))
    rng = np.random.default_rng(seed)
    particles = sim.sample_initial(1000, rng)
    times = []
    for _ in range(repeats):
        planner.reset()
        times.append(planner.search(particles, None, rng).seconds)
    return float(np.median(times))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=10, help="episodes per planner (default: 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--simulations", type=int, default=2000)
    p.add_argument("--max-depth", type=int, default=30)
    p.add_argument("--c", type=float, default=POMCPConfig.c)
    p.add_argument("--discount", type=float, default=POMCPConfig.discount)
    p.add_argument("--particles", type=int, default=1000)
    p.add_argument("--model", metavar="CKPT", help="fitted model for the learned-simulator timing "
                   "(default: DoorsReferenceModel, a hand-written torch model of the true task)")
    p.add_argument("--network-sims", type=int, default=50, help="simulations for the network-calling timing")
    p.add_argument("--skip-pomdp-py", action="store_true")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default: 1)")
    p.add_argument("--out", help="also write the figures to this JSON file")
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    config = DoorsConfig()
    pomcp = POMCPConfig(simulations=args.simulations, max_depth=args.max_depth, c=args.c, discount=args.discount)
    filt = FilterConfig(n_particles=args.particles)
    print(f"settings: {args.episodes} episodes (seed {args.seed}), {args.simulations} simulations, depth "
          f"{args.max_depth}, c {args.c}, discount {args.discount}, {args.particles} particles")

    oracle = OracleAgent(config, pomcp, filt)
    oracle.planner.search(np.zeros(1), None, np.random.default_rng(0))  # compile outside the timing
    ours = evaluate_agent(oracle, args.episodes, args.seed, config, progress=False)
    print(f"delip_pyro POMCP, true simulator: {ours['seconds_per_step'] * 1e3:.2f} ms per step, "
          f"mean return {ours['mean_return']:.2f} +- {ours['stderr_return']:.2f}, regret {ours['mean_regret']:.2f}")

    if args.model:
        from delip_pyro.inference.loading import load_model

        model, model_name = load_model(args.model), args.model
    else:
        model, model_name = DoorsReferenceModel(config), "DoorsReferenceModel"
    delip = DELIPAgent(model, pomcp, filt, seed=args.seed)
    delip.planner.search(delip.simulator.sample_initial(10, np.random.default_rng(0)), None, np.random.default_rng(0))
    learned = evaluate_agent(delip, args.episodes, args.seed, config, progress=False)
    print(f"delip_pyro POMCP, learned simulator ({model_name}, tabulated): "
          f"{learned['seconds_per_step'] * 1e3:.2f} ms per step, mean return {learned['mean_return']:.2f}")
    net = time_network_search(model, pomcp, args.network_sims, 3, args.seed)
    net_full = net * args.simulations / args.network_sims
    print(f"delip_pyro POMCP, learned simulator calling the networks (Python search): {net * 1e3:.1f} ms per "
          f"step at {args.network_sims} simulations, about {net_full:.2f} s at {args.simulations}")

    figures = {"ours": ours["seconds_per_step"], "ours_return": ours["mean_return"],
               "learned_tabulated": learned["seconds_per_step"], "learned_return": learned["mean_return"],
               "learned_networks_extrapolated": net_full}
    if not args.skip_pomdp_py:
        peer = run_pomdp_py(args.episodes, args.seed, config, pomcp, args.particles)
        print(f"pomdp_py POMCP, true simulator: {peer['seconds_per_step'] * 1e3:.1f} ms per step, mean return "
              f"{peer['mean_return']:.2f} +- {peer['stderr_return']:.2f}, regret {peer['mean_regret']:.2f} "
              f"({peer['belief_reseeds']} belief re-seeds)")
        figures.update(pomdp_py=peer["seconds_per_step"], pomdp_py_return=peer["mean_return"])
        figures["speedup_learned_vs_pomdp_py"] = peer["seconds_per_step"] / learned["seconds_per_step"]
        figures["speedup_vs_pomdp_py"] = peer["seconds_per_step"] / ours["seconds_per_step"]
        print(f"speedup_learned_vs_pomdp_py: {figures['speedup_learned_vs_pomdp_py']:.1f}")
    if args.out:
        atomic_write_json(args.out, run_metadata(args.seed, vars(args), figures=figures))
    if not args.skip_pomdp_py:
        print(f"speedup_vs_pomdp_py: {figures['speedup_vs_pomdp_py']:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
