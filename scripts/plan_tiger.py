"""Plan the classic Tiger POMDP with POMCP's generic path and print the discounted return.

Tiger (``delip_pyro.planning.examples.tiger``) offers only the simulator protocol, no ``compiled()``:
the search runs in waves of ``--batch-size`` simulations (default: 1/16 of them), one batched
``step`` call per depth level.

    .venv/bin/python scripts/plan_tiger.py --episodes 100
"""

from __future__ import annotations

import argparse

from delip_pyro.planning import POMCPConfig
from delip_pyro.planning.agents import POMCPAgent
from delip_pyro.planning.examples.tiger import Tiger, run_episodes
from delip_pyro.planning.filtering import FilterConfig


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=30, help="steps per episode (default: 30)")
    p.add_argument("--discount", type=float, default=0.95, help="of the return and inside the search")
    p.add_argument("--simulations", type=int, default=2000)
    p.add_argument("--max-depth", type=int, default=3)
    p.add_argument("--c", type=float, default=110.0, help="UCB1 constant (the reward range: 110)")
    p.add_argument("--particles", type=int, default=500)
    p.add_argument("--batch-size", type=int, help="simulations per wave (default: POMCPConfig's, 1/16 of them)")
    args = p.parse_args(argv)
    pomcp = POMCPConfig(simulations=args.simulations, max_depth=args.max_depth, c=args.c, discount=args.discount,
                        batch_size=args.batch_size)
    agent = POMCPAgent(Tiger(), pomcp, FilterConfig(n_particles=args.particles), name="tiger-pomcp")
    print(f"Tiger: {args.episodes} episodes of {args.steps} steps (seed {args.seed}), {args.simulations} "
          f"simulations, depth {args.max_depth}, c {args.c}, discount {args.discount}, {args.particles} particles, "
          f"{pomcp.wave_size} simulations per wave ({agent.planner.backend} path)")
    res = run_episodes(agent, args.episodes, args.seed, args.steps, args.discount)
    print(f"{res['seconds_per_step'] * 1e3:.2f} ms per step (search + belief update), undiscounted return "
          f"{res['mean_return']:.2f}")
    print(f"discounted return: {res['mean_discounted_return']:.2f} +- {res['stderr_discounted_return']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
