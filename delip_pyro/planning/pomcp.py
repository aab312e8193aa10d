"""POMCP (Silver & Veness 2010; Algorithm 1 of the DELIP paper) for any :class:`~delip_pyro.planning.simulator.Simulator`.

The tree holds histories: action statistics per node, children keyed by the simulator's
``observation_key`` of (observation, reward). Root states are drawn from a particle belief; after
the real step the subtree under (action, key) is kept. A simulator that offers a compiled step gets
the numba search in :mod:`._kernels`; any other simulator (a discrete Tiger, say) gets the same
algorithm in plain Python, one simulator call per simulated step.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np

from .simulator import compiled_of
from . import _kernels as K


@dataclass(frozen=True)
class POMCPConfig:
    """Search parameters; defaults are the paper's (2,000 simulations, rollouts to depth 30)."""

    simulations: int = 2000  # T_sim: simulations per planning step
    max_depth: int = 30  # horizon of a simulation, tree and rollout together
    c: float = 3.0  # UCB1 exploration constant (tuned on the doors task: 1 to 5 tried)
    discount: float = 0.95  # gamma inside the search
    reuse_tree: bool = True  # keep the subtree under the real (action, key) after a step
    backend: Literal["auto", "compiled", "python"] = "auto"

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
        if problems:
            raise ValueError("invalid POMCPConfig: " + "; ".join(problems))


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
        self.reset()

    # --- tree lifetime ---------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the tree (start of an episode)."""
        if self._compiled is not None:
            self._tree = K.new_tree(self.config.simulations + 1, self.n_actions)
        else:
            self._root = _PyNode(self.n_actions)

    @property
    def tree_size(self) -> int:
        return self._tree["size"] if self._compiled is not None else self._root.count()

    def root_statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """Visits ``[A]`` and values ``[A]`` of the root's actions."""
        if self._compiled is not None:
            return self._tree["q_visits"][0].copy(), self._tree["q_values"][0].copy()
        return self._root.q_visits.copy(), self._root.q_values.copy()

    def advance(self, action: int, key) -> bool:
        """After the real ``action`` and perceived ``key``: keep that subtree as the new root.

        Returns whether the subtree existed (otherwise, or with ``reuse_tree`` off, a fresh root).
        """
        if not self.config.reuse_tree:
            self.reset()
            return False
        if self._compiled is None:
            child = self._root.children.get((int(action), key))
            self._root = child if child is not None else _PyNode(self.n_actions)
            return child is not None
        t = self._tree
        child = K.find_child(t["child_head"], t["sibling"], t["key"], 0, int(action), int(key))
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
        if self._compiled is not None:
            depth = self._search_compiled(particles, w, rng)
        else:
            depth = self._search_python(particles, w, rng)
        visits, values = self.root_statistics()
        action = _best_action(visits, values, float(rng.random()))
        return SearchResult(action=action, visits=visits, values=values, tree_size=self.tree_size,
                            simulations=cfg.simulations, seconds=time.perf_counter() - t0,
                            max_tree_depth=int(depth), reused_visits=reused, backend=self.backend)

    def _search_compiled(self, particles, w, rng) -> int:
        cfg, comp = self.config, self._compiled
        states = np.ascontiguousarray(np.asarray(particles, dtype=np.float64).reshape(len(particles), comp.state_dim))
        need = self._tree["size"] + cfg.simulations + 1
        if need > self._tree["visits"].shape[0]:
            self._tree = K.grow_tree(self._tree, max(need, 2 * self._tree["visits"].shape[0]))
        t = self._tree
        size, depth = K.search(comp.step, comp.params, states, np.cumsum(w), t["visits"], t["key"], t["sibling"],
                               t["q_visits"], t["q_values"], t["child_head"], t["size"], cfg.simulations,
                               cfg.max_depth, float(cfg.c), float(cfg.discount), self.n_actions, rng)
        t["size"] = int(size)
        return depth

    def _search_python(self, particles, w, rng) -> int:
        cfg = self.config
        idx = rng.choice(len(particles), size=cfg.simulations, p=w / w.sum())
        deepest = 0
        for i in idx:
            deepest = max(deepest, self._simulate(particles[i:i + 1], rng))
        return deepest

    def _simulate(self, state, rng) -> int:
        """One simulation from ``state [1, ...]``; returns the tree depth it reached."""
        cfg, sim, A = self.config, self.simulator, self.n_actions
        node, depth, tail = self._root, 0, 0.0
        path = []
        while depth < cfg.max_depth:
            a = node.ucb(cfg.c, rng)
            act = np.array([a])
            state, obs, r = sim.step(state, act, rng, observe=True)
            r = float(r[0])
            key = sim.observation_key(obs, np.array([r]))[0]
            key = key.item() if isinstance(key, np.generic) else key
            path.append((node, a, r))
            depth += 1
            child = node.children.get((a, key))
            if child is None:
                node.children[(a, key)] = _PyNode(A)
                g = 1.0
                for _ in range(depth, cfg.max_depth):
                    state, _o, rr = sim.step(state, rng.integers(A, size=1), rng, observe=False)
                    tail += g * float(rr[0])
                    g *= cfg.discount
                break
            node = child
        ret = tail
        for node, a, r in reversed(path):
            ret = r + cfg.discount * ret
            node.visits += 1
            node.q_visits[a] += 1
            node.q_values[a] += (ret - node.q_values[a]) / node.q_visits[a]
        return depth


@dataclass
class _PyNode:
    """A history node of the Python search: action statistics and children keyed by (action, key)."""

    n_actions: int
    visits: int = 0
    q_visits: np.ndarray = field(init=False)
    q_values: np.ndarray = field(init=False)
    children: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.q_visits = np.zeros(self.n_actions, dtype=np.int64)
        self.q_values = np.zeros(self.n_actions)

    def ucb(self, c: float, rng: np.random.Generator) -> int:
        untried = np.flatnonzero(self.q_visits == 0)
        if len(untried):
            return int(untried[rng.integers(len(untried))])
        return int(np.argmax(self.q_values + c * np.sqrt(math.log(self.visits) / self.q_visits)))

    def count(self) -> int:
        return 1 + sum(ch.count() for ch in self.children.values())
