"""POMCP (Silver & Veness 2010; Algorithm 1 of the DELIP paper) for any :class:`~delip_pyro.planning.simulator.Simulator`.

The tree holds histories: action statistics per node, children keyed by the simulator's
``observation_key`` of (observation, reward). Root states are drawn from a particle belief; after
the real step the subtree under (action, key) is kept. A simulator that offers a compiled step gets
the numba search in :mod:`._kernels`. Any other simulator (a discrete Tiger, say) gets the generic
path: the same tree and kernels, with simulations run in waves (``POMCPConfig.batch_size``) that
call the simulator's batched ``step`` once per depth level of the wave.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from .simulator import SimulatorError, compiled_of
from . import _kernels as K


AUTO_WAVES = 16  # waves per search when POMCPConfig.batch_size is None


@dataclass(frozen=True)
class POMCPConfig:
    """Search parameters; defaults are the paper's (2,000 simulations, rollouts to depth 30)."""

    simulations: int = 2000  # T_sim: simulations per planning step
    max_depth: int = 30  # horizon of a simulation, tree and rollout together
    c: float = 3.0  # UCB1 exploration constant (tuned on the doors task: 1 to 5 tried)
    discount: float = 0.95  # gamma inside the search
    reuse_tree: bool = True  # keep the subtree under the real (action, key) after a step
    backend: Literal["auto", "compiled", "python"] = "auto"
    # generic path only: simulations per wave, each depth level of a wave one batched step call;
    # None: 1/16 of the simulations (16 waves: docs/findings.md#planning-speed); 1: the sequential search
    batch_size: int | None = None

    def __post_init__(self) -> None:
        problems = []
        if not (isinstance(self.simulations, int) and self.simulations >= 1):
            problems.append(f"simulations must be a positive integer, got {self.simulations!r}")
        if not (isinstance(self.max_depth, int) and self.max_depth >= 1):
            problems.append(f"max_depth must be a positive integer, got {self.max_depth!r}")
        if not (math.isfinite(self.c) and self.c >= 0):
            problems.append(f"c must be finite and >= 0, got {self.c}")
        if not 0 < self.discount <= 1:
            problems.append(f"discount must be in (0, 1], got {self.discount}")
        if self.backend not in ("auto", "compiled", "python"):
            problems.append(f"backend must be auto, compiled or python, got {self.backend!r}")
        if self.batch_size is not None and not (isinstance(self.batch_size, int) and self.batch_size >= 1):
            problems.append(f"batch_size must be a positive integer or None, got {self.batch_size!r}")
        if problems:
            raise ValueError("invalid POMCPConfig: " + "; ".join(problems))

    @property
    def wave_size(self) -> int:
        """Simulations per wave of the generic path: ``batch_size``, or ``simulations // 16`` (at least 1)."""
        return self.batch_size if self.batch_size is not None else max(1, self.simulations // AUTO_WAVES)


@dataclass
class SearchResult:
    """Why the planner chose what it chose: per root action visits ``[A]`` and values ``[A]``."""

    action: int
    visits: np.ndarray
    values: np.ndarray
    tree_size: int
    simulations: int
    seconds: float
    max_tree_depth: int
    reused_visits: int  # root visits carried over from the previous step's tree
    backend: str

    def to_dict(self) -> dict:
        d = asdict(self)
        d["visits"] = self.visits.tolist()
        d["values"] = self.values.tolist()
        return d


def _best_action(q_visits: np.ndarray, q_values: np.ndarray, rng_pick: float) -> int:
    """argmax V over the tried actions; ties broken by ``rng_pick`` in [0, 1)."""
    v = np.where(q_visits > 0, q_values, -np.inf)
    best = np.flatnonzero(v == v.max())
    return int(best[min(int(rng_pick * len(best)), len(best) - 1)])


class POMCP:
    """A POMCP planner bound to one simulator. ``search`` plans, ``advance`` moves the root."""

    def __init__(self, simulator, config: POMCPConfig | None = None):
        self.simulator = simulator
        self.config = config if config is not None else POMCPConfig()
        self.n_actions = int(simulator.n_actions)
        compiled = compiled_of(simulator) if self.config.backend != "python" else None
        if self.config.backend == "compiled" and compiled is None:
            raise ValueError(f"backend 'compiled' needs a simulator with compiled(); {type(simulator).__name__} has none")
        self._compiled = compiled
        self.backend = "compiled" if compiled is not None else "python"
        self._keys = _TreeKeys(simulator)
        self.reset()

    # --- tree lifetime ---------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the tree (start of an episode)."""
        self._tree = K.new_tree(self.config.simulations + 1, self.n_actions)

    @property
    def tree_size(self) -> int:
        return self._tree["size"]

    def root_statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """Visits ``[A]`` and values ``[A]`` of the root's actions."""
        return self._tree["q_visits"][0].copy(), self._tree["q_values"][0].copy()

    def advance(self, action: int, key) -> bool:
        """After the real ``action`` and perceived ``key``: keep that subtree as the new root.

        Returns whether the subtree existed (otherwise, or with ``reuse_tree`` off, a fresh root).
        """
        if not self.config.reuse_tree:
            self.reset()
            return False
        k = int(key) if self._compiled is not None else self._keys.lookup(key)
        t = self._tree
        child = K.NO_NODE if k is None else K.find_child(t["child_head"], t["sibling"], t["key"], 0, int(action), k)
        if child == K.NO_NODE:
            self.reset()
            return False
        out = K.new_tree(t["visits"].shape[0], self.n_actions)
        size = K.extract_subtree(t["visits"], t["key"], t["sibling"], t["q_visits"], t["q_values"],
                                 t["child_head"], child, out["visits"], out["key"], out["sibling"],
                                 out["q_visits"], out["q_values"], out["child_head"])
        out["size"] = int(size)
        self._tree = out
        return True

    # --- planning --------------------------------------------------------------------------
    def search(self, particles: np.ndarray, weights: np.ndarray | None, rng: np.random.Generator) -> SearchResult:
        """Run ``config.simulations`` simulations from root states drawn from the belief.

        ``particles [n, ...]`` with ``weights [n]`` (normalised or not; ``None`` = uniform).
        """
        n = len(particles)
        if n == 0:
            raise ValueError("search needs at least one particle")
        w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
        if w.shape != (n,) or not np.all(np.isfinite(w)) or (w < 0).any() or w.sum() <= 0:
            raise ValueError("weights must be finite, non-negative, one per particle, with a positive sum")
        cfg = self.config
        t0 = time.perf_counter()
        reused = int(self.root_statistics()[0].sum())
        need = self._tree["size"] + cfg.simulations + 1  # a simulation adds at most one node
        if need > self._tree["visits"].shape[0]:
            self._tree = K.grow_tree(self._tree, max(need, 2 * self._tree["visits"].shape[0]))
        if self._compiled is not None:
            depth = self._search_compiled(particles, w, rng)
        else:
            depth = self._search_waves(particles, w, rng)
        visits, values = self.root_statistics()
        action = _best_action(visits, values, float(rng.random()))
        return SearchResult(action=action, visits=visits, values=values, tree_size=self.tree_size,
                            simulations=cfg.simulations, seconds=time.perf_counter() - t0,
                            max_tree_depth=int(depth), reused_visits=reused, backend=self.backend)

    def _search_compiled(self, particles, w, rng) -> int:
        cfg, comp, t = self.config, self._compiled, self._tree
        states = np.ascontiguousarray(np.asarray(particles, dtype=np.float64).reshape(len(particles), comp.state_dim))
        size, depth = K.search(comp.step, comp.params, states, np.cumsum(w), t["visits"], t["key"], t["sibling"],
                               t["q_visits"], t["q_values"], t["child_head"], t["size"], cfg.simulations,
                               cfg.max_depth, float(cfg.c), float(cfg.discount), self.n_actions, rng)
        t["size"] = int(size)
        return depth

    def _search_waves(self, particles, w, rng) -> int:
        """The generic path: ``wave_size`` simulations at a time, one batched ``step`` per depth level.

        The tree work (UCB1 with virtual visits, following or adding children, backups) runs in the
        kernels of :mod:`._kernels`; Python calls the simulator and draws the random numbers.
        """
        cfg, t = self.config, self._tree
        particles = np.asarray(particles)
        idx = rng.choice(len(particles), size=cfg.simulations, p=w / w.sum())
        B, D, A = min(cfg.wave_size, cfg.simulations), cfg.max_depth, self.n_actions
        cap = t["visits"].shape[0]
        vl_visits, seen = np.zeros(cap, dtype=np.int64), np.zeros(cap, dtype=np.int64)
        vl_q = np.zeros((cap, A), dtype=np.int64)
        path_nodes, path_actions = np.empty((B, D), dtype=np.int64), np.empty((B, D), dtype=np.int64)
        path_rewards, path_len, tails = np.empty((B, D)), np.zeros(B, dtype=np.int64), np.zeros(B)
        status, untried = np.empty(B, dtype=np.int64), np.empty(B, dtype=np.int64)
        c, discount = float(cfg.c), float(cfg.discount)
        deepest = 0
        for start in range(0, cfg.simulations, B):
            m = min(B, cfg.simulations - start)
            states, slots = particles[idx[start:start + m]], np.arange(m)
            nodes, actions = np.zeros(m, dtype=np.int64), np.empty(m, dtype=np.int64)
            K.wave_untried(t["q_visits"], vl_q, seen, nodes, untried[:m], A)
            self._select(vl_visits, vl_q, nodes, untried[:m], actions, c, rng)
            leaves = []  # (slots, states, steps left) of the simulations that added a node, by depth
            for depth in range(D):  # the tree: one step for every simulation still in it
                k = len(slots)
                nxt, obs, r = self._step(states, actions, rng, True)
                keys = self._keys(obs, r, k)
                size, going = K.wave_expand(t["key"], t["sibling"], t["q_visits"], t["child_head"], vl_q, seen,
                                            t["size"], slots, nodes, actions, r, keys, depth, D, path_nodes,
                                            path_actions, path_rewards, path_len, status[:k], untried[:k], A)
                t["size"] = int(size)
                if going < k:
                    st = status[:k]
                    new = st == 1
                    if depth + 1 < D and new.any():
                        leaves.append((slots[new], nxt[new], D - depth - 1))
                    on = st == 0
                    slots, nodes, nxt, counts = slots[on], nodes[on], nxt[on], untried[:k][on]
                else:
                    counts = untried[:k]
                if going == 0:
                    break
                states, actions = nxt, np.empty(going, dtype=np.int64)
                self._select(vl_visits, vl_q, nodes, counts, actions, c, rng)
            tails[:m] = 0.0
            if leaves:
                tails[np.concatenate([s for s, _, _ in leaves])] = self._rollouts(leaves, rng)
            deepest = max(deepest, K.wave_backup(t["visits"], t["q_visits"], t["q_values"], vl_visits, vl_q,
                                                 path_nodes, path_actions, path_rewards, path_len, tails, m,
                                                 discount))
        return deepest

    def _select(self, vl_visits, vl_q, nodes, untried, actions, c, rng) -> None:
        """UCB1 actions for a wave's simulations at ``nodes``: a uniform draw among the untried where any."""
        need = untried > 0
        if need.all():
            picks = rng.integers(untried)
        else:
            picks = np.full(len(nodes), -1, dtype=np.int64)
            if need.any():
                picks[need] = rng.integers(untried[need])
        t = self._tree
        K.wave_select(t["visits"], t["q_visits"], t["q_values"], vl_visits, vl_q, nodes, picks, actions, c,
                      self.n_actions)

    def _rollouts(self, leaves, rng) -> np.ndarray:
        """Discounted returns of uniform random rollouts from the new nodes, one batched step per level.

        ``leaves`` comes in order of depth, so by steps left, longest first: the rollouts still going
        at each level are a prefix of the batch.
        """
        A, discount = self.n_actions, float(self.config.discount)
        states = np.concatenate([s for _, s, _ in leaves])
        groups = [(len(s), left) for s, _, left in leaves]
        k = len(states)
        returns, g, j = np.zeros(k), 1.0, 0
        while k > 0:
            nxt, _obs, r = self._step(states, rng.integers(A, size=k), rng, False)
            returns[:k] += g * r
            g *= discount
            j += 1
            while groups and groups[-1][1] <= j:
                k -= groups.pop()[0]
            states = nxt[:k]
        return returns

    def _step(self, states, actions, rng, observe: bool):
        """The simulator's batched step, its output checked: ``(next states, observations, rewards float64)``."""
        n = len(states)
        out = self.simulator.step(states, actions, rng, observe=observe)
        name = f"{type(self.simulator).__name__}.step"
        if not (isinstance(out, tuple) and len(out) == 3):
            raise SimulatorError(f"{name} must return (next_states, observations, rewards); got {type(out).__name__}"
                                 + (f" of length {len(out)}" if isinstance(out, (tuple, list)) else ""))
        nxt, obs, r = out
        nxt = np.asarray(nxt)
        want = np.shape(states)
        if nxt.shape != want:
            raise SimulatorError(f"{name} returned next states of shape {nxt.shape} for states of shape {want}; "
                                 "it must keep the shape, one row per state")
        if observe:
            if obs is None or np.ndim(obs) == 0 or len(obs) != n:
                got = "None" if obs is None else f"shape {np.shape(obs)}"
                raise SimulatorError(f"{name} returned observations of {got} for {n} states (observe=True); "
                                     "it must return one per state")
        r = np.asarray(r, dtype=np.float64)
        if r.shape != (n,):
            raise SimulatorError(f"{name} returned rewards of shape {r.shape} for {n} states; expected ({n},)")
        if not math.isfinite(r.sum()) and not np.isfinite(r).all():
            bad = int(np.flatnonzero(~np.isfinite(r))[0])
            raise SimulatorError(f"{name} returned a non-finite reward ({r[bad]}) for action {int(actions[bad])} "
                                 f"(state {bad} of {n})")
        return nxt, obs, r


class _TreeKeys:
    """The generic path's tree keys from ``observation_key``: integers as they are; other keys (floats,
    strings, objects) numbered in order of first sight. The first batch decides which."""

    def __init__(self, simulator):
        self.simulator = simulator
        self.name = f"{type(simulator).__name__}.observation_key"
        self.ids: dict | None = None  # None: integer keys, used directly
        self.decided = False

    def __call__(self, observations, rewards, n: int) -> np.ndarray:
        """int64 tree keys ``[n]`` of a batch of simulated observations and rewards."""
        keys = np.asarray(self.simulator.observation_key(observations, rewards))
        if keys.shape != (n,):
            raise SimulatorError(f"{self.name} returned keys of shape {keys.shape} for {n} observations; "
                                 f"expected ({n},), one hashable key each")
        integer = keys.dtype.kind in "biu"
        if not self.decided:
            self.decided = True
            self.ids = None if integer else {}
        if self.ids is None:
            if integer:
                return keys.astype(np.int64, copy=False)
            if keys.dtype.kind == "f" and np.all(keys == np.round(keys)):
                return keys.astype(np.int64)
            raise SimulatorError(f"{self.name} returned {keys.dtype} keys after integer ones; "
                                 "a simulator's keys must be of one kind")
        ids = self.ids
        return np.fromiter((ids.setdefault(k, len(ids)) for k in keys.tolist()), dtype=np.int64, count=n)

    def lookup(self, key):
        """The tree key of one real ``key``, or ``None`` for one that no search has seen."""
        if isinstance(key, np.generic):
            key = key.item()
        if self.ids is None:
            return int(key)
        return self.ids.get(key)
