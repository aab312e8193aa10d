"""The trained DRQN as an agent: greedy in its Q-values, its LSTM state carried through an episode.

``DRQNAgent`` follows the project's agent protocol (``name``, ``reset``, ``act``, ``observe``).
:func:`evaluate_batched` runs many episodes at once on the batched :class:`DoorsPOMDP` (one
network call per time step for all of them): the evaluation loop's episodes and numbers, faster.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from gymnasium.utils import seeding

from ...checkpoint import CheckpointError, load_checkpoint
from ...envs import N_ACTIONS, DoorsConfig, DoorsPOMDP
from ...evaluation import episode_seeds
from .network import CHECKPOINT_KIND, DRQNNetwork, build_inputs, step_input


def load_network(path: str | os.PathLike) -> tuple[DRQNNetwork, dict]:
    """The online Q-network of a reward-trained DRQN checkpoint, and the checkpoint itself."""
    state = load_checkpoint(path, CHECKPOINT_KIND)
    if state.get("stage") != "train":
        raise CheckpointError(
            f"{path}: is a {state.get('stage')!r} DRQN checkpoint (auxiliary-task heads); "
            "an agent needs one trained on rewards (delip drqn-train --data REWARDS.npz --pretrained ...)"
        )
    try:
        net = DRQNNetwork(**state["architecture"])
        net.load_state_dict(state["online"])
    except (KeyError, TypeError, RuntimeError) as e:
        raise CheckpointError(f"{path}: its network does not load: {e}") from None
    net.eval()
    return net, state


class DRQNAgent:
    """Acts greedily on ``Q(h_t, .)``; ``epsilon > 0`` takes a random action with that probability."""

    name = "drqn"
    simulations_per_step = 0

    def __init__(self, network: DRQNNetwork, prev_action_reward: bool = True, epsilon: float = 0.0,
                 metadata: dict | None = None):
        if network.n_heads != 1:
            raise ValueError(f"a DRQN agent needs a one-head (reward) network, got {network.n_heads} heads")
        if not 0 <= epsilon <= 1:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        self.network = network.eval()
        self.prev_action_reward = prev_action_reward
        self.epsilon = epsilon
        self.metadata = metadata or {}
        self._rng: np.random.Generator | None = None
        self._input: torch.Tensor | None = None
        self._state = None
        self._q: np.ndarray | None = None
        self._next_state = None

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, epsilon: float = 0.0) -> "DRQNAgent":
        net, state = load_network(path)
        meta = {"checkpoint": str(path), "seed": state.get("seed"), "epoch": state.get("epoch"),
                "config": state.get("config"), "pretrained_from": state.get("pretrained_from")}
        return cls(net, state.get("prev_action_reward", True), epsilon, meta)

    def describe(self) -> dict:
        return {"agent": self.name, "epsilon": self.epsilon, "prev_action_reward": self.prev_action_reward,
                "architecture": self.network.architecture(), **self.metadata}

    def reset(self, observation: np.ndarray, rng: np.random.Generator) -> None:
        self._rng = rng
        self._state = None
        self._set_input(observation, None, 0.0)

    def q_values(self) -> np.ndarray:
        """Q-values of the current history, ``[n_actions]``."""
        if self._input is None:
            raise RuntimeError("call reset() before act()")
        if self._q is None:
            with torch.no_grad():
                q, self._next_state = self.network(self._input, self._state)
            self._q = q[0, 0, 0].numpy()
        return self._q

    def act(self) -> int:
        q = self.q_values()
        if self.epsilon and self._rng is not None and self._rng.random() < self.epsilon:
            return int(self._rng.integers(N_ACTIONS))
        return int(np.argmax(q))

    def observe(self, action: int, observation: np.ndarray, reward: float) -> None:
        self.q_values()  # the LSTM must have read the current step before the next one
        self._state = self._next_state
        self._set_input(observation, action, reward)

    def _set_input(self, observation, action, reward) -> None:
        self._input = step_input(observation, action, reward, self.prev_action_reward)
        self._q = None


def evaluate_batched(network: DRQNNetwork | None, episodes: int, seed: int, config: DoorsConfig | None = None,
                     prev_action_reward: bool = True) -> dict:
    """Greedy DRQN (or, with ``network=None``, the uniform random policy) on ``episodes`` at once: one
    network call per time step for all of them. A fast path of :func:`~delip_pyro.evaluation.evaluate_agent`
    for a :class:`DRQNAgent` (a :class:`~delip_pyro.planning.agents.RandomAgent`): each episode draws
    from the generators that loop seeds it with, so the episodes, actions and returns are the same.
    Returns per-episode ``returns`` and ``regrets`` (arrays ``[episodes]``), ``action_counts``
    ``[episodes, n_actions]``, and their summaries.
    """
    config = config or DoorsConfig()
    pomdp = DoorsPOMDP(config)
    x0, returns, counts = _play_batched(network, episodes, seed, pomdp, prev_action_reward)
    best = pomdp.full_information_return(x0)
    regrets = best - returns

    def stderr(v: np.ndarray) -> float:
        return float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else 0.0

    return {
        "episodes": episodes,
        "seed": seed,
        "mean_return": float(returns.mean()),
        "stderr_return": stderr(returns),
        "mean_regret": float(regrets.mean()),
        "stderr_regret": stderr(regrets),
        "mean_full_information_return": float(best.mean()),
        "returns": returns,
        "regrets": regrets,
        "action_counts": counts,
    }


def _play_batched(network: DRQNNetwork | None, episodes: int, seed: int, pomdp: DoorsPOMDP, prev_action_reward: bool):
    """Every episode at once, a time step per network call: ``(x0 [n], returns [n], action counts [n, A])``."""
    config = pomdp.config
    env_seeds, agent_rngs = zip(*(episode_seeds(seed, i) for i in range(episodes)))
    noise = _EpisodeNoise(env_seeds, config.horizon)
    x = pomdp.sample_initial(episodes, noise)
    x0 = x.copy()
    o = pomdp.observe(x, noise)
    returns = np.zeros(episodes)
    counts = np.zeros((episodes, N_ACTIONS), dtype=np.int64)
    prev_a, prev_r, state, discount = None, None, None, 1.0
    for _ in range(config.horizon):
        if network is None:
            a = np.array([rng.integers(N_ACTIONS) for rng in agent_rngs])
        else:
            inp = _batch_step_inputs(o, prev_a, prev_r, prev_action_reward)
            with torch.no_grad():
                q, state = network(inp, state)
            a = q[:, 0, 0].argmax(-1).numpy()
        x, o, r = pomdp.step(x, a, noise)
        counts[np.arange(episodes), a] += 1
        returns += discount * r
        discount *= config.gamma
        prev_a, prev_r = a, r
    return x0, returns, counts


class _EpisodeNoise:
    """The Gaussian draws of many episodes, each from its own generator seeded as the evaluation loop
    seeds its environment: ``standard_normal(shape)``, ``shape[0]`` the episodes, gives each episode
    its next ``prod(shape[1:])`` draws, in the order one environment would make them."""

    def __init__(self, env_seeds, horizon: int):
        # an episode draws its start and first observation [3], then a move and an observation [3] per step
        self.z = np.stack([seeding.np_random(s)[0].standard_normal(4 * (horizon + 1)) for s in env_seeds])
        self.used = 0

    def standard_normal(self, shape) -> np.ndarray:
        """Each episode's next draws, ``shape`` = ``[episodes, ...]``."""
        shape = tuple(np.atleast_1d(shape))
        k = int(np.prod(shape[1:]))
        out = self.z[:, self.used : self.used + k].reshape(shape)
        self.used += k
        return out


def _batch_step_inputs(o, prev_a, prev_r, prev_action_reward: bool) -> torch.Tensor:
    """One time step of :func:`build_inputs` for a batch of episodes, ``[n, 1, D]``."""
    n = o.shape[0]
    if prev_a is None:  # t = 0: no previous action or reward
        return build_inputs(o[:, None], np.zeros((n, 1), dtype=np.int64), None, prev_action_reward)
    obs = np.stack([np.zeros_like(o), o], axis=1)
    acts = np.stack([prev_a, prev_a], axis=1)
    rews = np.stack([prev_r, prev_r], axis=1)
    return build_inputs(obs, acts, rews, prev_action_reward)[:, 1:]
