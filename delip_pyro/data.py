"""Trajectory data: random-policy collection, the dataset file format, balanced mini-batches, and
the tensor view of a dataset that model learning reads (torch is imported only by :func:`data_tensors`).

A trajectory holds, per step ``t``: the observation ``o_t`` seen before acting, the action
``a_t`` and the reward ``r_t`` it earned, and (for diagnostics only, never for learning) the
true position ``x_t`` at which ``o_t`` was emitted.
"""

from __future__ import annotations

import json
import os
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .envs import N_ACTIONS, OBS_DIM, DoorsConfig, DoorsPOMDP
from .io import atomic_path

SCHEMA_VERSION = 1
_ARRAYS = ("observations", "actions", "rewards", "positions")


class DatasetError(ValueError):
    """A dataset file that cannot be used; the message names the file and the problem."""


@dataclass
class TrajectoryDataset:
    """Trajectories of the robot-doors task (or of any task with ``K`` signals and ``A`` actions).

    observations ``[N, T, K]`` float32, actions ``[N, T]`` int64 in ``0..A-1``, rewards ``[N, T]``
    float32 or ``None`` (a reward-free dataset, for pretraining), positions ``[N, T]`` float32.
    ``K`` and ``A`` are ``metadata["obs_dim"]`` and ``metadata["n_actions"]``, the doors task's 3 and 3
    when absent.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray | None
    positions: np.ndarray
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        problem = _check_arrays(self.observations, self.actions, self.rewards, self.positions, self.obs_dim, self.n_actions)
        if problem:
            raise DatasetError(f"invalid dataset: {problem}")

    @property
    def n_episodes(self) -> int:
        return self.observations.shape[0]

    @property
    def n_steps(self) -> int:
        return self.observations.shape[1]

    @property
    def obs_dim(self) -> int:
        """Signals per observation, ``K`` (the doors task's unless the metadata say otherwise)."""
        return int(self.metadata.get("obs_dim", OBS_DIM))

    @property
    def n_actions(self) -> int:
        """Actions of the task, ``A`` (the doors task's unless the metadata say otherwise)."""
        return int(self.metadata.get("n_actions", N_ACTIONS))

    @property
    def has_rewards(self) -> bool:
        return self.rewards is not None

    @property
    def env_config(self) -> DoorsConfig:
        return DoorsConfig.from_dict(self.metadata.get("env", {}))

    def returns(self) -> np.ndarray:
        """Cumulative (undiscounted) reward of each episode, ``[N]``."""
        if self.rewards is None:
            raise DatasetError("this dataset holds no rewards")
        return self.rewards.sum(axis=1)

    def subset(self, index) -> "TrajectoryDataset":
        """The episodes at ``index`` (a slice, an integer array or a boolean mask)."""
        meta = dict(self.metadata, parent_episodes=self.n_episodes)
        return TrajectoryDataset(
            self.observations[index],
            self.actions[index],
            None if self.rewards is None else self.rewards[index],
            self.positions[index],
            meta,
        )

    def without_rewards(self) -> "TrajectoryDataset":
        """The same trajectories with the rewards removed (reward-free pretraining data)."""
        return TrajectoryDataset(self.observations, self.actions, None, self.positions, dict(self.metadata))

    def split(self, holdout_fraction: float, seed: int = 0) -> tuple["TrajectoryDataset", "TrajectoryDataset"]:
        """A random (train, held-out) split of the episodes; at least one episode in each."""
        if not 0 < holdout_fraction < 1:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {holdout_fraction}")
        if self.n_episodes < 2:
            raise DatasetError("a dataset of fewer than 2 episodes cannot be split")
        perm = np.random.default_rng(seed).permutation(self.n_episodes)
        k = int(np.clip(round(holdout_fraction * self.n_episodes), 1, self.n_episodes - 1))
        return self.subset(np.sort(perm[k:])), self.subset(np.sort(perm[:k]))

    # --- files -----------------------------------------------------------------------------
    def save(self, path: str | os.PathLike, overwrite: bool = False) -> Path:
        """Write the dataset as ``.npz`` atomically (temp file, then rename)."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path}: already exists (pass overwrite=True, or --force, to replace it)")
        arrays = {
            "observations": self.observations,
            "actions": self.actions,
            "positions": self.positions,
        }
        if self.rewards is not None:
            arrays["rewards"] = self.rewards
        meta = dict(self.metadata, schema_version=SCHEMA_VERSION)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, metadata_json=np.array(json.dumps(meta)), **arrays)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TrajectoryDataset":
        """Read and validate a dataset; any problem raises :class:`DatasetError` naming the file."""
        path = Path(path)
        if not path.is_file():
            raise DatasetError(f"{path}: no such dataset file")
        try:
            with np.load(path, allow_pickle=False) as z:
                contents = {k: z[k] for k in z.files}
        except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as e:
            raise DatasetError(f"{path}: not a readable delip dataset (.npz): {e}") from None
        if "metadata_json" not in contents:
            raise DatasetError(f"{path}: not a delip dataset: it has no metadata_json entry")
        try:
            meta = json.loads(str(contents["metadata_json"]))
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: its metadata is not valid JSON: {e}") from None
        version = meta.get("schema_version")
        if not isinstance(version, int):
            raise DatasetError(f"{path}: its metadata has no integer schema_version")
        if version > SCHEMA_VERSION:
            raise DatasetError(
                f"{path}: schema version {version} is newer than this delip-pyro ({__version__}) "
                f"reads (up to {SCHEMA_VERSION}); upgrade the package"
            )
        missing = [k for k in ("observations", "actions", "positions") if k not in contents]
        if missing:
            raise DatasetError(f"{path}: missing arrays {missing}")
        problem = _check_arrays(
            contents["observations"], contents["actions"], contents.get("rewards"), contents["positions"],
            int(meta.get("obs_dim", OBS_DIM)), int(meta.get("n_actions", N_ACTIONS)),
        )
        if problem:
            raise DatasetError(f"{path}: {problem}")
        return cls(
            contents["observations"],
            contents["actions"],
            contents.get("rewards"),
            contents["positions"],
            meta,
        )

    def summary(self) -> dict:
        """Episodes, steps, reward statistics and metadata, for ``delip info``."""
        out = {"episodes": self.n_episodes, "steps": self.n_steps, "has_rewards": self.has_rewards}
        counts = np.bincount(self.actions.ravel(), minlength=self.n_actions)
        out["action_fractions"] = (counts / max(1, counts.sum())).round(4).tolist()
        if self.rewards is not None:
            ret = self.returns()
            out["return_mean"] = float(ret.mean())
            out["return_std"] = float(ret.std())
            out["return_min"] = float(ret.min())
            out["return_max"] = float(ret.max())
            out["positive_reward_steps"] = int((self.rewards > 0).sum())
            out["negative_reward_steps"] = int((self.rewards < 0).sum())
        out["metadata"] = self.metadata
        return out


def _check_arrays(obs, actions, rewards, positions, obs_dim: int = OBS_DIM, n_actions: int = N_ACTIONS) -> str | None:
    """The first problem with a set of arrays (``obs_dim`` signals, actions in ``0..n_actions-1``),
    or None when they form a valid dataset."""
    if obs.ndim != 3 or obs.shape[2] != obs_dim:
        return f"observations must have shape [N, T, {obs_dim}], got {list(obs.shape)}"
    n, t = obs.shape[:2]
    if n < 1 or t < 1:
        return f"a dataset needs at least one episode of one step, got shape {list(obs.shape)}"
    named = {"actions": actions, "positions": positions}
    if rewards is not None:
        named["rewards"] = rewards
    for name, arr in named.items():
        if arr.shape != (n, t):
            return f"{name} must have shape [N, T] = {[n, t]} like the observations, got {list(arr.shape)}"
    if not np.issubdtype(actions.dtype, np.integer):
        return f"actions must be integers, got dtype {actions.dtype}"
    bad = (actions < 0) | (actions >= n_actions)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        return f"actions must lie in 0..{n_actions - 1}; episode {i}, step {j} holds {actions[i, j]}"
    floats = {"observations": obs, "positions": positions}
    if rewards is not None:
        floats["rewards"] = rewards
    for name, arr in floats.items():
        if not np.issubdtype(arr.dtype, np.floating):
            return f"{name} must be floating point, got dtype {arr.dtype}"
        if not np.isfinite(arr).all():
            idx = np.argwhere(~np.isfinite(arr))[0]
            return f"{name} contain NaN or infinite values (first at index {idx.tolist()})"
    return None


def collect_random(
    n_episodes: int,
    seed: int,
    config: DoorsConfig | None = None,
    n_steps: int | None = None,
) -> TrajectoryDataset:
    """Run the uniform random policy on ``n_episodes`` robots at once (one vectorised loop over time)."""
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    config = config or DoorsConfig()
    T = config.horizon if n_steps is None else n_steps
    if T < 1:
        raise ValueError(f"n_steps must be >= 1, got {T}")
    rng = np.random.default_rng(seed)
    acts = rng.integers(0, N_ACTIONS, size=(n_episodes, T))
    x0 = DoorsPOMDP(config).sample_initial(n_episodes, rng)
    return _roll_out(config, x0, acts, rng, seed, "uniform_random")


def roll_out(x0, actions, seed: int, config: DoorsConfig | None = None) -> TrajectoryDataset:
    """Episodes of the true task from given starts ``x0 [n]`` under given ``actions [n, T]`` (an
    open-loop policy): for hand-picked test cases and illustrations."""
    actions = np.asarray(actions, dtype=np.int64)
    x0 = np.asarray(x0, dtype=np.float64)
    if actions.ndim != 2 or x0.shape != actions.shape[:1]:
        raise ValueError(f"roll_out needs x0 [n] and actions [n, T]; got {list(x0.shape)} and {list(actions.shape)}")
    return _roll_out(config or DoorsConfig(), x0, actions, np.random.default_rng(seed), seed, "given_actions")


def _roll_out(config: DoorsConfig, x: np.ndarray, acts: np.ndarray, rng: np.random.Generator, seed: int, policy: str) -> TrajectoryDataset:
    pomdp = DoorsPOMDP(config)
    n, T = acts.shape
    obs = np.empty((n, T, OBS_DIM), np.float32)
    rews = np.empty((n, T), np.float32)
    pos = np.empty((n, T), np.float32)
    o = pomdp.observe(x, rng)
    for t in range(T):
        obs[:, t], pos[:, t] = o, x
        x, o, r = pomdp.step(x, acts[:, t], rng)
        rews[:, t] = r
    meta = {
        "env": config.to_dict(),
        "seed": seed,
        "policy": policy,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "package_version": __version__,
    }
    return TrajectoryDataset(obs, acts.astype(np.int64), rews, pos, meta)


class BalancedBatchSampler:
    """The paper's mini-batches: equal numbers of episodes from each of ``n_bins`` return bins.

    Episode returns are quantised uniformly between their minimum and maximum; empty bins are
    skipped and the batch is shared among the others (the remainder goes to random bins). Within
    a bin, episodes are drawn without replacement while the bin has enough of them.
    """

    def __init__(self, returns: np.ndarray, batch_size: int, n_bins: int = 5, seed: int = 0):
        returns = np.asarray(returns, dtype=np.float64)
        if returns.ndim != 1 or returns.size == 0:
            raise ValueError("returns must be a non-empty 1-D array")
        if batch_size < 1 or n_bins < 1:
            raise ValueError(f"batch_size and n_bins must be >= 1, got {batch_size} and {n_bins}")
        self.batch_size = batch_size
        self.n_bins = n_bins
        self.bin_of = quantise_returns(returns, n_bins)
        self.bins = [np.flatnonzero(self.bin_of == b) for b in range(n_bins)]
        self.nonempty = [b for b in range(n_bins) if self.bins[b].size > 0]
        self.rng = np.random.default_rng(seed)
        self.n_episodes = returns.size

    def __len__(self) -> int:
        """Batches per epoch: enough to visit as many episodes as the dataset holds."""
        return max(1, -(-self.n_episodes // self.batch_size))

    def per_bin_counts(self) -> np.ndarray:
        """How many episodes the next batch takes from each bin, ``[n_bins]``."""
        counts = np.zeros(self.n_bins, dtype=int)
        k = len(self.nonempty)
        base, extra = divmod(self.batch_size, k)
        counts[self.nonempty] = base
        if extra:
            counts[self.rng.choice(self.nonempty, size=extra, replace=False)] += 1
        return counts

    def sample(self) -> np.ndarray:
        """One mini-batch of episode indices, ``[batch_size]``."""
        picks = []
        for b, c in enumerate(self.per_bin_counts()):
            if c:
                members = self.bins[b]
                picks.append(self.rng.choice(members, size=c, replace=c > members.size))
        return self.rng.permutation(np.concatenate(picks))

    def __iter__(self):
        for _ in range(len(self)):
            yield self.sample()

    def stratified_weights(self, idx: np.ndarray) -> np.ndarray:
        """Per-episode weights ``[B]`` of the batch ``idx``: each episode's bin's share of the data over
        its share of the batch. They average 1, and the weighted batch sum is an unbiased estimate of
        the whole data's (stratified sampling), where the unweighted one overweights the rare bins."""
        bins = self.bin_of[np.asarray(idx)]
        in_batch = np.bincount(bins, minlength=self.n_bins)[bins]
        in_data = np.bincount(self.bin_of, minlength=self.n_bins)[bins]
        return (in_data / self.n_episodes) / (in_batch / bins.size)

    def state_dict(self) -> dict:
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]


def data_tensors(data: TrajectoryDataset, device="cpu", with_rewards: bool = True):
    """``(observations [N, T, K], actions [N, T] long, rewards [N, T] or None)`` as torch tensors."""
    import torch

    obs = torch.as_tensor(data.observations, dtype=torch.float32, device=device)
    act = torch.as_tensor(data.actions, dtype=torch.long, device=device)
    rew = None
    if with_rewards and data.rewards is not None:
        rew = torch.as_tensor(data.rewards, dtype=torch.float32, device=device)
    return obs, act, rew


def quantise_returns(returns: np.ndarray, n_bins: int) -> np.ndarray:
    """Bin index of each return in ``n_bins`` equal-width bins over [min, max], ``[N]``."""
    returns = np.asarray(returns, dtype=np.float64)
    lo, hi = returns.min(), returns.max()
    if hi <= lo:
        return np.zeros(returns.shape, dtype=int)
    edges = np.linspace(lo, hi, n_bins + 1)
    return np.clip(np.searchsorted(edges, returns, side="right") - 1, 0, n_bins - 1)
