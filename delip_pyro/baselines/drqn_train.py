"""Off-policy DRQN training on an offline trajectory dataset, with resumable atomic checkpoints.

Two stages share one loop:
- ``"train"``: the real reward (Full-Env, or the second step of Rewards-Only), one Q head;
- ``"pretrain"``: Rewards-Only pretraining on a reward-free dataset, three heads that maximise
  the observed ``left``, ``right`` and ``door`` signals (:data:`~.drqn.AUX_HEADS`).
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

from ..checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from ..data import BalancedBatchSampler, DatasetError, TrajectoryDataset
from ..io import run_metadata
from .drqn import (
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


class TrainingError(ValueError):
    """A training run that cannot start or continue; the message names the problem."""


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
    if config.sampler == "balanced" and stage.returns is not None:
        return BalancedBatchSampler(stage.returns, config.batch_size, n_bins=5, seed=seed)
    return _UniformSampler(stage.n, config.batch_size, seed)


def _seeded_network(config: DRQNConfig, n_heads: int, seed: int) -> DRQNNetwork:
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
    t_start = time.perf_counter()
    max_epochs = config.max_epochs if stage == "train" or config.pretrain_max_epochs is None else config.pretrain_max_epochs
    n_heads = len(AUX_HEADS) if stage == "pretrain" else 1
    fingerprint = data_fingerprint(data)
    train_data, held_data = data.split(config.holdout_fraction, seed)
    train_t, held_t = stage_data(train_data, stage, config), stage_data(held_data, stage, config)

    net = _seeded_network(config, n_heads, seed)
    if init_body is not None:
        net.load_body(init_body)
    target = copy.deepcopy(net)
    target.requires_grad_(False)
    if config.freeze_body and init_body is not None:
        for p in net.body_parameters():
            p.requires_grad_(False)
    trainable = [p for p in net.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(trainable, lr=config.learning_rate)
    sampler = _make_sampler(train_t, config, seed)
    epoch, history, best, since_best, stop_reason, elapsed_before = 0, [], math.inf, 0, "", 0.0

    out = Path(out) if out is not None else None
    if resume:
        if out is None or not out.exists():
            raise TrainingError(f"{out}: nothing to resume")
        state = load_checkpoint(out, CHECKPOINT_KIND)
        _check_resumable(state, out, stage, config, seed, fingerprint)
        net.load_state_dict(state["online"])
        target.load_state_dict(state["target"])
        optimizer.load_state_dict(state["optimizer"])
        sampler.load_state_dict(state["sampler"])
        epoch, history = state["epoch"], state["history"]
        best, since_best = state["best_heldout_loss"], state["since_best"]
        elapsed_before = state["seconds"]
        pretrained_from = state.get("pretrained_from")
        if state["stop_reason"] == "early_stopping" and config.patience and since_best >= config.patience:
            stop_reason = "early_stopping"

    def heldout_loss() -> float:
        with torch.no_grad():
            q_on, _ = net(held_t.inputs)
            q_tg, _ = target(held_t.inputs)
            return float(td_loss(q_on, q_tg, held_t.actions, held_t.rewards, config.gamma, config.double_dqn, config.huber))

    def save(finished: bool) -> None:
        if out is None:
            return
        save_checkpoint(out, CHECKPOINT_KIND, {
            "stage": stage,
            "heads": list(AUX_HEADS) if stage == "pretrain" else ["reward"],
            "architecture": net.architecture(),
            "prev_action_reward": config.prev_action_reward,
            "config": config.to_dict(),
            "env": data.env_config.to_dict(),
            "seed": seed,
            "epoch": epoch,
            "finished": finished,
            "stop_reason": stop_reason,
            "seconds": elapsed_before + time.perf_counter() - t_start,
            "online": net.state_dict(),
            "target": target.state_dict(),
            "optimizer": optimizer.state_dict(),
            "sampler": sampler.state_dict(),
            "history": history,
            "best_heldout_loss": best,
            "since_best": since_best,
            "data_fingerprint": fingerprint,
            "data_episodes": data.n_episodes,
            "pretrained_from": pretrained_from,
            "metadata": run_metadata(seed, config.to_dict(), stage=stage, **(extra_metadata or {})),
        })

    bar = tqdm(total=max_epochs, initial=min(epoch, max_epochs), unit="epoch", desc=f"drqn {stage}",
               disable=not progress, dynamic_ncols=True, mininterval=0.5)
    running, n_running = 0.0, 0
    t_loop = time.perf_counter()  # the time limit counts training, not data preparation
    try:
        while not stop_reason:
            if epoch >= max_epochs:
                stop_reason = "max_epochs"
                break
            if config.time_limit_s and time.perf_counter() - t_loop >= config.time_limit_s:
                stop_reason = "time_limit"
                break
            inputs, actions, rewards = train_t.batch(sampler.sample())
            q_on, _ = net(inputs)
            with torch.no_grad():
                q_tg, _ = target(inputs)
            loss = td_loss(q_on, q_tg, actions, rewards, config.gamma, config.double_dqn, config.huber)
            if not torch.isfinite(loss):
                raise TrainingError(f"the TD loss became {float(loss)} at epoch {epoch + 1}; "
                                    "the last checkpoint is kept (try a lower learning rate)")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip:
                torch.nn.utils.clip_grad_norm_(trainable, config.grad_clip)
            optimizer.step()
            epoch += 1
            running, n_running = running + loss.item(), n_running + 1
            if epoch % config.target_update_every == 0:
                target.load_state_dict(net.state_dict())
            if epoch % config.eval_every == 0 or epoch == max_epochs:
                held = heldout_loss()
                history.append({"epoch": epoch, "train_loss": running / n_running, "heldout_loss": held,
                                "seconds": round(elapsed_before + time.perf_counter() - t_start, 3)})
                bar.set_postfix(loss=f"{running / n_running:.4f}", heldout=f"{held:.4f}")
                running, n_running = 0.0, 0
                if held < best * (1 - 1e-3):
                    best, since_best = held, 0
                else:
                    since_best += 1
                if config.patience and since_best >= config.patience:
                    stop_reason = "early_stopping"
            elif epoch % 25 == 0:
                bar.set_postfix(loss=f"{running / n_running:.4f}")
            if epoch % config.checkpoint_every == 0 and not stop_reason:
                save(finished=False)
            bar.update(1)
    finally:
        bar.close()
    finished = stop_reason in ("max_epochs", "early_stopping")
    save(finished)
    return TrainResult(out, stage, epoch, stop_reason, finished, elapsed_before + time.perf_counter() - t_start,
                       best, history, net)

