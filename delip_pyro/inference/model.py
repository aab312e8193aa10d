"""The DELIP generative model of a POMDP: prior, transition, observation and reward networks.

One ``nn.Module`` holds the networks (registered with ``pyro.module``). Its plain-torch methods (``prior_params``,
``transition_params``, ``observation_params``, ``reward_params``) are what a planner-side simulator
calls, without Pyro; its Pyro ``model(...)`` uses the very same methods, so the two views agree,
including the variance clamp (see :meth:`DelipModel.scale_from_log_var`). Pyro is imported only
by ``model(...)``, so a planner can load and query a fitted model
(:func:`~delip_pyro.inference.loading.load_model`) without it.
"""

from __future__ import annotations

import math

import warnings
from dataclasses import asdict, dataclass, field
from typing import Literal

import torch
from torch import nn
from torch.nn import functional as F

from ..envs import N_ACTIONS, OBS_DIM

CLAMP_PARTS = ("prior", "transition", "observation", "reward")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of the generative model (paper, "Learning Environment Models")."""

    # the task's sizes: observation signals and actions. Training sets them from the dataset (not
    # command-line options); checkpoints older than these fields are the doors task's
    obs_dim: int = field(default=OBS_DIM, metadata={"cli": False})
    n_actions: int = field(default=N_ACTIONS, metadata={"cli": False})
    # 1: the grid-EM start (InitConfig) is a 1-D position, and the diagnostic can then align the
    # model's exact posterior. From a random start D = 2 had done better (docs/findings.md#what-the-random-start-learns)
    latent_dim: int = 1
    # the paper's is linear; bounded: linear with its mean held in a learned box (a world with walls,
    # docs/findings.md#why-a-bounded-transition); gated = DMM's
    transition: Literal["linear", "bounded", "gated"] = "bounded"
    transition_hidden: int = 100  # gated transition only
    hidden_dim: int = 100  # observation and reward MLPs: 3 linear layers, ReLU
    clamp_log_var: float = -3.0  # the paper's clamp value
    # the transition's (and the guide's steps') clamp value; None: clamp_log_var. Tighter than the
    # paper's -3 (sd 0.08 instead of 0.22; the task's motion noise is 0.1), it holds the latent to dead
    # reckoning while the maps form, which let SVI from a random start find doors
    # (docs/findings.md#what-the-random-start-learns)
    clamp_transition_log_var: float | None = -5.0
    clamp_mode: Literal["fix", "floor"] = "fix"  # fix: log-var := clamp; floor: max(log-var, clamp)
    clamp_prior: bool = False  # clamp the prior's variance too (its spread encodes where robots start)
    clamp_transition: bool = True  # clamp the transition's variance (False: only observation, reward)
    min_log_var: float = -9.0  # always-on numerical bounds, identical in both views
    max_log_var: float = 6.0
    # the reward's own lower bound on its log-variance: -4.605, sd 0.1, the observations' noise; None
    # (or min_log_var): none. The task's rewards are deterministic, so a free variance falls to
    # min_log_var (sd 0.011), where one reward a misplaced draw gets wrong costs about 4,000 nats and a
    # few such episodes decide the one-draw ELBO's gap. With a guide of 32 units or more and the teacher the
    # bound keeps every door on the seeds measured and the gap within 0.5 on most; with the former
    # guide it bent 3 seeds of 7 (docs/findings.md#the-one-draw-gaps-tail, #the-rewards-variance)
    reward_min_log_var: float | None = -4.605
    init_prior_std: float = 5.0
    # the observation and reward nets read s / net_input_scale: a ReLU net's first-layer kinks start
    # within a few units of 0, so on the latent's scale (positions +-15 at init_prior_std 5) features
    # far out (outer doors, walls) would have few kinks to use. 1: the raw latent. Measured
    # (docs/findings.md#what-the-random-start-learns): with it the latent spans the corridor; without, the map
    # forms in a compressed, two-door world
    net_input_scale: float = 5.0
    # False: p(s_1) stays N(0, init_prior_std^2), a gauge that fixes the latent's origin and scale;
    # learned, it shrank with a guide that could not yet place the starts, and pulled them together
    # (docs/findings.md#what-the-random-start-learns)
    learn_prior: bool = False
    # std of the initial per-action transition offsets. Random ones (std 1) need the transition frozen
    # for the first epochs (TrainConfig.freeze_transition_epochs) while the maps form around a latent
    # that moves; unfrozen from the start they stuck in a wrong action structure, and from zero the
    # latent had no motion for a map to form around
    init_action_offset: float = 1.0

    def __post_init__(self) -> None:
        if not (isinstance(self.latent_dim, int) and self.latent_dim >= 1):
            raise ValueError(f"latent_dim must be a positive integer, got {self.latent_dim!r}")
        if self.transition not in ("linear", "bounded", "gated"):
            raise ValueError(f"transition must be 'linear', 'bounded' or 'gated', got {self.transition!r}")
        if self.clamp_mode not in ("fix", "floor"):
            raise ValueError(f"clamp_mode must be 'fix' or 'floor', got {self.clamp_mode!r}")
        if not self.min_log_var < self.max_log_var:
            raise ValueError("min_log_var must be below max_log_var")
        if self.reward_min_log_var is not None and not self.min_log_var <= self.reward_min_log_var < self.max_log_var:
            raise ValueError(f"reward_min_log_var must be None or in [min_log_var, max_log_var) = [{self.min_log_var}, {self.max_log_var}), "
                             f"got {self.reward_min_log_var}")
        if not self.net_input_scale > 0:
            raise ValueError(f"net_input_scale must be > 0, got {self.net_input_scale}")
        if self.hidden_dim < 1 or self.transition_hidden < 1:
            raise ValueError("hidden sizes must be >= 1")
        if not (self.obs_dim >= 1 and self.n_actions >= 1):
            raise ValueError(f"obs_dim and n_actions must be >= 1, got {self.obs_dim} and {self.n_actions}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_saved(cls, d: dict) -> "ModelConfig":
        """The configuration a checkpoint was trained with; fields it predates keep the behaviour
        of its time (the raw latent, a learned prior, one clamp value), not today's defaults."""
        return cls(**{"net_input_scale": 1.0, "learn_prior": True, "clamp_transition_log_var": None, "reward_min_log_var": None, **d})


def clamped_scale(log_var: torch.Tensor, clamp_on: torch.Tensor | None, config: ModelConfig, transition: bool = False,
                  reward: bool = False) -> torch.Tensor:
    """``exp(log_var / 2)`` with the paper's early clamp mixed in by ``clamp_on`` (0. or 1.) and the
    always-on bounds. The one rule for the model's plain-torch and Pyro views, and the guide;
    ``transition`` selects the transition's clamp value, ``reward`` the reward's lower bound."""
    if clamp_on is not None:
        value = config.clamp_log_var
        if transition and config.clamp_transition_log_var is not None:
            value = config.clamp_transition_log_var
        if config.clamp_mode == "fix":
            clamped = torch.full_like(log_var, value)
        else:
            clamped = log_var.clamp_min(value)
        log_var = clamp_on * clamped + (1 - clamp_on) * log_var
    low = config.reward_min_log_var if reward and config.reward_min_log_var is not None else config.min_log_var
    return torch.exp(0.5 * log_var.clamp(low, config.max_log_var))


def emission_at(maps: tuple[torch.Tensor, ...], idx: torch.Tensor, obs: torch.Tensor, act: torch.Tensor,
                rew: torch.Tensor | None) -> torch.Tensor:
    """``log p(o | s) + log p(r | s, a)`` at the points ``idx [..., W]`` of :meth:`DelipModel.emission_maps`
    for one step's ``obs [..., K]``, ``act [...]``, ``rew [...]`` (None: no reward term) -> ``[..., W]`` float64."""
    o_loc, o_scale, r_loc, r_scale = maps
    o = obs.double().unsqueeze(-2)  # [..., 1, K]
    scale = o_scale[idx]
    z = (o - o_loc[idx]) / scale
    out = -(0.5 * z.square() + scale.log()).sum(-1) - obs.shape[-1] * 0.5 * math.log(2 * math.pi)
    if rew is not None:
        r_loc_a, r_scale_a = r_loc[act.unsqueeze(-1), idx], r_scale[act.unsqueeze(-1), idx]
        u = (rew.double().unsqueeze(-1) - r_loc_a) / r_scale_a
        out = out - 0.5 * u.square() - r_scale_a.log() - 0.5 * math.log(2 * math.pi)
    return out


def _mlp(n_in: int, hidden: int, n_out: int) -> nn.Sequential:
    """Three linear layers with ReLU between them (the paper's observation and reward nets)."""
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, n_out))


class LinearTransition(nn.Module):
    """``s' ~ N(A s + b[a], exp(log_var[a]))``: affine in the state and the one-hot action."""

    def __init__(self, latent_dim: int, n_actions: int, init_action_offset: float, bounded: bool = False, init_bound: float = 20.0):
        super().__init__()
        self.A = nn.Parameter(torch.eye(latent_dim))
        self.offset = nn.Parameter(init_action_offset * torch.randn(n_actions, latent_dim))
        self.log_var = nn.Parameter(torch.full((n_actions, latent_dim), -3.0))
        self.bounded = bounded
        if bounded:  # the mean is held in [low, high]: a move into a wall leaves the state there
            self.low = nn.Parameter(torch.full((latent_dim,), -init_bound))
            self.high = nn.Parameter(torch.full((latent_dim,), init_bound))

    def forward(self, s: torch.Tensor, a: torch.Tensor, held: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """``s [n, D]``, ``a [n]`` long -> ``(loc [n, D], log_var [n, D])``; ``held``: the parameters
        read without their gradient (a guide that uses this move)."""
        A, offset, log_var = (p.detach() if held else p for p in (self.A, self.offset, self.log_var))
        loc = s @ A.T + offset[a]
        if self.bounded:
            low, high = (p.detach() if held else p for p in (self.low, self.high))
            loc = torch.minimum(torch.maximum(loc, low), high)
        return loc, log_var[a]


class GatedTransition(nn.Module):
    """The Deep Markov Model's gated transition, with the one-hot action as an extra input."""

    def __init__(self, latent_dim: int, n_actions: int, hidden: int):
        super().__init__()
        self.n_actions = n_actions
        n_in = latent_dim + n_actions
        self.gate = nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, latent_dim))
        self.proposal = nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, latent_dim))
        self.lin = nn.Linear(n_in, latent_dim)
        self.log_var_head = nn.Linear(latent_dim, latent_dim)
        with torch.no_grad():  # start as identity plus an action offset, like the linear one
            self.lin.weight.zero_()
            self.lin.weight[:, :latent_dim] = torch.eye(latent_dim)
            self.lin.bias.zero_()

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([s, F.one_hot(a, self.n_actions).to(s.dtype)], dim=-1)
        g = torch.sigmoid(self.gate(x))
        prop = self.proposal(x)
        loc = (1 - g) * self.lin(x) + g * prop
        return loc, self.log_var_head(F.relu(prop))


class DelipModel(nn.Module):
    """DELIP's ``p(s_1) p(o_1|s_1) p(r_1|s_1,a_1) prod_t p(s_t|s_{t-1},a_{t-1}) p(o_t|s_t) p(r_t|s_t,a_t)``."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config = config or ModelConfig()
        D = config.latent_dim
        self.latent_dim, self.obs_dim, self.n_actions = D, config.obs_dim, config.n_actions
        self.prior_loc = nn.Parameter(torch.zeros(D))
        self.prior_log_var = nn.Parameter(torch.full((D,), 2.0 * torch.log(torch.tensor(config.init_prior_std)).item()))
        if not config.learn_prior:
            self.prior_loc.requires_grad_(False)
            self.prior_log_var.requires_grad_(False)
        if config.transition in ("linear", "bounded"):
            self.transition = LinearTransition(D, config.n_actions, config.init_action_offset, bounded=config.transition == "bounded")
        else:
            self.transition = GatedTransition(D, config.n_actions, config.transition_hidden)
        self.observation = _mlp(D, config.hidden_dim, 2 * config.obs_dim)
        self.reward = _mlp(D + config.n_actions, config.hidden_dim, 2)
        # per part, 1.0 while the paper's early-training variance clamp is on (tensors: JIT traces them)
        self.register_buffer("clamp_on", torch.zeros(len(CLAMP_PARTS)))
        self.train_reward_only = False  # Rewards-Only: only the reward net is registered with Pyro

    # ---- the variance clamp, shared by both views ---------------------------------------
    def set_variance_clamp(self, on: bool, parts: tuple[str, ...] | None = None) -> None:
        """Switch the clamp for ``parts`` (default: transition, observation, reward, and the prior
        if ``config.clamp_prior``)."""
        if parts is None:
            parts = tuple(
                p for p in CLAMP_PARTS
                if (p != "prior" or self.config.clamp_prior) and (p != "transition" or self.config.clamp_transition)
            )
        for p in parts:
            self.clamp_on[CLAMP_PARTS.index(p)] = 1.0 if on else 0.0

    def scale_from_log_var(self, log_var: torch.Tensor, part: str) -> torch.Tensor:
        """Standard deviation of ``part``'s distribution from a log-variance (clamp, then bounds)."""
        return clamped_scale(log_var, self.clamp_on[CLAMP_PARTS.index(part)], self.config, transition=part == "transition",
                             reward=part == "reward")

    # ---- plain torch view (used by simulators; no Pyro) ------------------------------------
    def prior_params(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loc [D], scale [D])`` of ``p(s_1)``."""
        return self.prior_loc, self.scale_from_log_var(self.prior_log_var, "prior")

    def transition_params(self, s: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``s [n, D]``, ``a [n]`` long -> ``(loc [n, D], scale [n, D])`` of ``p(s' | s, a)``."""
        loc, log_var = self.transition(s, a)
        return loc, self.scale_from_log_var(log_var, "transition")

    def observation_params(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``s [n, D]`` -> ``(loc [n, K], scale [n, K])`` of ``p(o | s)``, ``K = obs_dim``."""
        out = self.observation(s / self.config.net_input_scale)
        return out[..., : self.obs_dim], self.scale_from_log_var(out[..., self.obs_dim :], "observation")

    def reward_params(self, s: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``s [n, D]``, ``a [n]`` long -> ``(loc [n], scale [n])`` of ``p(r | s, a)``."""
        out = self.reward(torch.cat([s / self.config.net_input_scale, F.one_hot(a, self.n_actions).to(s.dtype)], dim=-1))
        return out[..., 0], self.scale_from_log_var(out[..., 1], "reward")

    @torch.no_grad()
    def emission_maps(self, points: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The observation and reward distributions at the states ``points [G, D]``, float64 and held:
        ``(o_loc [G, K], o_scale [G, K], r_loc [A, G], r_scale [A, G])`` (see :func:`emission_at`)."""
        G, A = points.shape[0], self.n_actions
        o_loc, o_scale = self.observation_params(points)
        r_loc, r_scale = self.reward_params(points.repeat(A, 1), torch.arange(A, device=points.device).repeat_interleave(G))
        return o_loc.double(), o_scale.double(), r_loc.view(A, G).double(), r_scale.view(A, G).double()

    @torch.no_grad()
    def simulate(self, actions: torch.Tensor, with_rewards: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Trajectories drawn from the model for given action sequences ``actions [B, T]`` (long):
        ``(states [B, T, D], observations [B, T, K], rewards [B, T] or None)``. Used by the
        guide's sleep phase, where the true states of simulated episodes are known."""
        B, T = actions.shape
        loc, scale = self.prior_params()
        s = loc + scale * torch.randn(B, self.latent_dim, dtype=loc.dtype, device=loc.device)
        states = [s]
        for t in range(1, T):
            loc, scale = self.transition_params(s, actions[:, t - 1])
            s = loc + scale * torch.randn_like(loc)
            states.append(s)
        S = torch.stack(states, dim=1)
        flat = S.reshape(B * T, -1)
        o_loc, o_scale = self.observation_params(flat)
        obs = (o_loc + o_scale * torch.randn_like(o_loc)).reshape(B, T, self.obs_dim)
        rew = None
        if with_rewards:
            r_loc, r_scale = self.reward_params(flat, actions.reshape(-1))
            rew = (r_loc + r_scale * torch.randn_like(r_loc)).reshape(B, T)
        return S, obs, rew

    # ---- Pyro view ---------------------------------------------------------------------------
    def model(
        self,
        observations: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor | None = None,
        index: torch.Tensor | None = None,
        n_total: int | None = None,
        annealing: torch.Tensor | float = 1.0,
        register: bool = True,
        likelihood_scale: torch.Tensor | float = 1.0,
    ) -> torch.Tensor:
        """Pyro model over a mini-batch: ``observations [B, T, K]``, ``actions [B, T]``, ``rewards [B, T]``.

        ``rewards=None`` switches the reward site off (reward-free pretraining). ``index [B]`` are
        the batch's episode indices among ``n_total`` (the plate subsamples and rescales).
        Latent sites ``s_1 .. s_T`` have shape ``[B, D]``; ``annealing`` scales them (KL annealing);
        ``likelihood_scale`` scales the observation and reward sites (deterministic annealing).
        Returns the sampled states ``[B, T, D]``. ``register=False`` scores without registering the
        parameters with Pyro (evaluation).
        """
        import pyro
        import pyro.distributions as dist
        from pyro import poutine

        if register:
            self._register()
        B, T = actions.shape
        with pyro.plate("trajectories", n_total or B, subsample=index if index is not None else torch.arange(B)):
            loc, scale = self.prior_params()
            loc, scale = loc.expand(B, -1), scale.expand(B, -1)
            states = []
            for t in pyro.markov(range(T)):
                if t > 0:
                    loc, scale = self.transition_params(states[-1], actions[:, t - 1])
                with poutine.scale(scale=annealing):
                    states.append(pyro.sample(f"s_{t + 1}", dist.Normal(loc, scale).to_event(1)))
            s = torch.stack(states, dim=1)  # [B, T, D]
            flat = s.reshape(B * T, -1)
            o_loc, o_scale = self.observation_params(flat)
            with poutine.scale(scale=likelihood_scale):
                pyro.sample(
                    "obs",
                    dist.Normal(o_loc.reshape(B, T, self.obs_dim), o_scale.reshape(B, T, self.obs_dim)).to_event(2),
                    obs=observations,
                )
                if rewards is not None:
                    self._reward_site(flat, actions, rewards)
        return s

    def reward_model(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor,
        index: torch.Tensor | None = None,
        n_total: int | None = None,
        likelihood_scale: torch.Tensor | float = 1.0,
        register: bool = True,
    ) -> None:
        """The reward site of :meth:`model` alone, at given ``states [B, T, D]`` (``actions``, ``rewards
        [B, T]``): Rewards-Only's M-step. With the environment model held its sites add a constant to
        the ELBO and nothing to the reward net's gradient. Same plate and scales as :meth:`model`, so
        the site's log-probability is the same number. ``register=False``: as in :meth:`model`."""
        import pyro
        from pyro import poutine

        if register:
            pyro.module("delip_reward", self.reward)
        B, T = actions.shape
        with pyro.plate("trajectories", n_total or B, subsample=index if index is not None else torch.arange(B)):
            with poutine.scale(scale=likelihood_scale):
                self._reward_site(states.reshape(B * T, -1), actions, rewards)

    def _reward_site(self, flat: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor) -> None:
        """The reward site ``p(r | s, a)`` of both Pyro views: states ``flat [B * T, D]``, ``actions`` and ``rewards [B, T]``."""
        import pyro
        import pyro.distributions as dist

        B, T = actions.shape
        r_loc, r_scale = self.reward_params(flat, actions.reshape(-1))
        pyro.sample("reward", dist.Normal(r_loc.reshape(B, T), r_scale.reshape(B, T)).to_event(1), obs=rewards)

    def _register(self) -> None:
        import pyro

        with warnings.catch_warnings():
            # parameters held fixed (requires_grad False: a fixed prior, a frozen transition) stay
            # out of the param store, as intended; Pyro warns about each of them
            warnings.filterwarnings("ignore", message=".*was not registered in the param store")
            if self.train_reward_only:
                pyro.module("delip_reward", self.reward)
            else:
                pyro.module("delip_model", self)

