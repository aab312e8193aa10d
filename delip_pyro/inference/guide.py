"""DELIP's structured amortised guide ``q(s_t | s_{t-1}, a_{t-1}, o, r, a)``: a BiLSTM and a combiner.

A bidirectional LSTM (32 hidden units; the paper's 10) reads ``(o_t, r_t, onehot(a_t))`` over the whole episode (its
backward half summarises ``t..T`` as in the paper, its forward half ``1..t``);
at each ``t`` a combiner maps its summary together with ``s_{t-1}`` (a learned ``s_0`` at ``t = 1``)
and the action ``a_{t-1}`` that led to ``s_t`` to a K-component (4) Gaussian mixture over ``s_t``.

Three combiners:
- ``"smoother"`` (default): ``q(s_t | s_{t-1})`` is a move times a K-component Gaussian backward
  message read from the summary, the exact conditional's form; the move is the model's own prior
  and transition (``move="model"``, default) or a head of the guide (``move="learned"``). With
  ``emission="model"`` the model's own emission of the step joins the move on knots, and the
  message carries only the rest of the episode (:mod:`.tilted`); ``emission="first"`` does so for
  ``q(s_1)`` alone.
- ``"residual"``: ``q(s_t | s_{t-1}, ...) = sum_k w_k N(s_{t-1} + delta_k, sigma_k)`` with
  ``w, delta, sigma`` read from the summary alone. The increments are then independent given the
  data, so a whole trajectory is one vectorised mixture draw and a cumulative sum: no Python loop
  over time (fast), and a latent that integrates the actions' moves (it helps it follow position).
- ``"full"``: the paper's literal combiner; ``s_{t-1}`` also enters the network (one step at a time).
All emit one Pyro site per step (``s_1 .. s_T``, each ``[B, D]``), matching the model.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Literal

import pyro
import torch
from pyro import poutine
from pyro.distributions import TorchDistribution, constraints
from torch import nn
from torch.nn import functional as F

from .mixture import MixtureOfDiagNormals
from .model import LinearTransition, ModelConfig, clamped_scale, emission_at
from .tilted import TiltedNormal


@dataclass(frozen=True)
class GuideConfig:
    """Architecture of the guide (paper: BiLSTM of 10 units, 4-component mixture)."""

    # 64, not the paper's 10: with the exact messages as a teacher it follows the sharper model that
    # joint SVI learns (docs/findings.md#the-bilstms-size-and-the-sleep-term), and with the start's
    # regions it places the robot on every seed measured (docs/findings.md#which-guide-is-the-default)
    rnn_hidden: int = 64
    combiner_hidden: int = 50  # units of the combiner's hidden layer
    n_components: int = 4  # the mixture message's Gaussian components (the paper's 4)
    reward_input: bool = True  # False for reward-free pretraining (the guide never sees rewards)
    clamp_guide: bool = True  # the early variance clamp applies to the guide's components too
    init_log_var: float = -3.0  # the components' initial log-variance
    # smoother: the move times a learned backward message (docs/findings.md#does-the-guide-localise)
    combiner: Literal["residual", "full", "smoother"] = "smoother"
    # the smoother's move: the model's prior and transition ("model"), which makes q's step the exact
    # conditional's form whatever the model learns, or the guide's own head ("learned"). With "model"
    # joint SVI kept every door, the goal and no spurious door on 9 runs of 10 (4 of 5 with "learned");
    # it does not trace under JIT (docs/findings.md#the-models-move-in-the-guide). The other combiners
    # have no move and ignore it
    move: Literal["learned", "model"] = "model"
    # the smoother's emission: "model" puts the model's own p(o_t, r_t | s_t), on knots every
    # knot_spacing over +-knot_half_width, into q(s_t | s_{t-1}), a Gaussian move tilted by a
    # piecewise-linear log-weight, so that the message carries only the rest of the episode and a
    # step-like signal cuts the move where it switches (1-D latents with the model's move;
    # docs/findings.md#the-models-emission-in-the-guide). "first": so for q(s_1) alone, where the
    # episode starts, and the learned message after it (docs/findings.md#the-models-emission-at-the-first-step).
    # "learned": the message carries the step too. "auto": "first" for a 1-D latent with the model's
    # move, else "learned" (resolved when the guide is built, so a checkpoint stores what was used)
    emission: Literal["auto", "learned", "model", "first"] = "auto"
    knot_spacing: float = 0.05  # the emission's knots: one every this much of the latent
    knot_half_width: float = 24.0  # the knots, and the likelihood input's points, span +-this
    knot_window: float = 10.0  # after t = 1, the knots within this many of the move's sds are used
    # the smoother's backward message: "mixture", a K-component Gaussian mixture (the paper's family);
    # "knots", a log-message read from the summary at coarse knots every message_spacing over
    # +-knot_half_width and linear between them, so it can be flat-topped and step-like where the rest
    # of the episode cuts the latent (emission "model" only: every step is then tilted on knots;
    # docs/findings.md#a-message-on-knots)
    message: Literal["mixture", "knots"] = "mixture"
    message_spacing: float = 0.25  # the knots message's spacing (message "knots")
    # where the mixture message's means are read from: "absolute", the summary alone; "reckoned",
    # offsets from the episode's dead-reckoned displacement c_t = sum_{k<t} w[a_k] (w [A, D]: the
    # model's action offsets where the guide reads the model's linear or bounded move, else learned),
    # which the BiLSTM also reads, so that a start placed from a door seen many steps later is one
    # number carried back, not a sum the LSTM must form (docs/findings.md#a-dead-reckoned-message)
    message_frame: Literal["absolute", "reckoned"] = "absolute"
    init_start_spread: float = 5.0  # q(s_1)'s initial components sit at -spread..spread (the prior's scale)
    # the smoother's mixture message at t = 1 from its own head with this many components (None: the
    # steps' head and n_components): where the episode starts is placed from doors seen much later,
    # a wider question than each step's (docs/findings.md#the-first-steps-message)
    start_components: int | None = None
    # the model's emission log-likelihood of each step at this many points over +-knot_half_width,
    # normalised per step, as a BiLSTM input (0: none): where each step could be, by the model's own
    # maps, so that evidence against a place (a door opened unpaid) is an input and not a conjunction
    # the LSTM must learn (1-D latents; docs/findings.md#the-likelihood-as-an-input)
    likelihood_input: int = 0
    # how q(s_1)'s draw (with the model's emission at t = 1) passes gradients: "pathwise", the implicit
    # gradient through its whole CDF, which moves mass between two modes only by draws in the valley
    # between them; "regions", split at those valleys: each region's mass by the score function (Pyro's
    # score_parts, so Trace_ELBO only), the place within it pathwise (docs/findings.md#the-first-steps-lottery).
    # "auto": regions where q(s_1) holds the model's emission of a 1-D latent, else pathwise (resolved when
    # the guide is built; the trainer makes it pathwise for any --elbo but trace)
    start_gradient: Literal["auto", "pathwise", "regions"] = "auto"

    def __post_init__(self) -> None:
        if self.combiner not in ("residual", "full", "smoother"):
            raise ValueError(f"combiner must be 'residual', 'full' or 'smoother', got {self.combiner!r}")
        if self.move not in ("learned", "model"):
            raise ValueError(f"move must be 'learned' or 'model', got {self.move!r}")
        if self.emission not in ("auto", "learned", "model", "first"):
            raise ValueError(f"emission must be 'auto', 'learned', 'model' or 'first', got {self.emission!r}")
        if self.emission in ("model", "first") and not self.uses_model_move:
            raise ValueError(f"emission={self.emission!r} needs the smoother combiner with the model's move (move='model'), "
                             f"got combiner {self.combiner!r} and move {self.move!r}")
        if self.message not in ("mixture", "knots"):
            raise ValueError(f"message must be 'mixture' or 'knots', got {self.message!r}")
        if self.message_frame not in ("absolute", "reckoned"):
            raise ValueError(f"message_frame must be 'absolute' or 'reckoned', got {self.message_frame!r}")
        if self.message_frame == "reckoned" and (self.combiner != "smoother" or self.message != "mixture"):
            raise ValueError(f"message_frame='reckoned' needs the smoother combiner with the mixture message, "
                             f"got combiner {self.combiner!r} and message {self.message!r}")
        if self.message == "knots" and self.emission != "model":
            raise ValueError(f"message='knots' needs emission='model' (every step tilted on knots), got emission {self.emission!r}")
        for name in ("knot_spacing", "knot_half_width", "knot_window", "message_spacing"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.message == "knots" and not 2 <= 2 * self.knot_half_width / self.message_spacing <= 10_000:
            raise ValueError(f"knot_half_width / message_spacing gives {2 * self.knot_half_width / self.message_spacing:.0f} "
                             "message knots; use between 2 and 10,000")
        if self.emission != "learned" and not 2 <= 2 * self.knot_half_width / self.knot_spacing <= 100_000:
            raise ValueError(f"knot_half_width / knot_spacing gives {2 * self.knot_half_width / self.knot_spacing:.0f} "
                             "knots; use between 2 and 100,000")
        for name in ("rnn_hidden", "combiner_hidden", "n_components"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.start_gradient not in ("auto", "pathwise", "regions"):
            raise ValueError(f"start_gradient must be 'auto', 'pathwise' or 'regions', got {self.start_gradient!r}")
        if self.start_gradient == "regions" and (self.emission == "learned" or not self.uses_model_move):
            raise ValueError("start_gradient='regions' needs q(s_1) to hold the model's emission (emission auto, first or "
                             f"model, with the smoother's model move), got emission {self.emission!r}, combiner {self.combiner!r}, move {self.move!r}")
        if self.likelihood_input < 0 or self.likelihood_input == 1:
            raise ValueError(f"likelihood_input must be 0 (none) or >= 2 points, got {self.likelihood_input}")
        if self.start_components is not None:
            if self.start_components < 1:
                raise ValueError(f"start_components must be >= 1 or None, got {self.start_components}")
            if self.combiner != "smoother" or self.message != "mixture":
                raise ValueError(f"start_components needs the smoother combiner with the mixture message, "
                                 f"got combiner {self.combiner!r} and message {self.message!r}")

    def resolved(self, latent_dim: int) -> "GuideConfig":
        """This configuration with ``emission`` and ``start_gradient`` "auto" made concrete for a
        ``latent_dim``-D latent; refuses an emission on knots for a latent of more than one dimension."""
        if self.emission in ("model", "first") and latent_dim != 1:
            raise ValueError(f"emission {self.emission} puts the model's emission on knots of a 1-D latent; "
                             f"this latent has {latent_dim} dimensions (use auto or learned)")
        if self.start_gradient == "regions" and latent_dim != 1:
            raise ValueError(f"start_gradient regions splits a 1-D q(s_1) with the model's emission; this latent has {latent_dim} dimensions")
        out = self
        if out.emission == "auto":
            out = replace(out, emission="first" if latent_dim == 1 and out.uses_model_move else "learned")
        if out.start_gradient == "auto":
            out = replace(out, start_gradient="regions" if out.tilts(start=True) else "pathwise")
        return out

    def tilts(self, start: bool) -> bool:
        """Whether ``q(s_t | s_{t-1})`` holds the model's emission of its step (``start``: ``t = 1``)."""
        return self.emission == "model" or (self.emission == "first" and start)

    @property
    def uses_model_move(self) -> bool:
        """Whether the guide's steps read the model's prior and transition (the smoother with ``move="model"``)."""
        return self.combiner == "smoother" and self.move == "model"

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_saved(cls, d: dict) -> "GuideConfig":
        """The configuration a checkpoint was trained with; fields it predates keep the behaviour of
        its time (the guide's own move and emission, the pathwise start), not today's defaults."""
        return cls(**{"move": "learned", "emission": "learned", "start_gradient": "pathwise", **d})


class DelipGuide(nn.Module):
    """The amortised guide over ``s_1..s_T`` (Pyro sites ``s_1``..``s_T``, each ``[B, D]``)."""

    def __init__(self, latent_dim: int, config: GuideConfig | None = None, model_config: ModelConfig | None = None):
        super().__init__()
        self.config = config = (config or GuideConfig()).resolved(latent_dim)
        # the clamp's value, mode and bounds, and the task's sizes
        self.model_config = model_config = model_config or ModelConfig(latent_dim=latent_dim)
        self.latent_dim = D = latent_dim
        self.n_actions = A = model_config.n_actions
        K, H = config.n_components, config.combiner_hidden
        if config.likelihood_input and D != 1:
            raise ValueError(f"likelihood_input needs a 1-D latent (its points are a 1-D grid), got latent_dim {D}")
        n_in = (model_config.obs_dim + A + (1 if config.reward_input else 0) + (D if config.message_frame == "reckoned" else 0)
                + config.likelihood_input)
        self.rnn = nn.LSTM(n_in, config.rnn_hidden, batch_first=True, bidirectional=True)
        self.s0 = nn.Parameter(torch.zeros(D))
        # w of the reckoned frame: the model's action offsets where its move is linear or bounded, else the guide's own
        self._reckons_by_model = config.uses_model_move and model_config.transition in ("linear", "bounded")
        if config.message_frame == "reckoned" and not self._reckons_by_model:
            self.reckon_moves = nn.Parameter(torch.zeros(A, D))
        self.in_summary = nn.Linear(2 * config.rnn_hidden, H)
        self.in_action = nn.Linear(A + 1, H, bias=False)  # a_{t-1} one-hot, or "none" at t=1
        self.in_state = nn.Linear(D, H, bias=False)  # used by the "full" combiner only
        if config.combiner == "smoother":
            self._smoother_heads(H, K, D)
        else:
            self._mixture_heads(H, K, D)
        self.register_buffer("clamp_on", torch.tensor(0.0))
        self._move_model = None
        if config.emission != "learned":  # 1-D, as resolved() checked
            n = int(round(2 * config.knot_half_width / config.knot_spacing)) + 1
            self.register_buffer("knots", torch.linspace(-config.knot_half_width, config.knot_half_width, n, dtype=torch.float64), persistent=False)

    def bind_model(self, model) -> None:
        """The model whose prior and transition are the smoother's move (``move="model"``); held as a
        reference, not a submodule, so its parameters stay the model's in Pyro's param store."""
        object.__setattr__(self, "_move_model", model)

    def _model_move(self, s_prev: torch.Tensor, prev_action: torch.Tensor | None, start: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """``move="model"``: ``(loc, scale)`` of ``p(s_1)`` or ``p(s_t | s_{t-1}, a_{t-1})``, shaped like
        ``s_prev``. The model's parameters are read, not trained, through the guide (its own objective
        trains them), so a guide-only fit leaves no gradient on them."""
        if self._move_model is None:
            raise RuntimeError("this guide's move is the model's (move='model'): call bind_model(model) first")
        if start:
            loc, scale = self._move_model.prior_params()
            return loc.detach().expand_as(s_prev), scale.detach().expand_as(s_prev)
        model = self._move_model
        if isinstance(model.transition, LinearTransition):
            loc, log_var = model.transition(s_prev, prev_action, held=True)
        else:
            held = {name: p.detach() for name, p in model.transition.named_parameters()}
            loc, log_var = torch.func.functional_call(model.transition, held, (s_prev, prev_action))
        return loc, model.scale_from_log_var(log_var, "transition")

    def emission_maps(self) -> tuple[torch.Tensor, ...] | None:
        """``emission="model"`` or ``"first"``: the model's observation and reward distributions at the
        knots (:meth:`DelipModel.emission_maps`, read, not trained); None otherwise."""
        if self.config.emission == "learned":
            return None
        if self._move_model is None:
            raise RuntimeError(f"this guide's emission is the model's (emission={self.config.emission!r}): call bind_model(model) first")
        return self._move_model.emission_maps(self.knots.to(self.s0.dtype)[:, None])

    def evidence(self, maps, observations: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor | None, t) -> tuple | None:
        """What :meth:`step_distribution` needs of step(s) ``t`` (an index or a slice) whose steps hold the
        model's emission: ``(maps, o_t, a_t, r_t)``, the rewards only if this guide reads them; None when
        ``maps`` is None or (``emission="first"``) ``t`` is not the first step."""
        if maps is None or not self.config.tilts(isinstance(t, int) and t == 0):
            return None
        r = rewards[:, t] if rewards is not None and self.config.reward_input else None
        return maps, observations[:, t], actions[:, t], r

    def _tilted_step(self, pred: torch.Tensor, sigma: torch.Tensor, message: tuple, evidence: tuple, start: bool) -> TiltedNormal:
        """``emission="model"``: the move ``N(pred, sigma) [..., 1]`` tilted by the model's emission of
        ``evidence`` and the message's log-density on the knots (all of them at ``t = 1``, else a window
        around ``pred``)."""
        x, G = self.knots, self.knots.numel()
        h = float(x[1] - x[0])
        if start:
            idx = torch.arange(G, device=x.device).expand(pred.shape[:-1] + (G,))
        else:
            W = min(G, int(math.ceil(2 * self.config.knot_window * float(sigma.detach().max()) / h)) + 2)
            i0 = (torch.round((pred[..., 0].detach().double() - x[0]) / h).long() - W // 2).clamp(0, G - W)
            idx = i0.unsqueeze(-1) + torch.arange(W, device=i0.device)
        knots = x[idx]
        log_msg = self.log_message(message, knots.to(message[0].dtype))
        return TiltedNormal(pred, sigma, knots, emission_at(evidence[0], idx, *evidence[1:]) + log_msg.double(),
                            regions=start and self.config.start_gradient == "regions")

    def _mixture_heads(self, H: int, K: int, D: int) -> None:
        """The residual and full combiners' heads: a K-component mixture of steps, and its own for ``q(s_1)``."""
        config = self.config
        self.out = nn.Linear(H, K + 2 * K * D)
        # q(s_1 | o, r, a) has its own head: where the episode starts is a wide, multimodal question
        # (which door was that?), unlike the narrow steps after it
        self.out_start = nn.Linear(H, K + 2 * K * D)
        with torch.no_grad():
            self.out.bias[K + K * D :] = config.init_log_var
            self.out_start.bias[K : K + K * D] = torch.linspace(-config.init_start_spread, config.init_start_spread, K).repeat_interleave(D)
            self.out_start.bias[K + K * D :] = 2 * math.log(max(config.init_start_spread, 1e-3) / K)

    def _smoother_heads(self, H: int, K: int, D: int) -> None:
        """The smoother combiner's heads: the step's move ``(delta, log sigma^2)`` and a K-component
        Gaussian backward message ``(logits, means, log-variances)``; ``q(s_1)`` starts from ``N(s_0, sigma_0)``."""
        config = self.config
        self.out_move = nn.Linear(H, 2 * D)
        self.start_log_scale = nn.Parameter(torch.full((D,), math.log(config.init_start_spread)))
        with torch.no_grad():
            self.out_move.bias[D:] = config.init_log_var
        if config.message == "knots":
            # a flat message to begin with: q starts as the model's filter
            self.out_message = nn.Linear(H, self.n_message_knots)
            with torch.no_grad():
                self.out_message.weight.mul_(0.01)
                self.out_message.bias.zero_()
            return
        self.out_message = nn.Linear(H, K + 2 * K * D)
        with torch.no_grad():
            self.out_message.bias[K + K * D :] = 4.0  # a vague message: q starts as dead reckoning
        if config.start_components is not None:
            Ks = config.start_components
            self.out_message_start = nn.Linear(H, Ks + 2 * Ks * D)
            with torch.no_grad():
                self.out_message_start.bias[Ks + Ks * D :] = 4.0

    def set_variance_clamp(self, on: bool) -> None:
        self.clamp_on.fill_(1.0 if on and self.config.clamp_guide else 0.0)

    def features(self, observations: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-step pre-activations that do not depend on ``s_{t-1}``: ``[B, T, H]`` and ``[B, T, H]``."""
        B, T = actions.shape
        A = self.n_actions
        a1 = F.one_hot(actions, A).to(observations.dtype)
        parts = [observations, a1]
        if self.config.message_frame == "reckoned":
            parts.append(self.reckoning(actions).to(observations.dtype) / self.config.init_start_spread)
        if self.config.reward_input:
            if rewards is None:
                raise ValueError("this guide reads rewards (reward_input=True) but none were given")
            parts.insert(1, rewards.unsqueeze(-1))
        if self.config.likelihood_input:
            parts.append(self.likelihood_profile(observations, actions, rewards if self.config.reward_input else None))
        summary, _ = self.rnn(torch.cat(parts, dim=-1))  # [B, T, 2 * rnn_hidden]
        # a_{t-1} one-hot with an extra "no previous action" slot at t = 1
        prev = torch.zeros(B, T, A + 1, dtype=observations.dtype, device=observations.device)
        prev[:, 0, A] = 1.0
        prev[:, 1:, :A] = a1[:, :-1]
        return self.in_summary(summary), self.in_action(prev)

    @torch.no_grad()
    def likelihood_profile(self, observations: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor | None,
                           floor: float = 20.0) -> torch.Tensor:
        """``likelihood_input`` P: the model's ``log p(o_t, r_t | s)`` at P points over +-knot_half_width,
        less its maximum over them, floored at -``floor`` and divided by it: ``[B, T, P]`` in [-1, 0]
        (the model's maps read, not trained)."""
        if self._move_model is None:
            raise RuntimeError("this guide reads the model's likelihood (likelihood_input > 0): call bind_model(model) first")
        P, w = self.config.likelihood_input, self.config.knot_half_width
        points = torch.linspace(-w, w, P, dtype=self.s0.dtype, device=actions.device)[:, None]
        maps = self._move_model.emission_maps(points)
        idx = torch.arange(P, device=actions.device).expand(actions.shape + (P,))
        ll = emission_at(maps, idx, observations, actions, rewards)
        ll = (ll - ll.amax(-1, keepdim=True)).clamp(min=-floor) / floor
        return ll.to(observations.dtype)

    def reckoning(self, actions: torch.Tensor) -> torch.Tensor | None:
        """``message_frame="reckoned"``: the dead-reckoned displacement ``c_t = sum_{k<t} w[a_k]``
        ``[B, T, D]`` for ``actions [B, T]`` (``c_1 = 0``); None for the absolute frame. ``w`` is the
        model's action offsets (read, not trained) where the guide's move is the model's linear or
        bounded transition, so that the frame follows the model's moves as joint training changes
        them; else the guide's own ``reckon_moves``."""
        if self.config.message_frame != "reckoned":
            return None
        if self._reckons_by_model and self._move_model is None:
            raise RuntimeError("this guide reckons by the model's moves: call bind_model(model) first")
        w = self._move_model.transition.offset.detach() if self._reckons_by_model else self.reckon_moves
        steps = w[actions]
        return torch.cumsum(steps, 1) - steps

    def _pre_activations(self, observations: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor | None) -> torch.Tensor:
        """The combiner's input without ``s_{t-1}`` ``[B, T, H]``: summary and previous action
        (rewards are read only if this guide reads them)."""
        summary, act = self.features(observations, actions, rewards if self.config.reward_input else None)
        return summary + act

    def _mixture_params(self, hid: torch.Tensor, start: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``hid [..., H]`` -> ``(delta [..., K, D], scales [..., K, D], logits [..., K])``; ``start``:
        the head of ``q(s_1)``."""
        K, D = self.config.n_components, self.latent_dim
        out = (self.out_start if start else self.out)(hid)
        lead = out.shape[:-1]
        delta = out[..., K : K + K * D].reshape(lead + (K, D))
        # the steps share the transition's clamp; the start shares the others'
        scales = clamped_scale(out[..., K + K * D :].reshape(lead + (K, D)), self.clamp_on, self.model_config, transition=not start)
        return delta, scales, out[..., :K]

    def step_distribution(self, pre_t: torch.Tensor, s_prev: torch.Tensor, start: bool = False,
                          prev_action: torch.Tensor | None = None, evidence: tuple | None = None,
                          shift: torch.Tensor | None = None) -> TorchDistribution:
        """``q(s_t | ...)`` from the step's pre-activation ``[B, H]`` and ``s_{t-1} [B, D]`` (``s_0`` and
        ``start=True`` at ``t = 1``); ``prev_action [B]``: ``a_{t-1}``, which the model's move needs;
        ``evidence``: the step's :meth:`evidence`, which a step holding the model's emission needs;
        ``shift``: the step's :meth:`reckoning`, which a reckoned message needs."""
        if self.config.combiner == "smoother":
            if shift is None and self.config.message_frame == "reckoned":
                raise ValueError("message_frame='reckoned' needs the step's shift (see DelipGuide.reckoning)")
            return self._smoother_step(torch.tanh(pre_t), s_prev, start, prev_action=prev_action, evidence=evidence, shift=shift)
        if self.config.combiner == "full":
            pre_t = pre_t + self.in_state(s_prev)
        delta, scales, logits = self._mixture_params(torch.tanh(pre_t), start=start)
        return MixtureOfDiagNormals(s_prev.unsqueeze(-2) + delta, scales, logits)

    @property
    def n_message_knots(self) -> int:
        """``message="knots"``: the number of coarse knots the log-message is read at."""
        return int(round(2 * self.config.knot_half_width / self.config.message_spacing)) + 1

    def message(self, hid: torch.Tensor, shift: torch.Tensor | None = None, start: bool = False) -> tuple[torch.Tensor, ...]:
        """Smoother combiner: what the step and the rest of the episode say about ``s_t``, as a
        mixture ``(logits [..., K], means [..., K, D], variances [..., K, D])`` from ``hid [..., H]``,
        the means offset by ``shift [..., D]`` (:meth:`reckoning`; None: 0); ``start``: ``hid`` is
        the first step's, read by its own head where ``start_components`` is set;
        ``message="knots"``: ``(log-values [..., M],)`` at the coarse knots."""
        K, D = self.config.n_components, self.latent_dim
        head = self.out_message
        if start and self.config.start_components is not None:
            K, head = self.config.start_components, self.out_message_start
        out = head(hid)
        if self.config.message == "knots":
            return (out,)
        lead = out.shape[:-1]
        means = self.config.init_start_spread * out[..., K : K + K * D].reshape(lead + (K, D))
        if shift is not None:
            means = means + shift.to(means.dtype).unsqueeze(-2)
        log_v = out[..., K + K * D :].reshape(lead + (K, D)).clamp(self.model_config.min_log_var, self.model_config.max_log_var + 4)
        return out[..., :K], means, torch.exp(log_v)

    def _smoother_parts(self, hid: torch.Tensor, shift: torch.Tensor | None = None, start: bool = False) -> tuple[torch.Tensor | None, torch.Tensor | None, tuple]:
        """Smoother combiner, what depends on ``hid [..., H]`` (and the message's ``shift``) alone, every
        step at once (``start``: the first step's): the move's ``delta [..., D]`` and ``sigma [..., D]``
        (None when the move is the model's), and the message."""
        if self.config.uses_model_move:
            return None, None, self.message(hid, shift, start)
        D = self.latent_dim
        move = self.out_move(hid)
        sigma = clamped_scale(move[..., D:], self.clamp_on, self.model_config, transition=True)
        return move[..., :D], sigma, self.message(hid, shift, start)

    def _smoother_step(self, hid: torch.Tensor, s_prev: torch.Tensor, start: bool, parts: tuple | None = None,
                       prev_action: torch.Tensor | None = None, evidence: tuple | None = None,
                       shift: torch.Tensor | None = None) -> TorchDistribution:
        """``q(s_t | s_{t-1})`` as the move ``N(s_{t-1} + delta, sigma)`` (``N(s_0, sigma_0)`` at ``t = 1``;
        with ``move="model"`` the model's transition and prior) times the backward message: per
        component the precision-weighted product, weighted by how well the move agrees with it. The
        exact conditional has this form for a Gaussian message. ``parts``: :meth:`_smoother_parts` of
        ``hid``, if already computed. Where the step holds the model's emission
        (:meth:`GuideConfig.tilts`), the move times the emission and the message on knots (:meth:`_tilted_step`)."""
        delta, sigma, message = parts if parts is not None else self._smoother_parts(hid, shift, start)
        if self.config.uses_model_move:
            pred, sigma = self._model_move(s_prev, prev_action, start)
            if self.config.tilts(start):
                if evidence is None:
                    raise ValueError(f"emission={self.config.emission!r} needs the step's evidence (see DelipGuide.evidence)")
                return self._tilted_step(pred, sigma, message, evidence, start)
        elif start:
            pred = self.s0.expand_as(s_prev)
            sigma = torch.exp(self.start_log_scale).expand_as(s_prev)
        else:
            pred = s_prev + delta
        logits, m, v = message
        pred, s2 = pred.unsqueeze(-2), (sigma**2).unsqueeze(-2)
        gain = s2 / (s2 + v)
        agree = -0.5 * ((pred - m) ** 2 / (s2 + v) + torch.log(s2 + v)).sum(-1)
        return MixtureOfDiagNormals(pred + gain * (m - pred), torch.sqrt(s2 * (1 - gain)), torch.log_softmax(logits, -1) + agree)

    def message_cross_entropy(self, observations, actions, rewards, points: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Smoother combiner: ``-sum_j weights[b, t, j] log message_t(points[b, t, j])`` ``[B, T]``, the
        message's fit (first coordinate) to a target message given as weighted points, e.g. draws
        from an exact grid smoother's (``points [B, T, S]``) or its whole grid (``points [G]``)."""
        hid = torch.tanh(self._pre_activations(observations, actions, rewards))
        shift = self.reckoning(actions)
        if self.config.start_components is None:
            message = self.message(hid, shift)
            return -(weights * self.log_message(message, points.to(message[0].dtype), normalised=True)).sum(-1)
        # the first step's message has its own head: score it apart and put it in front
        part = [(slice(0, 1), True), (slice(1, None), False)]
        log_m = []
        for ts, start in part:
            message = self.message(hid[:, ts], None if shift is None else shift[:, ts], start)
            x = points if points.dim() == 1 else points[:, ts]
            log_m.append(self.log_message(message, x.to(message[0].dtype), normalised=True))
        return -(weights * torch.cat(log_m, 1)).sum(-1)

    def log_message(self, message: tuple, x: torch.Tensor, normalised: bool = False) -> torch.Tensor:
        """The message's log-value in the first coordinate at the points ``x [..., S]`` (or ``[S]``,
        shared) -> ``[..., S]``: a mixture's log-density, or the knots' log-values linear between
        knots (``normalised``: less the log of its integral over the knots' span, a log-density)."""
        if self.config.message == "mixture":
            return _message_log_density(*message, x)
        values = message[0]
        L, h = self.config.knot_half_width, self.config.message_spacing
        u = ((x + L) / h).clamp(0, values.shape[-1] - 1)
        j = u.detach().floor().clamp(max=values.shape[-1] - 2).long()
        f = u - j
        if x.dim() == 1:
            lo, hi = values[..., j], values[..., j + 1]
        else:
            lo, hi = values.gather(-1, j), values.gather(-1, j + 1)
        out = lo + f * (hi - lo)
        if normalised:
            out = out - _log_integral_of_exp_linear(values, h).unsqueeze(-1)
        return out

    def _residual_trajectory(self, pre: torch.Tensor, sample: bool = True):
        """Residual combiner, all steps at once: states ``[B, T, D]``, ``log q`` per step ``[B, T]``
        and the increment mixtures (``batch [B, T]``)."""
        inc = self._increments(pre)
        eps = inc.rsample() if sample else inc.mean
        states = self.s0 + torch.cumsum(eps, dim=1)
        return states, inc.log_prob(eps), inc

    def _increments(self, pre: torch.Tensor) -> MixtureOfDiagNormals:
        """Residual combiner: the mixtures of ``s_t - s_{t-1}`` for all steps (batch ``[B, T]``), the
        first from the start head."""
        hid = torch.tanh(pre)
        first = self._mixture_params(hid[:, :1], start=True)
        rest = self._mixture_params(hid[:, 1:])
        return MixtureOfDiagNormals(*(torch.cat([a, b], dim=1) for a, b in zip(first, rest)))

    def guide(
        self,
        observations: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor | None = None,
        index: torch.Tensor | None = None,
        n_total: int | None = None,
        annealing: torch.Tensor | float = 1.0,
        register: bool = True,
        start_baseline: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Pyro guide matching :meth:`DelipModel.model`'s signature; returns states ``[B, T, D]``.
        ``start_baseline [B]``: what the score term of ``q(s_1)``'s regions is taken against (a
        ``start_gradient`` "regions" guide; :meth:`TiltedNormal.with_baseline`)."""
        if start_baseline is not None and not (self.config.combiner == "smoother" and self.config.start_gradient == "regions"):
            raise ValueError("start_baseline needs the smoother guide with start_gradient 'regions' (a score term to take it against)")
        if register:
            pyro.module("delip_guide", self)
        B, T = actions.shape
        pre = self._pre_activations(observations, actions, rewards)
        s = self.s0.expand(B, -1)
        states = []
        with pyro.plate("trajectories", n_total or B, subsample=index if index is not None else torch.arange(B)):
            if self.config.combiner == "residual":
                traj, log_q, inc = self._residual_trajectory(pre)
                for t in pyro.markov(range(T)):
                    step = _Drawn(inc.locs[:, t], inc.scales[:, t], inc.logits[:, t], s, traj[:, t], log_q[:, t])
                    with poutine.scale(scale=annealing):
                        s = pyro.sample(f"s_{t + 1}", step)
                    states.append(s)
            elif self.config.combiner == "smoother":  # the heads for every step at once; the loop only multiplies
                hid = torch.tanh(pre)
                shift = self.reckoning(actions)
                delta, sigma, message = self._smoother_parts(hid, shift)
                first = None if self.config.start_components is None else self.message(hid[:, 0], None if shift is None else shift[:, 0], start=True)
                maps = self.emission_maps()
                for t in pyro.markov(range(T)):
                    move_t = (None, None) if delta is None else (delta[:, t], sigma[:, t])
                    parts = (*move_t, first if t == 0 and first is not None else tuple(x[:, t] for x in message))
                    a_prev = actions[:, t - 1] if t > 0 else None
                    ev = self.evidence(maps, observations, actions, rewards, t)
                    step = self._smoother_step(hid[:, t], s, t == 0, parts, prev_action=a_prev, evidence=ev)
                    if t == 0:
                        if start_baseline is not None:
                            step = step.with_baseline(start_baseline)
                        self.last_start = step  # q(s_1) of this batch, for a term beside the ELBO (Trainer.start_kl_loss)
                    with poutine.scale(scale=annealing):
                        s = pyro.sample(f"s_{t + 1}", step)
                    states.append(s)
            else:
                for t in pyro.markov(range(T)):
                    with poutine.scale(scale=annealing):
                        s = pyro.sample(f"s_{t + 1}", self.step_distribution(pre[:, t], s, start=t == 0))
                    states.append(s)
        return torch.stack(states, dim=1)

    def log_prob(self, states: torch.Tensor, observations: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor | None = None) -> torch.Tensor:
        """``log q(s_{1:T} | o, r, a)`` of given states ``[B, T, D]``: ``[B]``, differentiable in the
        guide's parameters (the sleep phase maximises it on trajectories simulated by the model)."""
        pre = self._pre_activations(observations, actions, rewards)
        B, T, _ = states.shape
        prev = torch.cat([self.s0.expand(B, 1, -1), states[:, :-1]], dim=1)
        if self.config.combiner == "residual":
            return self._increments(pre).log_prob(states - prev).sum(-1)
        if self.config.combiner == "smoother":  # every step at once: the previous states are given
            maps = self.emission_maps()
            ev0, ev = (self.evidence(maps, observations, actions, rewards, t) for t in (0, slice(1, None)))
            c = self.reckoning(actions)
            c0, c1 = (None, None) if c is None else (c[:, 0], c[:, 1:])
            first = self.step_distribution(pre[:, 0], prev[:, 0], start=True, evidence=ev0, shift=c0).log_prob(states[:, 0])
            rest = self.step_distribution(pre[:, 1:], prev[:, 1:], prev_action=actions[:, :-1], evidence=ev, shift=c1)
            return first + rest.log_prob(states[:, 1:]).sum(-1)
        return sum(self.step_distribution(pre[:, t], prev[:, t], start=t == 0).log_prob(states[:, t]) for t in range(T))

    def start_distribution(self, observations: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor | None = None,
                           pre: torch.Tensor | None = None) -> TorchDistribution:
        """``q(s_1 | o, r, a)`` for a batch of episodes ``[B, T, ...]``, batch shape ``[B]``: the first step
        as :meth:`guide` draws it (``pre``: :meth:`_pre_activations`, if already computed)."""
        pre = self._pre_activations(observations, actions, rewards) if pre is None else pre
        shift = self.reckoning(actions)
        evidence = self.evidence(self.emission_maps(), observations, actions, rewards, 0)
        return self.step_distribution(pre[:, 0], self.s0.expand(actions.shape[0], -1), start=True, evidence=evidence,
                                      shift=None if shift is None else shift[:, 0])

    @torch.no_grad()
    def sample_states(self, observations: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor | None = None, mean: bool = False) -> torch.Tensor:
        """States ``[B, T, D]`` drawn from the guide (or, with ``mean``, each step's mixture mean
        given the previous mean), in plain torch."""
        B, T = actions.shape
        pre = self._pre_activations(observations, actions, rewards)
        if self.config.combiner == "residual":
            return self._residual_trajectory(pre, sample=not mean)[0]
        s = self.s0.expand(B, -1)
        states = []
        maps = self.emission_maps()
        c = self.reckoning(actions)
        for t in range(T):
            d = self.step_distribution(pre[:, t], s, start=t == 0, prev_action=actions[:, t - 1] if t > 0 else None,
                                       evidence=self.evidence(maps, observations, actions, rewards, t), shift=None if c is None else c[:, t])
            s = d.mean if mean else d.sample()
            states.append(s)
        return torch.stack(states, dim=1)


def _message_log_density(logits: torch.Tensor, m: torch.Tensor, v: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """The message mixture ``(logits [..., K], means and variances [..., K, D])``'s log-density in its
    first coordinate at the points ``x [..., S]`` (or ``[S]``, shared) -> ``[..., S]``."""
    m0, v0 = m[..., 0, None], v[..., 0, None]  # [..., K, 1] against the points [..., 1, S]
    x = x.unsqueeze(-2) if x.dim() > 1 else x
    log_pdf = -0.5 * ((x - m0) ** 2 / v0 + torch.log(2 * math.pi * v0))
    return torch.logsumexp(torch.log_softmax(logits, -1)[..., None] + log_pdf, dim=-2)


def _log_integral_of_exp_linear(values: torch.Tensor, h: float) -> torch.Tensor:
    """``log`` of the integral of ``exp`` of the function linear between ``values [..., M]`` at knots
    ``h`` apart -> ``[...]``; per segment ``h exp((a + b) / 2) sinh(d) / d`` with ``d = (b - a) / 2``."""
    a, b = values[..., :-1], values[..., 1:]
    d = (0.5 * (b - a)).abs()
    dd = d.clamp(min=1e-3)
    log_sinhc = torch.where(d < 1e-3, d**2 / 6, dd + torch.log1p(-torch.exp(-2 * dd)) - torch.log(2 * dd))
    return torch.logsumexp(0.5 * (a + b) + log_sinhc, -1) + math.log(h)


class _Drawn(TorchDistribution):
    """One step of the residual guide, ``q(s_t | s_{t-1}) = mixture(s_{t-1} + delta, ...)``, whose
    reparameterised draw and log-density were computed for all steps at once.

    ``rsample`` returns that draw; ``log_prob`` of that very tensor returns the cached value (same
    graph, same gradients); any other value is scored exactly, so replaying it stays correct.
    """

    arg_constraints = {}
    support = constraints.real_vector
    has_rsample = True

    def __init__(self, delta, scales, logits, s_prev, value, log_q):
        self._inc = MixtureOfDiagNormals(delta, scales, logits)
        self._s_prev, self._value, self._log_q = s_prev, value, log_q
        super().__init__(logits.shape[:-1], delta.shape[-1:], validate_args=False)

    def rsample(self, sample_shape=torch.Size()):
        if sample_shape:
            return self._s_prev + self._inc.rsample(sample_shape)
        return self._value

    def sample(self, sample_shape=torch.Size()):
        return self.rsample(sample_shape).detach()

    def log_prob(self, value):
        if value is self._value:
            return self._log_q
        return self._inc.log_prob(value - self._s_prev)

    def expand(self, batch_shape, _instance=None):
        if torch.Size(batch_shape) == self.batch_shape:
            return self
        raise NotImplementedError("the residual guide's steps are not meant to be expanded")
