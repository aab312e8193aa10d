"""Agents for the evaluation loop: the protocol, a random agent, and POMCP agents (Oracle, DELIP).

A POMCP agent keeps its own particle belief (conditioned on observations and rewards) and a
search tree that it carries from step to step; it never sees the true state.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Protocol, runtime_checkable

import numpy as np

from ..envs import N_ACTIONS, DoorsConfig
from .filtering import FilterConfig, ParticleFilter
from .pomcp import POMCP, POMCPConfig, SearchResult
from .simulator import OracleSimulator


@runtime_checkable
class Agent(Protocol):
    """What the evaluation loop drives: one episode is ``reset``, then ``act``/``observe`` per step."""

    name: str

    def reset(self, observation: np.ndarray, rng: np.random.Generator) -> None:
        """Start an episode, given its first observation ``[3]`` (emitted before any action)."""

    def act(self) -> int:
        """The action to take now."""

    def observe(self, action: int, observation: np.ndarray, reward: float) -> None:
        """What the taken ``action`` led to: the next observation ``[3]`` and the reward it earned."""


class RandomAgent:
    """The uniform random policy (the policy that collected the training data)."""

    name = "random"
    simulations_per_step = 0

    def __init__(self, n_actions: int = N_ACTIONS):
        self.n_actions = n_actions
        self._rng = np.random.default_rng(0)

    def reset(self, observation, rng):
        self._rng = rng

    def act(self) -> int:
        return int(self._rng.integers(self.n_actions))

    def observe(self, action, observation, reward):
        pass

    def describe(self) -> dict:
        return {"agent": self.name, "n_actions": self.n_actions}


class POMCPAgent:
    """POMCP on ``simulator`` with a particle filter on the same simulator."""

    def __init__(self, simulator, pomcp: POMCPConfig | None = None, filter: FilterConfig | None = None,
                 name: str = "pomcp"):
        self.name = name
        self.simulator = simulator
        self.planner = POMCP(simulator, pomcp)
        self.belief = ParticleFilter(simulator, filter)
        self.last_search: SearchResult | None = None
        self._rng = np.random.default_rng(0)

    @property
    def simulations_per_step(self) -> int:
        return self.planner.config.simulations

    def reset(self, observation, rng):
        self._rng = rng
        self.planner.reset()
        self.belief.reset(observation, rng)
        self.last_search = None

    def act(self) -> int:
        self.last_search = self.planner.search(self.belief.particles, self.belief.weights, self._rng)
        return self.last_search.action

    def observe(self, action, observation, reward):
        self.belief.update(action, observation, reward, self._rng)
        key = self.simulator.observation_key(np.asarray(observation)[None], np.array([float(reward)]))[0]
        self.planner.advance(int(action), key.item() if isinstance(key, np.generic) else key)

    def describe(self) -> dict:
        sim = getattr(self.simulator, "describe", None)
        return {"agent": self.name, "pomcp": asdict(self.planner.config), "filter": asdict(self.belief.config),
                "backend": self.planner.backend, "simulator": sim() if callable(sim) else type(self.simulator).__name__}


class OracleAgent(POMCPAgent):
    """The paper's Oracle: POMCP with the true simulator, but only its own belief about the state."""

    def __init__(self, env_config: DoorsConfig | None = None, pomcp: POMCPConfig | None = None,
                 filter: FilterConfig | None = None):
        super().__init__(OracleSimulator(env_config or DoorsConfig()), pomcp, filter, name="oracle")


class DELIPAgent(POMCPAgent):
    """DELIP: POMCP and the particle filter on a fitted model (see :mod:`.learned_simulator`)."""

    def __init__(self, model, pomcp: POMCPConfig | None = None, filter: FilterConfig | None = None,
                 learned=None, seed: int = 0):
        from .learned_simulator import LearnedSimulator

        super().__init__(LearnedSimulator(model, learned, seed=seed), pomcp, filter, name="delip")
