"""A particle smoother on a fitted model: forward filtering, backward simulation (FFBSi).

Where no grid gives the exact posterior (a latent of more than one dimension), this gives what a
perfect guide would: the smoothing means ``E[s_t | o, r, a]`` and an estimate of the model's
log-likelihood ``log p(o, r | a)``.

The forward pass is the planner's bootstrap filter (:mod:`delip_pyro.planning.filtering`: the
transition as proposal, weights by the observation and reward likelihoods, systematic resampling
when the effective sample size is low), run on every episode at once and without jitter, so that
the backward pass can weigh each particle by the transition density. One change: the particles
are split into **islands** of 16, each a slab of the prior's draws across the direction the
observations tell apart, and resampling happens within an island only, each island keeping its
total weight. A plain filter resamples away every hypothesis that is behind, and the doors task is
full of them: the doors look alike, and a model's posterior can be confidently wrong for tens of
steps before a wall or a reward puts it right, when a plain filter has no particle left where the
posterior moves. The islands keep such hypotheses, at their small weights, until the evidence
turns. On a known-good 1-D model (100 episodes of 100 steps, exact grid posterior R^2 0.96) the
smoother's means reached R^2 0.97-0.99 with 256-1,024 particles, a plain filter 0.59-0.71.
What the islands cannot keep is a hypothesis that is behind *inside* an island; on the model of
``tests/test_smoother.py`` the smoother misses a mode of the model's own posterior on about 7% of
episodes (there, modes the true position does not support).

The backward pass draws paths from the joint smoothing distribution, ``p(s_t | s_{t+1}, o_{1:t})
~ W_t f(s_{t+1} | s_t)``; the means average that kernel's mean over the paths (Rao-Blackwellised).
The log-likelihood is the filter's normalising constant, an unbiased estimate of ``p(o, r | a)``.
Its log is therefore low on average, by an amount that shrinks with the number of particles.

Plain torch and numpy, on any model with ``prior_params``, ``transition_params``,
``observation_params`` and ``reward_params`` (a :class:`~delip_pyro.planning.learned_simulator.FittedModel`);
arrays are ``[episodes, particles, ...]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..envs import N_ACTIONS
from ..planning.filtering import systematic_resample


@dataclass
class SmootherResult:
    """The smoother's output for ``N`` episodes of ``T`` steps."""

    means: torch.Tensor  # [N, T, D] smoothing means E[s_t | o, r, a]
    paths: torch.Tensor  # [N, M, T, D] paths drawn from the joint smoothing distribution
    log_likelihood: torch.Tensor  # [N] float64: estimate of log p(o, r | a) per episode
    ess: torch.Tensor  # [N, T] the filter's effective sample size at each step, before resampling
    n_particles: int  # per episode (rounded down to whole islands)

    def log_likelihood_per_step(self) -> float:
        """The mean log-likelihood estimate per step."""
        return float(self.log_likelihood.mean()) / self.means.shape[1]


def _log_likelihood(model, s: torch.Tensor, o: torch.Tensor, a: torch.Tensor, r: torch.Tensor | None) -> torch.Tensor:
    """``log p(o | s) + log p(r | s, a)`` of particles ``s [n, P, D]`` for one step's ``o [n, K]``,
    ``a [n]``, ``r [n]`` or None -> ``[n, P]`` float64."""
    n, P, D = s.shape
    flat = s.reshape(n * P, D)
    loc, scale = model.observation_params(flat)
    log_g = torch.distributions.Normal(loc, scale).log_prob(o[:, None, :].expand(n, P, -1).reshape(n * P, -1)).sum(-1)
    if r is not None:
        r_loc, r_scale = model.reward_params(flat, a[:, None].expand(n, P).reshape(-1))
        log_g = log_g + torch.distributions.Normal(r_loc, r_scale).log_prob(r[:, None].expand(n, P).reshape(-1))
    return log_g.view(n, P).double()


def _transition(model, s: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``p(s' | s, a)`` of particles ``s [n, P, D]`` under ``a [n]``: ``(loc, scale)``, each ``[n, P, D]``."""
    n, P, D = s.shape
    loc, scale = model.transition_params(s.reshape(n * P, D), a[:, None].expand(n, P).reshape(-1))
    return loc.view(n, P, D), scale.view(n, P, D)


def _gumbel_argmax(logits: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """One index per row drawn from ``softmax(logits)`` (Gumbel-max), ``[..., P] -> [...]``."""
    u = torch.rand(logits.shape, generator=gen, dtype=logits.dtype).to(logits.device).clamp_(torch.finfo(logits.dtype).tiny, 1.0)
    return torch.argmax(logits - torch.log(-torch.log(u)), dim=-1)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x [n, P, D]`` at particle indices ``idx [n, M]`` -> ``[n, M, D]``."""
    return torch.gather(x, 1, idx[..., None].expand(-1, -1, x.shape[-1]))


@torch.no_grad()
def particle_smoother(
    model,
    observations: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor | None = None,
    n_particles: int = 512,
    n_paths: int = 32,
    resample_threshold: float = 0.5,
    seed: int = 0,
    batch_size: int = 100,
    particles_per_island: int = 16,
) -> SmootherResult:
    """Smooth ``observations [N, T, K]``, ``actions [N, T]`` (``actions[:, t]`` moves from ``t`` to
    ``t + 1`` and is the action of ``rewards[:, t]``) and ``rewards [N, T]`` (None: no reward term)
    with ``n_particles`` per episode in islands of ``particles_per_island`` (one island: the plain
    bootstrap filter) and ``n_paths`` backward paths, ``batch_size`` episodes at a time; a seed
    gives the same answer. The means are Rao-Blackwellised over the backward step: at each ``t``, the mean of the backward
    kernel ``p(s_t | s_{t+1}, o_{1:t})`` over the particles, averaged over the paths."""
    for name, v in (("n_particles", n_particles), ("n_paths", n_paths), ("batch_size", batch_size), ("particles_per_island", particles_per_island)):
        if not (isinstance(v, int) and v >= 1):
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    if not 0 <= resample_threshold <= 1:
        raise ValueError(f"resample_threshold must be in [0, 1], got {resample_threshold}")
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    parts = [
        _smooth_batch(model, observations[b : b + batch_size], actions[b : b + batch_size],
                      None if rewards is None else rewards[b : b + batch_size], n_particles, n_paths, resample_threshold, gen, rng,
                      particles_per_island)
        for b in range(0, actions.shape[0], batch_size)
    ]
    means, paths, ll, ess = (torch.cat(x) for x in zip(*parts))
    S, m = _islands(n_particles, particles_per_island)
    return SmootherResult(means=means, paths=paths, log_likelihood=ll, ess=ess, n_particles=S * m)


def _islands(n_particles: int, per_island: int) -> tuple[int, int]:
    """``(islands, particles in each)`` for ``n_particles`` in islands of ``per_island``."""
    S = max(1, n_particles // per_island)
    return S, n_particles // S


def _informative_direction(model, s: torch.Tensor, actions: int) -> torch.Tensor:
    """The unit direction ``[D]`` along which the model's predicted observations and rewards change
    most over particles ``s [n, P, D]``: the top eigenvector of ``E[J^T J]``, ``J`` their Jacobian in
    the state by central differences (a tenth of the particles' spread)."""
    n, P, D = s.shape
    if D == 1:
        return torch.ones(1, dtype=s.dtype, device=s.device)
    flat = s.reshape(n * P, D)
    h = 0.1 * flat.std(0).clamp_min(1e-6)
    a = torch.arange(n * P, device=s.device) % actions

    def predict(x):
        return torch.cat([model.observation_params(x)[0], model.reward_params(x, a)[0][:, None]], -1)

    J = torch.stack([(predict(flat + h[d] * e) - predict(flat - h[d] * e)) / (2 * h[d])
                     for d, e in enumerate(torch.eye(D, dtype=s.dtype, device=s.device))], -1)  # [nP, K + 1, D]
    gram = torch.einsum("nkd,nke->de", J, J).double()
    return torch.linalg.eigh(gram)[1][:, -1].to(s.dtype)


def _smooth_batch(model, obs, act, rew, P: int, M: int, threshold: float, gen: torch.Generator, rng: np.random.Generator, m: int):
    """:func:`particle_smoother` on one batch of ``n`` episodes: ``(means, paths, log-likelihood, ess)``."""
    n, T = act.shape
    loc0, scale0 = model.prior_params()
    D = loc0.shape[-1]
    device, dtype = loc0.device, loc0.dtype

    def noise(*shape):
        return torch.randn(shape, generator=gen, dtype=dtype).to(device)

    # forward: the bootstrap filter, keeping every step's particles and normalised log weights
    S, m = _islands(P, m)
    P = S * m
    s = loc0 + scale0 * noise(n, P, D)
    # each island a slab of the prior's draws across the direction that the observations tell apart
    order = (s @ _informative_direction(model, s, getattr(model, "n_actions", N_ACTIONS))).argsort(1)
    s = torch.gather(s, 1, order[..., None].expand(n, P, D))
    log_w = _log_likelihood(model, s, obs[:, 0], act[:, 0], None if rew is None else rew[:, 0])
    c = torch.logsumexp(log_w, -1)
    ll = c - math.log(P)
    log_W = log_w - c[:, None]
    xs, log_Ws, ess = [s], [log_W], [1.0 / log_W.exp().square().sum(-1)]
    keep = torch.arange(m, device=device).expand(n, S, m)
    offset = (torch.arange(S, device=device) * m)[None, :, None]
    for t in range(1, T):
        lw = log_W.view(n, S, m)
        island = torch.logsumexp(lw, -1)  # [n, S]
        within = lw - island[..., None]
        low = 1.0 / within.exp().square().sum(-1) < threshold * m  # [n, S]
        if bool(low.any()):
            idx = keep.clone()
            idx[low] = torch.as_tensor(systematic_resample(within[low].exp().cpu().numpy(), m, rng), device=device)
            s = torch.gather(s, 1, (idx + offset).view(n, P)[..., None].expand(n, P, D))
            lw = torch.where(low[..., None], (island - math.log(m))[..., None].expand(n, S, m), lw)
            log_W = lw.reshape(n, P)
        loc, scale = _transition(model, s, act[:, t - 1])
        s = loc + scale * noise(n, P, D)
        log_w = log_W + _log_likelihood(model, s, obs[:, t], act[:, t], None if rew is None else rew[:, t])
        c = torch.logsumexp(log_w, -1)
        ll = ll + c
        log_W = log_w - c[:, None]
        xs.append(s)
        log_Ws.append(log_W)
        ess.append(1.0 / log_W.exp().square().sum(-1))

    # backward simulation: paths from the last step's weights, then p(s_t | s_{t+1}) ~ W_t f(s_{t+1} | s_t)
    W_last = log_Ws[-1].to(dtype)
    paths = [_gather(xs[-1], _gumbel_argmax(W_last[:, None, :].expand(n, M, P), gen))]  # [n, M, D] per step, last first
    means = [(W_last.exp()[..., None] * xs[-1]).sum(1)]
    for t in range(T - 2, -1, -1):
        loc, scale = _transition(model, xs[t], act[:, t])
        log_f = torch.distributions.Normal(loc[:, None], scale[:, None]).log_prob(paths[-1][:, :, None, :]).sum(-1)  # [n, M, P]
        logits = log_Ws[t].to(dtype)[:, None, :] + log_f
        means.append((torch.softmax(logits, -1) @ xs[t]).mean(1))
        paths.append(_gather(xs[t], _gumbel_argmax(logits, gen)))
    return torch.stack(means[::-1], 1), torch.stack(paths[::-1], 2), ll, torch.stack(ess, 1)
