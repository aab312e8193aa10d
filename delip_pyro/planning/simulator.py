"""The simulator protocol that POMCP and the particle filter plan with, and the Oracle (true) simulator.

A simulator is batched: ``states`` is any array whose first axis indexes ``n`` states (``[n]``
positions for the doors task, ``[n, D]`` latents for a learned model, ``[n]`` ints for a discrete
problem). Nothing here knows about Pyro or torch. A simulator may also offer a numba-compiled
scalar step (:class:`CompiledSimulator`); POMCP then runs its whole search compiled. Otherwise it
runs the generic path, the same algorithm with simulations in waves, one batched ``step`` call
per depth level of a wave; its results match up to random numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Protocol, runtime_checkable

import numba as nb
import numpy as np

from ..envs import DoorsConfig, DoorsPOMDP

DEFAULT_SIGNAL_THRESHOLD = 0.5
DEFAULT_REWARD_THRESHOLDS = (-0.5, 0.5)


class SimulatorError(ValueError):
    """A simulator's output that planning cannot use; the message names the simulator and the method."""


@runtime_checkable
class Simulator(Protocol):
    """What POMCP and the particle filter need from a POMDP (true or learned), batched over states."""

    n_actions: int

    def sample_initial(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` states from the initial-state distribution, ``[n, ...]``."""

    def transition(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Sample next states for ``actions [n]`` (the filter's proposal), ``[n, ...]``."""

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator, observe: bool = True):
        """``(next_states [n, ...], observations [n, ...] or None, rewards [n])``, the rewards finite.

        ``observe=False`` lets a simulator skip the observations (rollouts do not look at them).
        The next states keep the shape of ``states``; POMCP's generic path checks all of this.
        """

    def log_likelihood(self, states, actions, next_states, observation, reward) -> np.ndarray:
        """``log p(o, r | s, a, s')`` of ONE real observation and reward for every state, ``[n]``."""

    def initial_log_likelihood(self, states: np.ndarray, observation) -> np.ndarray:
        """``log p(o_1 | s_1)`` of the first observation of an episode (emitted before any action), ``[n]``."""

    def observation_key(self, observations, rewards: np.ndarray) -> np.ndarray:
        """Discretise what the agent perceives after a step, observation AND reward, into tree keys ``[n]``.

        Integers are best (the tree stores them as they are); other hashable keys are numbered.
        """


class CompiledSimulator(NamedTuple):
    """A numba scalar step that lets POMCP run its whole search compiled.

    ``step(params, state [D], action, out [D], with_key, rng) -> (key int64, reward float64)`` writes
    the next state into ``out``; with ``with_key`` False (rollouts) it may skip the observation and
    return key ``-1``. States are float64 rows of length ``state_dim``; ``params`` is any tuple of
    arrays; ``rng`` is a ``np.random.Generator`` (numba draws from it in place, so seeds carry over).
    """

    step: Callable
    params: tuple
    state_dim: int
    n_actions: int


# --- observation keys -------------------------------------------------------------------------
def signal_reward_keys(observations, rewards, signal_threshold: float = DEFAULT_SIGNAL_THRESHOLD,
                       reward_thresholds=DEFAULT_REWARD_THRESHOLDS) -> np.ndarray:
    """Default tree key: each signal thresholded into a bit, times the reward's class.

    ``observations [n, k]``, ``rewards [n]`` -> int64 ``[n]``; the reward class is the number of
    ``reward_thresholds`` below the reward (3 classes for the default ``(-0.5, 0.5)``: -1, 0, +1).
    """
    obs = np.asarray(observations, dtype=np.float64)
    bits = (obs > signal_threshold).astype(np.int64) @ (1 << np.arange(obs.shape[-1], dtype=np.int64))
    thresholds = np.asarray(reward_thresholds, dtype=np.float64)
    cls = np.searchsorted(thresholds, np.asarray(rewards, dtype=np.float64), side="left")
    return bits * (len(thresholds) + 1) + cls.astype(np.int64)


@nb.njit(cache=True, inline="always")
def reward_class(r, thresholds):
    """Compiled twin of the reward class in :func:`signal_reward_keys`."""
    c = 0
    for t in thresholds:
        if r > t:
            c += 1
    return c


# --- the Oracle simulator -------------------------------------------------------------------------
# params[0] of the compiled doors step holds these, in this order, then the doors and reward thresholds.
_P_XMIN, _P_XMAX, _P_STEP, _P_MNOISE, _P_GOAL, _P_HW, _P_WALLW, _P_RGOAL, _P_RWALL, _P_ON1, _P_ON0, _P_NDOORS = range(12)


@nb.njit(cache=True)
def doors_step(params, state, action, out, with_key, rng):
    """One true doors step for one robot (the task of ``docs/task.md``), compiled."""
    p = params[0]  # one array: scalars, then the doors, then the reward thresholds (see compiled())
    x = state[0]
    r = 0.0
    if action == 2:
        if abs(x - p[_P_GOAL]) < p[_P_HW]:
            r = p[_P_RGOAL]
        xn = x
    else:
        d = -1.0 if action == 0 else 1.0
        if (action == 0 and x - p[_P_STEP] < p[_P_XMIN]) or (action == 1 and x + p[_P_STEP] > p[_P_XMAX]):
            r = p[_P_RWALL]
        xn = x + d * p[_P_STEP] + p[_P_MNOISE] * rng.standard_normal()
        xn = min(max(xn, p[_P_XMIN]), p[_P_XMAX])
    out[0] = xn
    if not with_key:
        return -1, r
    # P(mean + noise > threshold) is p[_P_ON1] for a signal that is on, p[_P_ON0] for one that is off:
    # one uniform per signal draws the thresholded observation exactly, no Gaussian needed.
    on1, on0 = p[_P_ON1], p[_P_ON0]
    bits = 0
    if rng.random() < (on1 if xn <= p[_P_XMIN] + p[_P_WALLW] else on0):
        bits += 1
    if rng.random() < (on1 if xn >= p[_P_XMAX] - p[_P_WALLW] else on0):
        bits += 2
    n_doors = int(p[_P_NDOORS])
    door = False
    for i in range(n_doors):
        if abs(xn - p[_P_NDOORS + 1 + i]) < p[_P_HW]:
            door = True
    if rng.random() < (on1 if door else on0):
        bits += 4
    first = _P_NDOORS + 1 + n_doors  # the reward thresholds fill the rest of p
    cls = 0
    for i in range(first, len(p)):
        if r > p[i]:
            cls += 1
    return bits * (len(p) - first + 1) + cls, r


@dataclass(frozen=True)
class OracleSimulator:
    """The true robot-doors dynamics as a :class:`Simulator`; states are positions ``[n]``."""

    config: DoorsConfig = DoorsConfig()
    signal_threshold: float = DEFAULT_SIGNAL_THRESHOLD
    reward_thresholds: tuple[float, ...] = DEFAULT_REWARD_THRESHOLDS

    @property
    def pomdp(self) -> DoorsPOMDP:
        return DoorsPOMDP(self.config)

    @property
    def n_actions(self) -> int:
        return self.pomdp.n_actions

    def sample_initial(self, n, rng):
        return self.pomdp.sample_initial(n, rng)

    def transition(self, states, actions, rng):
        return self.pomdp.transition(states, actions, rng)

    def step(self, states, actions, rng, observe=True):
        pomdp = self.pomdp
        r = pomdp.reward(states, actions)
        nxt = pomdp.transition(states, actions, rng)
        return nxt, (pomdp.observe(nxt, rng) if observe else None), r

    def log_likelihood(self, states, actions, next_states, observation, reward):
        pomdp = self.pomdp
        ll = pomdp.obs_log_likelihood(np.asarray(observation, dtype=np.float64), next_states)
        return ll + pomdp.reward_log_likelihood(np.full(len(states), float(reward)), states, actions)

    def initial_log_likelihood(self, states, observation):
        return self.pomdp.obs_log_likelihood(np.asarray(observation, dtype=np.float64), states)

    def observation_key(self, observations, rewards):
        return signal_reward_keys(observations, rewards, self.signal_threshold, self.reward_thresholds)

    def jitter(self, states, scale, rng):
        """Small Gaussian moves against particle depletion, kept inside the world."""
        c = self.config
        return np.clip(states + scale * rng.standard_normal(np.shape(states)), c.x_min, c.x_max)

    def compiled(self) -> CompiledSimulator:
        c = self.config
        on1, on0 = (normal_sf((self.signal_threshold - m) / c.obs_noise) for m in (1.0, 0.0))
        p = np.array([c.x_min, c.x_max, c.step_size, c.motion_noise, c.goal_position, c.door_halfwidth,
                      c.wall_signal_width, c.goal_reward, c.wall_penalty, on1, on0, len(c.doors),
                      *c.doors, *self.reward_thresholds], dtype=np.float64)
        # a single array: numba reference-counts every array argument of every call
        return CompiledSimulator(doors_step, (p,), 1, self.n_actions)

    def describe(self) -> dict[str, Any]:
        return {"kind": "oracle", "env": self.config.to_dict(), "signal_threshold": self.signal_threshold,
                "reward_thresholds": list(self.reward_thresholds)}


def compiled_of(simulator) -> CompiledSimulator | None:
    """The simulator's compiled step, or ``None`` when it offers none."""
    fn = getattr(simulator, "compiled", None)
    return fn() if callable(fn) else None


def normal_sf(z):
    """``P(Z > z)`` for a standard normal ``Z``, elementwise (float for a scalar)."""
    out = 0.5 * np.vectorize(math.erfc, otypes=[np.float64])(np.asarray(z, dtype=np.float64) / math.sqrt(2.0))
    return float(out) if out.ndim == 0 else out


def gaussian_log_pdf(x, loc, scale):
    """Elementwise ``log N(x; loc, scale)`` (numpy)."""
    z = (x - loc) / scale
    return -0.5 * z * z - np.log(scale) - 0.5 * math.log(2 * math.pi)
