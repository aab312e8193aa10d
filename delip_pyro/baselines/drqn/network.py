"""The DRQN of Hausknecht & Stone (2015) as the DELIP paper configures it: network, inputs, TD loss.

Network (paper, "Models and Baselines"): two fully connected ReLU layers of 50 units on the
input, an LSTM of 50 units over time, a fully connected ReLU layer of 50 units, and a linear
layer to one Q-value per action (per head: Rewards-Only pretraining has three heads).

Input at step ``t``: the observation ``o_t`` and, because the data come from a random policy
whose actions are not a function of the history, the previous action (one-hot) and the previous
reward (zeros at ``t = 0``; zero throughout reward-free pretraining). The extra inputs are the
``prev_action_reward`` option.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from ...envs import N_ACTIONS, OBS_DIM, SIGNAL_NAMES

CHECKPOINT_KIND = "drqn"
AUX_HEADS = SIGNAL_NAMES  # pretraining head k maximises the observed signal k: left, right, door


@dataclass(frozen=True)
class DRQNConfig:
    """Network and training settings; the defaults are the paper's where it gives them.

    One *epoch* is one gradient update on a mini-batch of ``batch_size`` whole trajectories
    (the paper's "10,000 epochs ... target network every 100 epochs" read as updates).
    """

    hidden: int = 50
    lstm_hidden: int = 50
    prev_action_reward: bool = True
    gamma: float = 0.95  # training discount (evaluation uses the task's gamma = 1)
    learning_rate: float = 1e-3
    batch_size: int = 100
    max_epochs: int = 10_000
    pretrain_max_epochs: int | None = None  # Rewards-Only pretraining; None: max_epochs
    target_update_every: int = 100
    double_dqn: bool = False
    huber: bool = True
    grad_clip: float = 10.0  # max gradient norm; 0 turns clipping off
    sampler: Literal["uniform", "balanced"] = "uniform"
    freeze_body: bool = True  # Rewards-Only: train only the new head on the pretrained body (measured better: docs/findings.md#drqn)
    holdout_fraction: float = 0.1
    eval_every: int = 250  # epochs between held-out TD-loss evaluations
    patience: int = 0  # stop after this many evaluations without improvement; 0: never
    time_limit_s: float = 0.0  # wall-clock limit of one invocation; 0: none
    checkpoint_every: int = 1000

    def __post_init__(self) -> None:
        problems = []
        for name in ("hidden", "lstm_hidden", "batch_size", "target_update_every", "eval_every", "checkpoint_every"):
            if not getattr(self, name) >= 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.max_epochs >= 0:
            problems.append(f"max_epochs must be >= 0, got {self.max_epochs}")
        if self.pretrain_max_epochs is not None and not self.pretrain_max_epochs >= 0:
            problems.append(f"pretrain_max_epochs must be >= 0, got {self.pretrain_max_epochs}")
        if not 0 <= self.gamma < 1:
            problems.append(f"gamma must be in [0, 1) for off-policy Q-learning, got {self.gamma}")
        if not self.learning_rate > 0:
            problems.append(f"learning_rate must be > 0, got {self.learning_rate}")
        if not self.grad_clip >= 0:
            problems.append(f"grad_clip must be >= 0, got {self.grad_clip}")
        if not 0 < self.holdout_fraction < 1:
            problems.append(f"holdout_fraction must be in (0, 1), got {self.holdout_fraction}")
        if not self.patience >= 0 or not self.time_limit_s >= 0:
            problems.append("patience and time_limit_s must be >= 0")
        if self.sampler not in ("uniform", "balanced"):
            problems.append(f"sampler must be 'uniform' or 'balanced', got {self.sampler!r}")
        if problems:
            raise ValueError("invalid DRQNConfig: " + "; ".join(problems))

    @property
    def input_dim(self) -> int:
        return OBS_DIM + (N_ACTIONS + 1 if self.prev_action_reward else 0)

    def to_dict(self) -> dict:
        return asdict(self)


class DRQNNetwork(nn.Module):
    """inputs ``[B, T, input_dim]`` -> Q-values ``[B, T, n_heads, n_actions]`` (and the LSTM state)."""

    def __init__(self, input_dim: int, hidden: int = 50, lstm_hidden: int = 50, n_heads: int = 1,
                 n_actions: int = N_ACTIONS):
        super().__init__()
        self.input_dim, self.n_heads, self.n_actions = input_dim, n_heads, n_actions
        self.encoder = nn.Sequential(nn.Linear(input_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.lstm = nn.LSTM(hidden, lstm_hidden, batch_first=True)
        self.post = nn.Sequential(nn.Linear(lstm_hidden, hidden), nn.ReLU())
        self.head = nn.Linear(hidden, n_heads * n_actions)

    def forward(self, inputs: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None = None):
        h, state = self.lstm(self.encoder(inputs), state)
        q = self.head(self.post(h))
        return q.view(*q.shape[:-1], self.n_heads, self.n_actions), state

    def body_parameters(self):
        """Everything but the final linear layer: what Rewards-Only pretraining transfers."""
        for module in (self.encoder, self.lstm, self.post):
            yield from module.parameters()

    def body_state_dict(self) -> dict:
        return {k: v for k, v in self.state_dict().items() if not k.startswith("head.")}

    def load_body(self, body: dict) -> None:
        missing, unexpected = self.load_state_dict(body, strict=False)
        if unexpected or any(not k.startswith("head.") for k in missing):
            raise ValueError(f"pretrained body does not fit this network: missing {missing}, unexpected {unexpected}")

    def architecture(self) -> dict:
        return {
            "input_dim": self.input_dim,
            "hidden": self.encoder[0].out_features,
            "lstm_hidden": self.lstm.hidden_size,
            "n_heads": self.n_heads,
            "n_actions": self.n_actions,
        }


def network_from_config(config: DRQNConfig, n_heads: int = 1) -> DRQNNetwork:
    """A fresh network of ``config``'s sizes with ``n_heads`` Q heads."""
    return DRQNNetwork(config.input_dim, config.hidden, config.lstm_hidden, n_heads)


def build_inputs(observations, actions, rewards=None, prev_action_reward: bool = True) -> torch.Tensor:
    """Network inputs for whole trajectories: ``o_t``, one-hot ``a_{t-1}``, ``r_{t-1}`` -> ``[B, T, D]``.

    observations ``[B, T, 3]``, actions ``[B, T]``, rewards ``[B, T]`` or None (reward-free: zeros).
    """
    obs = torch.as_tensor(observations, dtype=torch.float32)
    if not prev_action_reward:
        return obs
    act = torch.as_tensor(actions, dtype=torch.long)
    B, T = act.shape
    prev_a = torch.zeros(B, T, N_ACTIONS)
    prev_a[:, 1:] = F.one_hot(act[:, :-1], N_ACTIONS).float()
    prev_r = torch.zeros(B, T, 1)
    if rewards is not None:
        prev_r[:, 1:, 0] = torch.as_tensor(rewards, dtype=torch.float32)[:, :-1]
    return torch.cat([obs, prev_a, prev_r], dim=-1)


def step_input(observation, prev_action: int | None, prev_reward: float, prev_action_reward: bool = True) -> torch.Tensor:
    """The input of one step of one episode (as in :func:`build_inputs`), ``[1, 1, D]``."""
    obs = torch.as_tensor(observation, dtype=torch.float32).reshape(OBS_DIM)
    if not prev_action_reward:
        return obs.view(1, 1, -1)
    prev_a = torch.zeros(N_ACTIONS)
    if prev_action is not None:
        prev_a[int(prev_action)] = 1.0
    return torch.cat([obs, prev_a, torch.tensor([float(prev_reward)])]).view(1, 1, -1)


def auxiliary_rewards(observations) -> torch.Tensor:
    """Pretraining rewards: head k's reward for the action at ``t`` is signal k of ``o_{t+1}``.

    observations ``[B, T, 3]`` -> ``[B, T - 1, 3]`` (the last action has no next observation).
    """
    obs = torch.as_tensor(observations, dtype=torch.float32)
    return obs[:, 1:, :]


def td_loss(q_online: torch.Tensor, q_target: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor,
            gamma: float, double_dqn: bool = False, huber: bool = True) -> torch.Tensor:
    """Bootstrapped sequential Q-learning loss over whole trajectories.

    q_online, q_target ``[B, T, H, A]`` (online and target network on the same sequences),
    actions ``[B, T]``, rewards ``[B, L, H]`` with ``L <= T``: transitions ``t < L`` count, and the
    last one (``t = L - 1``, the end of the episode or of the data) is terminal: no bootstrap.
    Target ``y_t = r_t + gamma * max_a Q_target(t + 1, a)`` (Double DQN: the online network picks
    ``a``). Returns the loss averaged over batch and time, summed over heads.
    """
    B, L, H = rewards.shape
    index = actions[:, :L].long().view(B, L, 1, 1).expand(B, L, H, 1)
    q_taken = q_online[:, :L].gather(-1, index).squeeze(-1)
    with torch.no_grad():
        q_next = q_target[:, 1:L]
        if double_dqn:
            best = q_online[:, 1:L].argmax(-1, keepdim=True)
            v_next = q_next.gather(-1, best).squeeze(-1)
        else:
            v_next = q_next.max(-1).values
        v_next = torch.cat([v_next, torch.zeros(B, 1, H)], dim=1)
        y = rewards + gamma * v_next
    err = q_taken - y
    per = F.huber_loss(q_taken, y, reduction="none", delta=1.0) if huber else 0.5 * err**2
    return per.mean(dim=(0, 1)).sum()

