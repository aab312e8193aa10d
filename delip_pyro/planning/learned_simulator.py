"""A :class:`~delip_pyro.planning.simulator.Simulator` built from a fitted model (DELIP's learned POMDP).

The model is any torch module with Gaussian prior, transition, observation and reward heads
(:class:`FittedModel`); nothing here imports Pyro. Batched numpy calls go through the networks.
For POMCP the model is also tabulated once on a regular latent grid (the paper discretises the
state into intervals for planning), which gives a compiled step as cheap as the true simulator's.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from typing import Protocol, runtime_checkable

import numba as nb
import numpy as np
import torch
from torch import nn

from ..envs import N_ACTIONS
from .simulator import (DEFAULT_REWARD_THRESHOLDS, DEFAULT_SIGNAL_THRESHOLD, CompiledSimulator,
                        gaussian_log_pdf, normal_sf, reward_class, signal_reward_keys)


@runtime_checkable
class FittedModel(Protocol):
    """A learned POMDP: every distribution a diagonal Gaussian given by ``(loc, scale)`` tensors."""

    latent_dim: int

    def prior_params(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``p(s_1)``: loc ``[D]``, scale ``[D]``."""

    def transition_params(self, s: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``p(s' | s, a)`` for ``s [n, D]``, ``a [n]`` long: loc ``[n, D]``, scale ``[n, D]``."""

    def observation_params(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``p(o | s)``: loc ``[n, K]``, scale ``[n, K]``."""

    def reward_params(self, s: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``p(r | s, a)``: loc ``[n]``, scale ``[n]``."""


@dataclass(frozen=True)
class LearnedSimulatorConfig:
    """How the fitted model is simulated."""

    expected_rewards: bool = False  # rollouts use E[r] instead of a sampled reward
    tabulate: bool = True  # compile a latent-grid table of the model for POMCP
    grid_size: int = 2000  # cells per latent dimension (fewer if the product exceeds max_cells)
    max_cells: int = 1_000_000
    grid_margin: float = 0.05  # widen the probed latent range by this fraction on each side
    probe_episodes: int = 200  # random-policy model rollouts that find the latent range ...
    probe_steps: int = 100  # ... each this long
    n_actions: int | None = None  # None: the model's (its n_actions; the doors task's 3 if it has none)
    signal_threshold: float = DEFAULT_SIGNAL_THRESHOLD
    reward_thresholds: tuple[float, ...] = DEFAULT_REWARD_THRESHOLDS

    def __post_init__(self) -> None:
        problems = []
        for name in ("grid_size", "max_cells", "probe_episodes", "probe_steps", "n_actions"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1) and not (name == "n_actions" and v is None):
                problems.append(f"{name} must be a positive integer, got {v!r}")
        if not (math.isfinite(self.grid_margin) and self.grid_margin >= 0):
            problems.append(f"grid_margin must be >= 0, got {self.grid_margin}")
        if problems:
            raise ValueError("invalid LearnedSimulatorConfig: " + "; ".join(problems))


class LearnedSimulator:
    """The fitted model as a simulator; states are latents ``[n, D]`` (float64)."""

    def __init__(self, model: FittedModel, config: LearnedSimulatorConfig | None = None, seed: int = 0):
        missing = [m for m in ("latent_dim", "prior_params", "transition_params", "observation_params",
                               "reward_params") if not hasattr(model, m)]
        if missing:
            raise TypeError(f"{type(model).__name__} is not a fitted model: it lacks {', '.join(missing)}")
        self.model = model.eval() if isinstance(model, nn.Module) else model
        self.config = config if config is not None else LearnedSimulatorConfig()
        self.latent_dim = int(model.latent_dim)
        self.n_actions = int(self.config.n_actions or getattr(model, "n_actions", N_ACTIONS))
        self.seed = seed
        params = list(model.parameters()) if isinstance(model, nn.Module) else []
        self._dtype = params[0].dtype if params else torch.float32
        self._compiled: CompiledSimulator | None = None
        self._compiled_tried = False
        self.grid: dict | None = None

    # --- the networks, as numpy ------------------------------------------------------------
    def _t(self, x, dtype=None):
        return torch.as_tensor(np.asarray(x), dtype=dtype or self._dtype)

    @staticmethod
    def _np(*ts):
        return tuple(t.detach().double().numpy() for t in ts)

    def _call(self, name, *args):
        with torch.inference_mode():
            return self._np(*getattr(self.model, name)(*args))

    def _prior(self):
        return self._call("prior_params")

    def _transition(self, s, a):
        return self._call("transition_params", self._t(s), self._t(a, torch.long))

    def _observation(self, s):
        return self._call("observation_params", self._t(s))

    def _reward(self, s, a):
        loc, scale = self._call("reward_params", self._t(s), self._t(a, torch.long))
        return loc.reshape(len(s)), scale.reshape(len(s))

    # --- the simulator protocol ------------------------------------------------------------
    def sample_initial(self, n, rng):
        loc, scale = self._prior()
        return loc + scale * rng.standard_normal((n, self.latent_dim))

    def transition(self, states, actions, rng):
        loc, scale = self._transition(states, actions)
        return loc + scale * rng.standard_normal(loc.shape)

    def step(self, states, actions, rng, observe=True):
        r_loc, r_scale = self._reward(states, actions)
        if observe or not self.config.expected_rewards:
            r = r_loc + r_scale * rng.standard_normal(r_loc.shape)
        else:
            r = r_loc
        nxt = self.transition(states, actions, rng)
        obs = None
        if observe:
            o_loc, o_scale = self._observation(nxt)
            obs = o_loc + o_scale * rng.standard_normal(o_loc.shape)
        return nxt, obs, r

    def log_likelihood(self, states, actions, next_states, observation, reward):
        o_loc, o_scale = self._observation(next_states)
        r_loc, r_scale = self._reward(states, actions)
        o = np.asarray(observation, dtype=np.float64)
        return gaussian_log_pdf(o, o_loc, o_scale).sum(-1) + gaussian_log_pdf(float(reward), r_loc, r_scale)

    def initial_log_likelihood(self, states, observation):
        o_loc, o_scale = self._observation(states)
        return gaussian_log_pdf(np.asarray(observation, dtype=np.float64), o_loc, o_scale).sum(-1)

    def observation_key(self, observations, rewards):
        c = self.config
        return signal_reward_keys(observations, rewards, c.signal_threshold, c.reward_thresholds)

    def jitter(self, states, scale, rng):
        return states + scale * rng.standard_normal(np.shape(states))

    def describe(self) -> dict:
        d = {"kind": "learned", "latent_dim": self.latent_dim, **asdict(self.config), "n_actions": self.n_actions}
        if self.grid is not None:
            d["grid"] = {k: np.asarray(v).tolist() for k, v in self.grid.items()}
        return d

    # --- the tabulated, compiled step ------------------------------------------------------
    def compiled(self) -> CompiledSimulator | None:
        """The model tabulated on a latent grid, or ``None`` when tabulation is off or too big."""
        if not self._compiled_tried:
            self._compiled_tried = True
            if self.config.tabulate:
                self._compiled = self._tabulate()
        return self._compiled

    def latent_range(self) -> tuple[np.ndarray, np.ndarray]:
        """Low and high corners ``[D]`` of the latents that random-policy model rollouts visit."""
        c = self.config
        rng = np.random.default_rng([self.seed, 7])  # its own stream: tabulating never shifts the agent's
        s = self.sample_initial(c.probe_episodes, rng)
        lo, hi = s.min(0), s.max(0)
        for _ in range(c.probe_steps):
            s = self.transition(s, rng.integers(self.n_actions, size=len(s)), rng)
            lo, hi = np.minimum(lo, s.min(0)), np.maximum(hi, s.max(0))
        width = np.maximum(hi - lo, 1e-6)
        return lo - c.grid_margin * width, hi + c.grid_margin * width

    def _tabulate(self) -> CompiledSimulator | None:
        c, D, A = self.config, self.latent_dim, self.n_actions
        per_dim = min(c.grid_size, int(math.floor(c.max_cells ** (1.0 / D) + 1e-9)))
        if per_dim < 8:
            warnings.warn(f"latent dimension {D} is too large to tabulate with max_cells={c.max_cells}; "
                          "POMCP falls back to calling the networks (slow)", RuntimeWarning, stacklevel=3)
            return None
        lo, hi = self.latent_range()
        dims = np.full(D, per_dim, dtype=np.int64)
        h = (hi - lo) / dims
        axes = [lo[d] + (np.arange(per_dim) + 0.5) * h[d] for d in range(D)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, D)  # C-order cells
        strides = np.array([int(np.prod(dims[d + 1:])) for d in range(D)], dtype=np.int64)
        n = len(centres)
        t_loc, t_scale = np.empty((n, A, D)), np.empty((n, A, D))
        r_loc, r_scale = np.empty((n, A)), np.empty((n, A))
        o_loc, o_scale = self._observation(centres)
        for a in range(A):
            acts = np.full(n, a)
            t_loc[:, a], t_scale[:, a] = self._transition(centres, acts)
            r_loc[:, a], r_scale[:, a] = self._reward(centres, acts)
        self.grid = {"low": lo, "high": hi, "cells_per_dim": dims}
        p_on = normal_sf((c.signal_threshold - o_loc) / o_scale)
        # one row per cell: t_loc [A*D], t_scale [A*D], r_loc [A], r_scale [A], P(signal on) [K]; few arrays,
        # because numba reference-counts every array argument of every call
        table = np.concatenate([t_loc.reshape(n, -1), t_scale.reshape(n, -1), r_loc, r_scale, p_on], axis=1)
        thresholds = np.asarray(c.reward_thresholds, dtype=np.float64)
        meta = np.concatenate([[D, A, p_on.shape[1], 1.0 if c.expected_rewards else 0.0], lo, 1.0 / h, dims,
                               strides]).astype(np.float64)
        return CompiledSimulator(tabulated_step, (np.ascontiguousarray(table), meta, thresholds), D, A)


@nb.njit(cache=True, inline="always")
def _cell(state, meta, D):
    """Flat index of the grid cell holding ``state`` (clamped to the grid); meta layout of ``_tabulate``."""
    idx = 0
    for d in range(D):
        i = int(math.floor((state[d] - meta[4 + d]) * meta[4 + D + d]))
        i = min(max(i, 0), int(meta[4 + 2 * D + d]) - 1)
        idx += i * int(meta[4 + 3 * D + d])
    return idx


@nb.njit(cache=True)
def tabulated_step(params, state, action, out, with_key, rng):
    """One model step from the grid cell of ``state`` (the compiled twin of ``LearnedSimulator.step``)."""
    table, meta, thresholds = params
    D, A, K = int(meta[0]), int(meta[1]), int(meta[2])
    row = table[_cell(state, meta, D)]
    r = row[2 * A * D + action]
    if with_key or meta[3] == 0.0:
        r += row[2 * A * D + A + action] * rng.standard_normal()
    for d in range(D):
        out[d] = row[action * D + d] + row[A * D + action * D + d] * rng.standard_normal()
    if not with_key:
        return -1, r
    row2 = table[_cell(out, meta, D)]
    bits = 0
    for j in range(K):  # P(signal j > threshold) is tabulated: one uniform draws the bit
        if rng.random() < row2[2 * A * D + 2 * A + j]:
            bits += 1 << j
    return bits * (len(thresholds) + 1) + reward_class(r, thresholds), r
