"""The classic Tiger POMDP (Kaelbling, Littman and Cassandra 1998), written against the simulator protocol only.

A tiger sits behind the left or the right door, with equal probability. Listening costs 1 and hears
the tiger's side correctly with probability 0.85. Opening a door earns +10 (treasure) or -100 (the
tiger); the problem then resets, the tiger behind either door with equal probability, and the
observation after an opening says nothing (each side heard with probability 0.5).

:class:`Tiger` has no ``compiled()``: POMCP plans it through its generic path, calling the batched
``step`` once per depth level of a wave of simulations. :func:`run_episodes` plays any agent of
:mod:`delip_pyro.planning.agents` on it and scores the discounted return.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

LISTEN, OPEN_LEFT, OPEN_RIGHT = 0, 1, 2  # actions
TIGER_LEFT, TIGER_RIGHT = 0, 1  # states
HEAR_LEFT, HEAR_RIGHT = 0, 1  # observations


@dataclass(frozen=True)
class Tiger:
    """The Tiger problem as a :class:`~delip_pyro.planning.simulator.Simulator`; states are ints ``[n]``."""

    listen_accuracy: float = 0.85
    listen_reward: float = -1.0
    treasure_reward: float = 10.0
    tiger_reward: float = -100.0
    n_actions: ClassVar[int] = 3

    # --- the definition as tables (what the test checks against the classic problem) ----------
    def transition_probs(self) -> np.ndarray:
        """``T[a, s, s'] = P(s' | s, a)``, ``[3, 2, 2]``: listening keeps the tiger, opening resets it."""
        return np.stack([np.eye(2), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])

    def observation_probs(self) -> np.ndarray:
        """``O[a, s', o] = P(o | s', a)``, ``[3, 2, 2]``."""
        p = self.listen_accuracy
        return np.stack([np.array([[p, 1 - p], [1 - p, p]]), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])

    def rewards(self) -> np.ndarray:
        """``R[s, a]``, ``[2, 3]``."""
        s = np.arange(2)[:, None]
        return self.reward(s, np.arange(3)[None, :])

    def reward(self, states, actions) -> np.ndarray:
        """Reward of ``actions`` in ``states`` (broadcast), float64."""
        s, a = np.asarray(states), np.asarray(actions)
        opened_tiger = a == s + 1  # OPEN_LEFT is 1, TIGER_LEFT 0
        return np.where(a == LISTEN, self.listen_reward, np.where(opened_tiger, self.tiger_reward,
                                                                   self.treasure_reward)).astype(np.float64)

    # --- the simulator protocol -------------------------------------------------------------
    def sample_initial(self, n, rng):
        return rng.integers(2, size=n)

    def transition(self, states, actions, rng):
        s = np.asarray(states)
        return np.where(np.asarray(actions) == LISTEN, s, rng.integers(2, size=len(s)))

    def step(self, states, actions, rng, observe=True):
        s, a = np.asarray(states), np.asarray(actions)
        r = self.reward(s, a)
        s2 = self.transition(s, a, rng)
        if not observe:
            return s2, None, r
        right = rng.random(len(s)) < np.where(a == LISTEN, self.listen_accuracy, 0.5)
        return s2, np.where(right, s2, 1 - s2), r

    def log_likelihood(self, states, actions, next_states, observation, reward):
        s, a, s2 = np.asarray(states), np.asarray(actions), np.asarray(next_states)
        p = self.observation_probs()[a, s2, int(observation)]
        with np.errstate(divide="ignore"):
            return np.log(p) + np.where(self.reward(s, a) == float(reward), 0.0, -np.inf)

    def initial_log_likelihood(self, states, observation):
        return np.zeros(len(states))  # nothing is heard before the first action

    def observation_key(self, observations, rewards):
        # the side heard; the reward adds nothing: it is a function of (s, a), and an opening resets s
        return np.asarray(observations, dtype=np.int64).reshape(len(rewards))

    def describe(self) -> dict:
        return {"kind": "tiger", "listen_accuracy": self.listen_accuracy, "listen_reward": self.listen_reward,
                "treasure_reward": self.treasure_reward, "tiger_reward": self.tiger_reward}


def run_episodes(agent, episodes: int, seed: int = 0, steps: int = 30, discount: float = 0.95,
                 tiger: Tiger | None = None) -> dict:
    """Play ``agent`` (``reset``, then ``act``/``observe`` per step) for ``episodes`` of ``steps`` steps.

    Episode ``i`` draws the tiger and every observation from ``SeedSequence([seed, i])``'s first child
    and hands the agent a generator from its second, so two agents meet the same episodes. Returns the
    mean discounted return (``discount ** t`` on step ``t``), its standard error, the undiscounted
    mean, the agent's seconds per step (``act`` plus ``observe``) and the per-episode returns.
    """
    tiger = tiger if tiger is not None else Tiger()
    disc, total, seconds = [], [], 0.0
    for ep in range(episodes):
        env_ss, agent_ss = np.random.SeedSequence([seed, ep]).spawn(2)
        env_rng, agent_rng = np.random.default_rng(env_ss), np.random.default_rng(agent_ss)
        state = tiger.sample_initial(1, env_rng)
        t0 = time.perf_counter()
        agent.reset(None, agent_rng)
        seconds += time.perf_counter() - t0
        d = u = 0.0
        for t in range(steps):
            t0 = time.perf_counter()
            action = int(agent.act())
            seconds += time.perf_counter() - t0
            state, obs, r = tiger.step(state, np.array([action]), env_rng)
            d += discount**t * float(r[0])
            u += float(r[0])
            t0 = time.perf_counter()
            agent.observe(action, int(obs[0]), float(r[0]))
            seconds += time.perf_counter() - t0
        disc.append(d)
        total.append(u)
    se = float(np.std(disc, ddof=1) / math.sqrt(episodes)) if episodes > 1 else 0.0
    return {"mean_discounted_return": float(np.mean(disc)), "stderr_discounted_return": se,
            "mean_return": float(np.mean(total)), "seconds_per_step": seconds / (episodes * steps),
            "discounted_returns": disc, "episodes": episodes, "steps": steps, "discount": discount}
