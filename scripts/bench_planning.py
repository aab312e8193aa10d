"""Time this POMCP against pomdp_py's POMCP, same settings: on the true robot-doors task, or on Tiger.

``--problem doors`` (the default): both planners get the same episodes (the evaluation loop's
seeds), simulations, depth, UCB constant, discount and particle count; pomdp_py is given the reward
as part of its observation (state carries the last reward), since its belief update conditions
only on observations. Also timed: the true simulator forced through the generic path (waves of
``--batch-size`` simulations), against the compiled path on the same episodes, and DELIP's planner
on a learned simulator, tabulated (compiled) and calling the networks. The last line is
``speedup_vs_pomdp_py: X``.

``--problem tiger``: the shipped Tiger (``delip_pyro.planning.examples.tiger``, generic path only)
against pomdp_py's own Tiger models, the same episodes of 30 steps; the last line is
``speedup_vs_pomdp_py_tiger: X``. Measured figures: docs/findings.md#planning-speed.

    flock /tmp/delip-bench.lock .venv/bin/python scripts/bench_planning.py --episodes 10
    flock /tmp/delip-bench.lock .venv/bin/python scripts/bench_planning.py --problem tiger
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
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
from delip_pyro.planning.agents import DELIPAgent, OracleAgent, POMCPAgent
from delip_pyro.planning.examples.tiger import LISTEN, OPEN_LEFT, OPEN_RIGHT, Tiger, run_episodes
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


# --- Tiger: pomdp_py's own models against the shipped example ----------------------------------
class PomdpPyTigerAgent:
    """pomdp_py's POMCP on pomdp_py's Tiger (``pomdp_py.problems.tiger``), as an agent of the run loop.

    pomdp_py counts depths 0 to ``max_depth`` inclusive, one simulated step more than this planner's
    ``max_depth``; it is given ``max_depth - 1``, so both simulate ``max_depth`` steps.
    """

    name = "pomdp_py"

    def __init__(self, pomcp: POMCPConfig, n_particles: int):
        import pomdp_py
        from pomdp_py.problems.tiger import tiger_problem as tp

        self.pomdp_py, self.tp, self.pomcp, self.n_particles = pomdp_py, tp, pomcp, n_particles
        self.actions = {LISTEN: tp.TigerAction("listen"), OPEN_LEFT: tp.TigerAction("open-left"),
                        OPEN_RIGHT: tp.TigerAction("open-right")}
        self.ids = {a.name: i for i, a in self.actions.items()}
        self.reseeds = 0

    def _belief(self):
        sides = ("tiger-left", "tiger-right")
        return self.pomdp_py.Particles([self.tp.TigerState(random.choice(sides)) for _ in range(self.n_particles)])

    def reset(self, observation, rng):
        random.seed(int(rng.integers(2**31)))
        tp, c = self.tp, self.pomcp
        self.agent = self.pomdp_py.Agent(self._belief(), tp.PolicyModel(), tp.TransitionModel(),
                                         tp.ObservationModel(0.15), tp.RewardModel())
        self.planner = self.pomdp_py.POMCP(max_depth=max(c.max_depth - 1, 0), discount_factor=c.discount,
                                           num_sims=c.simulations, exploration_const=c.c,
                                           rollout_policy=self.agent.policy_model, show_progress=False)

    def act(self) -> int:
        self._action = self.planner.plan(self.agent)
        return self.ids[self._action.name]

    def observe(self, action, observation, reward):
        obs = self.tp.TigerObservation("tiger-left" if observation == 0 else "tiger-right")
        self.agent.update_history(self._action, obs)
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                self.planner.update(self.agent, self._action, obs)
        except Exception:  # particle deprivation: no simulated history matched the real one
            self.reseeds += 1
            self.agent.set_belief(self._belief())
            self.agent.tree = None


def bench_tiger(args) -> int:
    """Tiger: this planner's generic path and pomdp_py's POMCP over the same episodes."""
    pomcp = POMCPConfig(simulations=args.simulations, max_depth=args.max_depth, c=args.c, discount=args.discount,
                        batch_size=args.batch_size)
    print(f"settings: Tiger, {args.episodes} episodes of {args.steps} steps (seed {args.seed}), {args.simulations} "
          f"simulations, depth {args.max_depth}, c {args.c}, discount {args.discount}, {args.particles} particles, "
          f"{pomcp.wave_size} simulations per wave")
    ours_agent = POMCPAgent(Tiger(), pomcp, FilterConfig(n_particles=args.particles), name="tiger-pomcp")
    ours_agent.planner.search(np.array([0, 1]), None, np.random.default_rng(0))  # compile outside the timing
    ours = run_episodes(ours_agent, args.episodes, args.seed, args.steps, args.discount)
    print(f"delip_pyro POMCP, generic path ({ours_agent.planner.backend}): {ours['seconds_per_step'] * 1e3:.2f} ms "
          f"per step, discounted return {ours['mean_discounted_return']:.2f} +- {ours['stderr_discounted_return']:.2f}")
    figures = {"ours": ours["seconds_per_step"], "ours_discounted_return": ours["mean_discounted_return"],
               "ours_stderr": ours["stderr_discounted_return"]}
    if not args.skip_pomdp_py:
        peer_agent = PomdpPyTigerAgent(pomcp, args.particles)
        peer = run_episodes(peer_agent, args.episodes, args.seed, args.steps, args.discount)
        print(f"pomdp_py POMCP, its Tiger: {peer['seconds_per_step'] * 1e3:.2f} ms per step, discounted return "
              f"{peer['mean_discounted_return']:.2f} +- {peer['stderr_discounted_return']:.2f} "
              f"({peer_agent.reseeds} belief re-seeds)")
        figures.update(pomdp_py=peer["seconds_per_step"], pomdp_py_discounted_return=peer["mean_discounted_return"],
                       pomdp_py_stderr=peer["stderr_discounted_return"],
                       speedup_vs_pomdp_py_tiger=peer["seconds_per_step"] / ours["seconds_per_step"])
    if args.out:
        atomic_write_json(args.out, run_metadata(args.seed, vars(args), figures=figures))
    if not args.skip_pomdp_py:
        print(f"speedup_vs_pomdp_py_tiger: {figures['speedup_vs_pomdp_py_tiger']:.1f}")
    return 0


def time_network_search(model, pomcp: POMCPConfig, sims: int, batch_size: int | None, repeats: int,
                        seed: int) -> tuple[float, int]:
    """Seconds per search of the generic path calling the networks at ``sims`` simulations, and its wave size."""
    sim = LearnedSimulator(model, seed=seed)
    cfg = dataclasses.replace(pomcp, simulations=sims, backend="python", batch_size=batch_size)
    planner = POMCP(sim, cfg)
    rng = np.random.default_rng(seed)
    particles = sim.sample_initial(1000, rng)
    times = []
    for _ in range(repeats):
        planner.reset()
        times.append(planner.search(particles, None, rng).seconds)
    return float(np.median(times)), cfg.wave_size


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--problem", choices=("doors", "tiger"), default="doors")
    p.add_argument("--episodes", type=int, help="episodes per planner (default: 10 doors, 100 Tiger)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--simulations", type=int, default=2000)
    p.add_argument("--max-depth", type=int, help="(default: 30 doors, 3 Tiger)")
    p.add_argument("--c", type=float, help=f"(default: {POMCPConfig.c} doors, 110 Tiger)")
    p.add_argument("--discount", type=float, default=POMCPConfig.discount)
    p.add_argument("--particles", type=int, help="(default: 1000 doors, 500 Tiger)")
    p.add_argument("--batch-size", type=int, help="simulations per wave of the generic path "
                   "(default: POMCPConfig's, 1/16 of the simulations)")
    p.add_argument("--steps", type=int, default=30, help="Tiger: steps per episode (default: 30)")
    p.add_argument("--generic-episodes", type=int, help="doors: episodes of the true simulator through the "
                   "generic path, and of the compiled path to compare (default: --episodes; 0: skip)")
    p.add_argument("--model", metavar="CKPT", help="fitted model for the learned-simulator timing "
                   "(default: DoorsReferenceModel, a hand-written torch model of the true task)")
    p.add_argument("--network-sims", type=int, help="simulations for the network-calling timing, scaled up to "
                   "--simulations (default: --simulations)")
    p.add_argument("--skip-pomdp-py", action="store_true")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default: 1)")
    p.add_argument("--out", help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    tiger = args.problem == "tiger"
    for name, doors, tig in (("episodes", 10, 100), ("max_depth", 30, 3), ("c", POMCPConfig.c, 110.0),
                             ("particles", 1000, 500)):
        if getattr(args, name) is None:
            setattr(args, name, tig if tiger else doors)
    if tiger:
        return bench_tiger(args)

    import torch

    torch.set_num_threads(args.threads)
    config = DoorsConfig()
    pomcp = POMCPConfig(simulations=args.simulations, max_depth=args.max_depth, c=args.c, discount=args.discount)
    filt = FilterConfig(n_particles=args.particles)
    print(f"settings: {args.episodes} episodes (seed {args.seed}), {args.simulations} simulations, depth "
          f"{args.max_depth}, c {args.c}, discount {args.discount}, {args.particles} particles")

    oracle = OracleAgent(config, pomcp, filt)
    oracle.planner.search(np.zeros(1), None, np.random.default_rng(0))  # compile outside the timing
    cpu0 = time.process_time()  # CPU seconds: the shared load disturbs them far less than wall time
    ours = evaluate_agent(oracle, args.episodes, args.seed, config, progress=False)
    ours_cpu = (time.process_time() - cpu0) / (args.episodes * config.horizon)
    print(f"delip_pyro POMCP, true simulator: {ours['seconds_per_step'] * 1e3:.2f} ms per step, "
          f"mean return {ours['mean_return']:.2f} +- {ours['stderr_return']:.2f}, regret {ours['mean_regret']:.2f}")
    figures = {"ours": ours["seconds_per_step"], "ours_return": ours["mean_return"]}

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
    net_sims = args.network_sims or args.simulations
    net, net_wave = time_network_search(model, pomcp, net_sims, args.batch_size, 3, args.seed)
    net_full = net * args.simulations / net_sims
    print(f"delip_pyro POMCP, learned simulator calling the networks (generic path, "
          f"{net_wave} simulations per wave): {net * 1e3:.1f} ms per search at "
          f"{net_sims} simulations"
          + (f", about {net_full:.2f} s at {args.simulations}" if net_sims != args.simulations else ""))

    figures.update(learned_tabulated=learned["seconds_per_step"], learned_return=learned["mean_return"],
                   learned_networks=net_full)
    if not args.skip_pomdp_py:
        cpu0 = time.process_time()
        peer = run_pomdp_py(args.episodes, args.seed, config, pomcp, args.particles)
        peer_cpu = (time.process_time() - cpu0) / (args.episodes * config.horizon)
        print(f"pomdp_py POMCP, true simulator: {peer['seconds_per_step'] * 1e3:.1f} ms per step, mean return "
              f"{peer['mean_return']:.2f} +- {peer['stderr_return']:.2f}, regret {peer['mean_regret']:.2f} "
              f"({peer['belief_reseeds']} belief re-seeds)")
        figures.update(pomdp_py=peer["seconds_per_step"], pomdp_py_return=peer["mean_return"])
        figures["speedup_learned_vs_pomdp_py"] = peer["seconds_per_step"] / learned["seconds_per_step"]
        figures["speedup_vs_pomdp_py"] = peer["seconds_per_step"] / ours["seconds_per_step"]
        figures.update(ours_cpu=ours_cpu, pomdp_py_cpu=peer_cpu, cpu_speedup_vs_pomdp_py=peer_cpu / ours_cpu)
        print(f"CPU seconds per step (environment included): {ours_cpu * 1e3:.2f} ms against pomdp_py's "
              f"{peer_cpu * 1e3:.1f} ms; cpu_speedup_vs_pomdp_py: {figures['cpu_speedup_vs_pomdp_py']:.1f}")
        print(f"speedup_learned_vs_pomdp_py: {figures['speedup_learned_vs_pomdp_py']:.1f}")
    # last: the compiled path and pomdp_py above are timed back to back, under the same load
    n_generic = args.episodes if args.generic_episodes is None else args.generic_episodes
    if n_generic > 0:
        generic_cfg = dataclasses.replace(pomcp, backend="python", batch_size=args.batch_size)
        wave = generic_cfg.wave_size
        generic = OracleAgent(config, generic_cfg, filt)
        generic.planner.search(np.zeros(1), None, np.random.default_rng(0))
        gen = evaluate_agent(generic, n_generic, args.seed, config, progress=False)
        comp = ours if n_generic == args.episodes else evaluate_agent(oracle, n_generic, args.seed, config,
                                                                      progress=False)
        ratio = gen["seconds_per_step"] / comp["seconds_per_step"]
        print(f"delip_pyro POMCP, true simulator through the generic path ({wave} simulations per "
              f"wave), {n_generic} episodes: {gen['seconds_per_step'] * 1e3:.2f} ms per step, mean return "
              f"{gen['mean_return']:.2f} +- {gen['stderr_return']:.2f}; compiled on the same episodes "
              f"{comp['seconds_per_step'] * 1e3:.2f} ms per step, mean return {comp['mean_return']:.2f} +- "
              f"{comp['stderr_return']:.2f}")
        print(f"generic_vs_compiled_time: {ratio:.1f}")
        figures.update(generic=gen["seconds_per_step"], generic_return=gen["mean_return"],
                       generic_stderr=gen["stderr_return"], generic_episodes=n_generic,
                       compiled_same_episodes=comp["seconds_per_step"], compiled_return=comp["mean_return"],
                       compiled_stderr=comp["stderr_return"], generic_vs_compiled_time=ratio)
    if args.out:
        atomic_write_json(args.out, run_metadata(args.seed, vars(args), figures=figures))
    if not args.skip_pomdp_py:
        print(f"speedup_vs_pomdp_py: {figures['speedup_vs_pomdp_py']:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
