"""Off-policy DRQN training on an offline trajectory dataset, with resumable atomic checkpoints.

Two stages share one loop:
- ``"train"``: the real reward (Full-Env, or the second step of Rewards-Only), one Q head;
- ``"pretrain"``: Rewards-Only pretraining on a reward-free dataset, three heads that maximise
  the observed ``left``, ``right`` and ``door`` signals (:data:`~.network.AUX_HEADS`).
Every epoch is one gradient update on a mini-batch of whole trajectories, each replayed as one
sequence from a zero LSTM state (Hausknecht & Stone's bootstrapped sequential updates).
"""

from __future__ import annotations

import copy
import hashlib
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from ...checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from ...data import BalancedBatchSampler, DatasetError, TrajectoryDataset
from ...errors import TrainingError
from ...io import run_metadata
from .network import (
    AUX_HEADS,
    CHECKPOINT_KIND,
    DRQNConfig,
    DRQNNetwork,
    auxiliary_rewards,
    build_inputs,
    network_from_config,
    td_loss,
)

STAGES = ("pretrain", "train")
# Budget settings may change when a run is resumed; every other setting must match.
BUDGET_FIELDS = ("max_epochs", "pretrain_max_epochs", "time_limit_s", "patience", "checkpoint_every")


@dataclass
class StageData:
    """One stage's tensors: inputs ``[N, T, D]``, actions ``[N, T]``, rewards ``[N, L, H]``."""

    inputs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    returns: np.ndarray | None  # per-episode return, for the balanced sampler (train stage only)

    @property
    def n(self) -> int:
        return self.inputs.shape[0]

    def batch(self, idx: np.ndarray):
        i = torch.as_tensor(idx, dtype=torch.long)
        return self.inputs[i], self.actions[i], self.rewards[i]


def stage_data(data: TrajectoryDataset, stage: str, config: DRQNConfig) -> StageData:
    """Tensors for ``stage`` from ``data``; the pretraining stage ignores any rewards in it."""
    if stage not in STAGES:
        raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
    actions = torch.as_tensor(data.actions, dtype=torch.long)
    if stage == "pretrain":
        if data.n_steps < 2:
            raise DatasetError("pretraining needs trajectories of at least 2 steps")
        inputs = build_inputs(data.observations, data.actions, None, config.prev_action_reward)
        return StageData(inputs, actions, auxiliary_rewards(data.observations), None)
    if not data.has_rewards:
        raise DatasetError(
            "this dataset holds no rewards: train the real reward on a dataset with rewards "
            "(a reward-free dataset is for Rewards-Only pretraining)"
        )
    inputs = build_inputs(data.observations, data.actions, data.rewards, config.prev_action_reward)
    rewards = torch.as_tensor(data.rewards, dtype=torch.float32)[..., None]
    return StageData(inputs, actions, rewards, data.returns())


def data_fingerprint(data: TrajectoryDataset) -> str:
    """A short hash of a dataset's arrays, so that a resumed run is known to see the same data."""
    h = hashlib.sha1()
    for arr in (data.observations, data.actions, data.rewards):
        if arr is not None:
            h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()[:16]


class _UniformSampler:
    """Mini-batches of distinct episodes drawn uniformly (all of them when fewer than a batch)."""

    def __init__(self, n: int, batch_size: int, seed: int):
        self.n, self.batch_size = n, min(batch_size, n)
        self.rng = np.random.default_rng(seed)

    def sample(self) -> np.ndarray:
        return self.rng.choice(self.n, size=self.batch_size, replace=False)

    def state_dict(self) -> dict:
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]


@dataclass
class TrainResult:
    """What a training stage did: where it stopped and why, and its loss history."""

    path: Path | None
    stage: str
    epochs: int
    stop_reason: str
    finished: bool
    seconds: float
    best_heldout_loss: float
    history: list = field(default_factory=list)
    network: DRQNNetwork | None = None


def _make_sampler(stage: StageData, config: DRQNConfig, seed: int):
    """The stage's mini-batch sampler: balanced over return bins (train stage, if asked) or uniform."""
    if config.sampler == "balanced" and stage.returns is not None:
        return BalancedBatchSampler(stage.returns, config.batch_size, n_bins=5, seed=seed)
    return _UniformSampler(stage.n, config.batch_size, seed)


def _seeded_network(config: DRQNConfig, n_heads: int, seed: int) -> DRQNNetwork:
    """A fresh network initialised from ``seed``, leaving the global torch RNG as it was."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return network_from_config(config, n_heads)


def pretrained_body(path: str | os.PathLike, config: DRQNConfig) -> dict:
    """The body (all layers but the heads) of a pretraining checkpoint, checked against ``config``.

    A run that stopped on its time limit counts as done (the limit is its budget); one whose last
    checkpoint was a periodic one (it was interrupted) does not.
    """
    state = load_checkpoint(path, CHECKPOINT_KIND)
    if state.get("stage") != "pretrain":
        raise CheckpointError(f"{path}: is a {state.get('stage')!r} DRQN checkpoint, expected a 'pretrain' one")
    if not state.get("stop_reason"):  # a periodic checkpoint of a run that was interrupted
        raise CheckpointError(f"{path}: its pretraining was interrupted (resume it first)")
    arch = state["architecture"]
    want = network_from_config(config).architecture()
    for key in ("input_dim", "hidden", "lstm_hidden"):
        if arch[key] != want[key]:
            raise CheckpointError(
                f"{path}: pretrained network has {key}={arch[key]}, this configuration needs {want[key]} "
                "(hidden, lstm_hidden and prev_action_reward must match the pretraining run)"
            )
    return {k: v for k, v in state["online"].items() if not k.startswith("head.")}


def _check_resumable(state: dict, path: Path, stage: str, config: DRQNConfig, seed: int, fingerprint: str) -> None:
    """Refuse to resume a checkpoint of another stage, seed, dataset or (non-budget) settings."""
    if state.get("stage") != stage:
        raise TrainingError(f"{path}: holds a {state.get('stage')!r} stage, cannot resume it as {stage!r}")
    if state["seed"] != seed:
        raise TrainingError(f"{path}: was trained with --seed {state['seed']}, not {seed}")
    if state["data_fingerprint"] != fingerprint:
        raise TrainingError(f"{path}: was trained on a different dataset (fingerprint {state['data_fingerprint']})")
    old = {k: v for k, v in state["config"].items() if k not in BUDGET_FIELDS}
    new = {k: v for k, v in config.to_dict().items() if k not in BUDGET_FIELDS}
    diff = sorted(k for k in new if old.get(k) != new[k])
    if diff:
        raise TrainingError(f"{path}: settings differ from the run being resumed: {diff}")


def train_stage(
    data: TrajectoryDataset,
    config: DRQNConfig,
    seed: int,
    stage: str = "train",
    out: str | os.PathLike | None = None,
    resume: bool = False,
    init_body: dict | None = None,
    pretrained_from: str | None = None,
    progress: bool = True,
    extra_metadata: dict | None = None,
) -> TrainResult:
    """Train one stage on ``data`` (split into train / held-out by ``seed``) and checkpoint to ``out``.

    ``resume=True`` continues the run saved at ``out`` exactly (same seed, data and settings; the
    budget settings may grow). ``init_body`` starts the network from a pretrained body.
    """
    run = _StageRun(data, config, seed, stage, out, init_body, pretrained_from, extra_metadata)
    if resume:
        run.restore()
    run.train(progress)
    return run.finish()


class _StageRun:
    """One stage's training: the network and its target, optimizer, sampler and progress, in named steps."""

    def __init__(self, data: TrajectoryDataset, config: DRQNConfig, seed: int, stage: str, out, init_body: dict | None,
                 pretrained_from: str | None, extra_metadata: dict | None):
        self.t_start = time.perf_counter()
        self.data, self.config, self.seed, self.stage = data, config, seed, stage
        self.max_epochs = config.max_epochs if stage == "train" or config.pretrain_max_epochs is None else config.pretrain_max_epochs
        self.fingerprint = data_fingerprint(data)
        train_data, held_data = data.split(config.holdout_fraction, seed)
        self.train_t, self.held_t = stage_data(train_data, stage, config), stage_data(held_data, stage, config)
        self._build_networks(init_body)
        self.sampler = _make_sampler(self.train_t, config, seed)
        self.epoch, self.history, self.best, self.since_best, self.stop_reason, self.elapsed_before = 0, [], math.inf, 0, "", 0.0
        self.running, self.n_running = 0.0, 0  # the training loss since the last evaluation
        self.pretrained_from, self.extra_metadata = pretrained_from, extra_metadata
        self.out = Path(out) if out is not None else None

    def _build_networks(self, init_body: dict | None) -> None:
        """The seeded online network (from ``init_body`` if given, its body then frozen if configured),
        its target copy, and Adam on what is left trainable."""
        n_heads = len(AUX_HEADS) if self.stage == "pretrain" else 1
        self.net = _seeded_network(self.config, n_heads, self.seed)
        if init_body is not None:
            self.net.load_body(init_body)
        self.target = copy.deepcopy(self.net)
        self.target.requires_grad_(False)
        if self.config.freeze_body and init_body is not None:
            for p in self.net.body_parameters():
                p.requires_grad_(False)
        self.trainable = [p for p in self.net.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.trainable, lr=self.config.learning_rate)

    def restore(self) -> None:
        """Continue the run saved at ``out`` (checked to be the same run), exactly where it stopped."""
        if self.out is None or not self.out.exists():
            raise TrainingError(f"{self.out}: nothing to resume")
        state = load_checkpoint(self.out, CHECKPOINT_KIND)
        _check_resumable(state, self.out, self.stage, self.config, self.seed, self.fingerprint)
        self.net.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.sampler.load_state_dict(state["sampler"])
        self.epoch, self.history = state["epoch"], state["history"]
        self.best, self.since_best = state["best_heldout_loss"], state["since_best"]
        self.elapsed_before = state["seconds"]
        self.pretrained_from = state.get("pretrained_from")
        if state["stop_reason"] == "early_stopping" and self.config.patience and self.since_best >= self.config.patience:
            self.stop_reason = "early_stopping"

    def train(self, progress: bool) -> None:
        """Updates until the epoch budget, the time limit or early stopping ends the stage."""
        bar = tqdm(total=self.max_epochs, initial=min(self.epoch, self.max_epochs), unit="epoch", desc=f"drqn {self.stage}",
                   disable=not progress, dynamic_ncols=True, mininterval=0.5)
        t_loop = time.perf_counter()  # the time limit counts training, not data preparation
        try:
            while not self.stop_reason:
                self.stop_reason = self._budget_spent(t_loop)
                if self.stop_reason:
                    break
                self._update()
                self._after_update(bar)
                bar.update(1)
        finally:
            bar.close()

    def _budget_spent(self, t_loop: float) -> str:
        """``"max_epochs"`` or ``"time_limit"`` when that budget is used up, else ``""``."""
        if self.epoch >= self.max_epochs:
            return "max_epochs"
        if self.config.time_limit_s and time.perf_counter() - t_loop >= self.config.time_limit_s:
            return "time_limit"
        return ""

    def _update(self) -> None:
        """One gradient update on a mini-batch of whole trajectories (an epoch, in the paper's words)."""
        c = self.config
        inputs, actions, rewards = self.train_t.batch(self.sampler.sample())
        q_on, _ = self.net(inputs)
        with torch.no_grad():
            q_tg, _ = self.target(inputs)
        loss = td_loss(q_on, q_tg, actions, rewards, c.gamma, c.double_dqn, c.huber)
        if not torch.isfinite(loss):
            raise TrainingError(f"the TD loss became {float(loss)} at epoch {self.epoch + 1}; "
                                "the last checkpoint is kept (try a lower learning rate)")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if c.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.trainable, c.grad_clip)
        self.optimizer.step()
        self.epoch += 1
        self.running, self.n_running = self.running + loss.item(), self.n_running + 1

    def _after_update(self, bar) -> None:
        """The periodic work after an update: the target's copy, the held-out evaluation, the checkpoint."""
        c = self.config
        if self.epoch % c.target_update_every == 0:
            self.target.load_state_dict(self.net.state_dict())
        if self.epoch % c.eval_every == 0 or self.epoch == self.max_epochs:
            self._evaluate(bar)
        elif self.epoch % 25 == 0:
            bar.set_postfix(loss=f"{self.running / self.n_running:.4f}")
        if self.epoch % c.checkpoint_every == 0 and not self.stop_reason:
            self.save(finished=False)

    def _evaluate(self, bar) -> None:
        """Record the held-out TD loss, and stop early after ``patience`` evaluations without improvement."""
        held = self.heldout_loss()
        self.history.append({"epoch": self.epoch, "train_loss": self.running / self.n_running, "heldout_loss": held,
                             "seconds": round(self.seconds(), 3)})
        bar.set_postfix(loss=f"{self.running / self.n_running:.4f}", heldout=f"{held:.4f}")
        self.running, self.n_running = 0.0, 0
        if held < self.best * (1 - 1e-3):
            self.best, self.since_best = held, 0
        else:
            self.since_best += 1
        if self.config.patience and self.since_best >= self.config.patience:
            self.stop_reason = "early_stopping"

    def heldout_loss(self) -> float:
        """The TD loss of the held-out trajectories under the current network and target."""
        c, held = self.config, self.held_t
        with torch.no_grad():
            q_on, _ = self.net(held.inputs)
            q_tg, _ = self.target(held.inputs)
            return float(td_loss(q_on, q_tg, held.actions, held.rewards, c.gamma, c.double_dqn, c.huber))

    def seconds(self) -> float:
        """Seconds this stage has trained, over every invocation."""
        return self.elapsed_before + time.perf_counter() - self.t_start

    def save(self, finished: bool) -> None:
        """Write the stage's checkpoint atomically (nothing without ``out``)."""
        if self.out is None:
            return
        c = self.config
        save_checkpoint(self.out, CHECKPOINT_KIND, {
            "stage": self.stage,
            "heads": list(AUX_HEADS) if self.stage == "pretrain" else ["reward"],
            "architecture": self.net.architecture(),
            "prev_action_reward": c.prev_action_reward,
            "config": c.to_dict(),
            "env": self.data.env_config.to_dict(),
            "seed": self.seed,
            "epoch": self.epoch,
            "finished": finished,
            "stop_reason": self.stop_reason,
            "seconds": self.seconds(),
            "online": self.net.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "sampler": self.sampler.state_dict(),
            "history": self.history,
            "best_heldout_loss": self.best,
            "since_best": self.since_best,
            "data_fingerprint": self.fingerprint,
            "data_episodes": self.data.n_episodes,
            "pretrained_from": self.pretrained_from,
            "metadata": run_metadata(self.seed, c.to_dict(), stage=self.stage, **(self.extra_metadata or {})),
        })

    def finish(self) -> TrainResult:
        """The final checkpoint (finished unless the time limit stopped it) and the stage's result."""
        finished = self.stop_reason in ("max_epochs", "early_stopping")
        self.save(finished)
        return TrainResult(self.out, self.stage, self.epoch, self.stop_reason, finished, self.seconds(),
                           self.best, self.history, self.net)
