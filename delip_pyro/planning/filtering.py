"""Bayesian filtering with importance-weighted particles, for any :class:`~delip_pyro.planning.simulator.Simulator`.

Each real step propagates the particles through the simulator's transition (the proposal) and
weights them by the likelihood of the real observation AND reward; systematic resampling when the
effective sample size is low, then optional jitter. If every weight vanishes the filter re-seeds
from the initial-state distribution, weighted by the current observation, and warns.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np


class FilterDegeneracyWarning(RuntimeWarning):
    """Every particle had zero likelihood; the filter re-seeded its belief."""


@dataclass(frozen=True)
class FilterConfig:
    """Particle-filter parameters."""

    n_particles: int = 1000
    resample_threshold: float = 0.5  # resample when ESS < threshold * n_particles
    jitter: float = 0.02  # std of the moves after a resampling, in state units (0: none)
    resolution: float = 0.0  # the paper's state intervals (0.1): snap particles to this grid (0: off)

    def __post_init__(self) -> None:
        problems = []
        if not (isinstance(self.n_particles, int) and self.n_particles >= 1):
            problems.append(f"n_particles must be a positive integer, got {self.n_particles!r}")
        if not 0 <= self.resample_threshold <= 1:
            problems.append(f"resample_threshold must be in [0, 1], got {self.resample_threshold}")
        for name in ("jitter", "resolution"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                problems.append(f"{name} must be finite and >= 0, got {v}")
        if problems:
            raise ValueError("invalid FilterConfig: " + "; ".join(problems))


def systematic_resample(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices ``[n]`` drawn by systematic resampling from normalised ``weights [m]``; for a batch of
    beliefs ``weights [B, m]``, indices ``[B, n]``, each row with its own offset."""
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim == 1:
        positions = (rng.random() + np.arange(n)) / n
        cdf = np.cumsum(weights)
        cdf[-1] = 1.0
        return np.minimum(np.searchsorted(cdf, positions, side="right"), len(weights) - 1)
    B, m = weights.shape
    positions = (rng.random((B, 1)) + np.arange(n)) / n
    cdf = np.cumsum(weights, axis=1)
    cdf[:, -1] = 1.0
    # one search over all rows: row k's cdf and positions shifted into [k, k + 1]
    rows = np.arange(B)[:, None]
    idx = np.searchsorted((cdf + rows).ravel(), (positions + rows).ravel(), side="right").reshape(B, n) - rows * m
    return np.clip(idx, 0, m - 1)


class ParticleFilter:
    """A belief as particles ``[n, ...]`` with normalised weights ``[n]`` (exposed for plots)."""

    def __init__(self, simulator, config: FilterConfig | None = None):
        self.simulator = simulator
        self.config = config if config is not None else FilterConfig()
        self.particles: np.ndarray | None = None
        self.weights: np.ndarray | None = None
        self.recoveries = 0  # how often every weight vanished
        self.resamplings = 0

    # --- belief summaries ------------------------------------------------------------------
    @property
    def ess(self) -> float:
        """Effective sample size ``1 / sum w^2``."""
        return float(1.0 / np.sum(self.weights**2))

    def mean(self) -> np.ndarray:
        """Posterior mean of float-valued states, ``[...]``."""
        w = self.weights.reshape((-1,) + (1,) * (self.particles.ndim - 1))
        return (w * self.particles).sum(axis=0)

    # --- updates ---------------------------------------------------------------------------
    def reset(self, observation, rng: np.random.Generator) -> None:
        """Belief after the episode's first observation: prior particles weighted by it."""
        self.recoveries = 0
        self.resamplings = 0
        self._reseed(observation, rng)

    def update(self, action: int, observation, reward: float, rng: np.random.Generator) -> None:
        """Condition on one real step: ``action``, then ``observation`` and ``reward``."""
        sim, n = self.simulator, len(self.particles)
        actions = np.full(n, int(action), dtype=np.int64)
        nxt = self._snap(sim.transition(self.particles, actions, rng))
        log_lik = sim.log_likelihood(self.particles, actions, nxt, observation, float(reward))
        with np.errstate(divide="ignore"):
            log_w = np.log(self.weights) + np.asarray(log_lik, dtype=np.float64)
        if not self._set_weights(nxt, log_w, rng):
            warnings.warn(
                f"particle filter: no particle explains action {action}, observation "
                f"{np.round(np.asarray(observation, dtype=float), 3).tolist()} and reward {reward}; "
                "re-seeding the belief from the initial-state distribution", FilterDegeneracyWarning, stacklevel=2)
            self.recoveries += 1
            self._reseed(observation, rng)

    def _reseed(self, observation, rng) -> None:
        sim, n = self.simulator, self.config.n_particles
        states = self._snap(sim.sample_initial(n, rng))
        log_w = np.asarray(sim.initial_log_likelihood(states, observation), dtype=np.float64)
        if not self._set_weights(states, log_w, rng):
            self._set_weights(states, np.zeros(n), rng)

    def _set_weights(self, states, log_w, rng) -> bool:
        """Normalise ``log_w``, resample if the ESS is low; False if no weight is positive."""
        log_w = np.where(np.isnan(log_w), -np.inf, log_w)
        top = log_w.max()
        if not np.isfinite(top):
            return False
        w = np.exp(log_w - top)
        w /= w.sum()
        self.particles, self.weights = states, w
        cfg = self.config
        if self.ess < cfg.resample_threshold * len(w):
            idx = systematic_resample(w, cfg.n_particles, rng)
            states = states[idx]
            jitter = getattr(self.simulator, "jitter", None)
            if cfg.jitter > 0 and callable(jitter):
                states = self._snap(jitter(states, cfg.jitter, rng))
            self.particles = states
            self.weights = np.full(cfg.n_particles, 1.0 / cfg.n_particles)
            self.resamplings += 1
        return True

    def _snap(self, states):
        r = self.config.resolution
        if r > 0 and np.issubdtype(np.asarray(states).dtype, np.floating):
            return np.round(states / r) * r
        return states
