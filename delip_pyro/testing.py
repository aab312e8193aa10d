"""Reference fixtures for tests and benchmarks: models of the doors task that are known to be right.

:class:`DoorsReferenceModel` is a hand-written fitted model (latent = position) that the planner can
be checked with against the Oracle; :func:`fit_reference_model` makes a 1-D ``DelipModel`` such a
model, to test guides and posteriors apart from model learning, and :func:`embed_in_first_coordinate`
puts one in the first coordinate of a larger latent.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import nn

from .data import TrajectoryDataset
from .envs import DoorsConfig


class DoorsReferenceModel(nn.Module):
    """A hand-written "fitted model" of the true doors task (latent = position), for tests and benchmarks.

    It follows :class:`FittedModel`, so DELIP's planner can be checked against the Oracle's.
    """

    latent_dim = 1

    def __init__(self, config: DoorsConfig | None = None, reward_scale: float = 0.05, open_scale: float = 1e-3):
        super().__init__()
        self.config = config or DoorsConfig()
        self.reward_scale = reward_scale
        self.open_scale = open_scale

    def prior_params(self):
        c = self.config
        return torch.tensor([c.init_mean]), torch.tensor([c.init_std])

    def transition_params(self, s, a):
        c = self.config
        direction = torch.where(a == 0, -1.0, torch.where(a == 1, 1.0, 0.0)).to(s.dtype)
        loc = torch.clamp(s + direction[:, None] * c.step_size, c.x_min, c.x_max)
        scale = torch.where(a[:, None] == 2, self.open_scale, c.motion_noise).to(s.dtype).expand_as(loc)
        return loc, scale

    def observation_params(self, s):
        c = self.config
        x = s[:, 0]
        doors = torch.tensor(c.doors, dtype=s.dtype)
        left = x <= c.x_min + c.wall_signal_width
        right = x >= c.x_max - c.wall_signal_width
        door = ((x[:, None] - doors).abs() < c.door_halfwidth).any(-1)
        loc = torch.stack([left, right, door], -1).to(s.dtype)
        return loc, torch.full_like(loc, c.obs_noise)

    def reward_params(self, s, a):
        c = self.config
        x = s[:, 0]
        r = torch.where((a == 2) & ((x - c.goal_position).abs() < c.door_halfwidth), c.goal_reward, 0.0)
        r = torch.where((a == 0) & (x - c.step_size < c.x_min), c.wall_penalty, r)
        r = torch.where((a == 1) & (x + c.step_size > c.x_max), c.wall_penalty, r)
        r = r.to(s.dtype)
        return r, torch.full_like(r, self.reward_scale)


def fit_reference_model(model, data: TrajectoryDataset, steps: int = 1500, lr: float = 3e-3, seed: int = 0) -> float:
    """Make a 1-D ``DelipModel`` a known-good model of the task: prior and linear transition set to the
    true ones (latent = position), observation and reward nets regressed on the data's true
    positions, then frozen. For testing guides and posteriors apart from model learning. Returns the
    final negative log-likelihood per step of the regression."""
    if model.latent_dim != 1 or model.config.transition not in ("linear", "bounded"):
        raise ValueError("fit_reference_model needs a 1-D model with the linear or bounded transition")
    env = data.env_config
    gen = torch.Generator().manual_seed(seed)
    x = torch.as_tensor(data.positions.reshape(-1, 1), dtype=torch.float32)
    o = torch.as_tensor(data.observations.reshape(-1, 3), dtype=torch.float32)
    a = torch.as_tensor(data.actions.reshape(-1), dtype=torch.long)
    r = torch.as_tensor(data.rewards.reshape(-1), dtype=torch.float32)
    with torch.no_grad():
        model.prior_loc.fill_(env.init_mean)
        model.prior_log_var.fill_(2 * math.log(env.init_std))
        model.transition.A.fill_(1.0)
        if model.transition.bounded:  # the world's walls
            model.transition.low.fill_(env.x_min), model.transition.high.fill_(env.x_max)
        model.transition.offset.copy_(torch.tensor([[-env.step_size], [env.step_size], [0.0]]))
        model.transition.log_var.fill_(2 * math.log(max(env.motion_noise, 1e-2)))
    opt = torch.optim.Adam(list(model.observation.parameters()) + list(model.reward.parameters()), lr=lr)
    for _ in range(steps):
        idx = torch.randint(0, len(x), (512,), generator=gen)
        ol, os_ = model.observation_params(x[idx])
        rl, rs = model.reward_params(x[idx], a[idx])
        nll = -(torch.distributions.Normal(ol, os_).log_prob(o[idx]).sum(-1) + torch.distributions.Normal(rl, rs).log_prob(r[idx])).mean()
        opt.zero_grad()
        nll.backward()
        opt.step()
    model.requires_grad_(False)
    model.train(False)
    return float(nll.detach())


@torch.no_grad()
def embed_in_first_coordinate(model, latent_dim: int):
    """A frozen ``DelipModel`` of ``latent_dim`` whose first coordinate is the 1-D linear or bounded
    ``model`` and whose other coordinates are random walks no network reads (moves of 0, the first
    coordinate's noise, the default prior). Its log-likelihood is the 1-D model's, and its posterior's first
    coordinate the 1-D posterior, so it tests inference in D > 1 against the exact 1-D answer."""
    from .inference.model import DelipModel

    if model.latent_dim != 1 or model.config.transition not in ("linear", "bounded"):
        raise ValueError("embed_in_first_coordinate needs a 1-D model with the linear or bounded transition")
    if latent_dim < 1:
        raise ValueError(f"latent_dim must be >= 1, got {latent_dim}")
    big = DelipModel(dataclasses.replace(model.config, latent_dim=latent_dim))
    big.clamp_on.copy_(model.clamp_on)
    big.prior_loc[0], big.prior_log_var[0] = model.prior_loc[0], model.prior_log_var[0]
    tr, small = big.transition, model.transition
    tr.A.copy_(torch.eye(latent_dim))
    tr.A[0, 0] = small.A[0, 0]
    tr.offset.zero_()
    tr.offset[:, 0] = small.offset[:, 0]
    tr.log_var.copy_(small.log_var[:, :1].expand(-1, latent_dim))
    if small.bounded:
        tr.low[0], tr.high[0] = small.low[0], small.high[0]
    for name in ("observation", "reward"):
        net, net1 = getattr(big, name), getattr(model, name)
        net.load_state_dict({k: v for k, v in net1.state_dict().items() if k != "0.weight"}, strict=False)
        w, w1 = net[0].weight, net1[0].weight  # first layer: [hidden, D (+ actions)]
        w.zero_()
        w[:, 0] = w1[:, 0]
        w[:, latent_dim:] = w1[:, 1:]  # the reward net's one-hot action
    big.requires_grad_(False)
    big.train(False)
    return big


def reward_free_reference_checkpoint(path, data: TrajectoryDataset, seed: int = 0, batch_size: int | None = None):
    """A Rewards-Only start at ``path``: a reward-free (mode pretrain) checkpoint of a 1-D model whose
    environment is known-good (:func:`fit_reference_model` on ``data``, which must hold rewards and
    positions) and whose reward net is fresh, as after pretraining; its guide had one epoch. Returns
    the model. ``batch_size`` of the guide's epoch: default, every episode in one batch."""
    from .inference.guide import GuideConfig
    from .inference.init.start import InitConfig
    from .inference.model import ModelConfig
    from .inference.training import TrainConfig, Trainer

    tr = Trainer(data.without_rewards(), path, seed=seed, model_config=ModelConfig(hidden_dim=32), guide_config=GuideConfig(combiner_hidden=16),
                 config=TrainConfig(mode="pretrain", max_epochs=1, batch_size=batch_size or data.n_episodes), progress=False,
                 init_config=InitConfig(method="random"), force=True)
    tr.run()
    fit_reference_model(tr.model, data, seed=seed)
    for m in tr.model.reward.modules():
        if hasattr(m, "reset_parameters"):
            m.reset_parameters()
    tr.save()
    return tr.model
