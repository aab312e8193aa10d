"""The guide's start: fit it to the model's own exact posterior on real episodes (forward KL).

For a model whose first latent coordinate carries the world (the grid-EM start), exact inference on
a grid gives, for every training episode, the joint smoothing posterior and the backward messages.
The guide learns both from them: ``log q`` of paths drawn from the exact posterior (backward
sampling), and, for the smoother combiner, its message heads by cross-entropy with the exact
messages. Unlike the sleep phase it reads real episodes, and unlike the ELBO it is mass-covering;
docs/findings.md#does-the-guide-localise has the measurements.
"""

from __future__ import annotations

from typing import Callable

import torch

from ..objectives import minimise
from .grid_hmm import backward_messages, forward, model_on_grid, sample_paths


def latent_grid(model, points: int, around: torch.Tensor | None = None, pad: float = 0.1) -> torch.Tensor:
    """A grid ``[points]`` (float64) over the first latent coordinate that covers the prior's +-4 sd,
    the transition's box if it has one, and ``around`` (e.g. states), widened by ``pad`` of its span."""
    loc0, scale0 = (float(v[0]) for v in model.prior_params())
    lo, hi = loc0 - 4 * scale0, loc0 + 4 * scale0
    tr = model.transition
    if getattr(tr, "bounded", False):
        lo, hi = min(lo, float(tr.low.detach()[0])), max(hi, float(tr.high.detach()[0]))
    if around is not None:
        lo, hi = min(lo, float(around[..., 0].min())), max(hi, float(around[..., 0].max()))
    margin = pad * (hi - lo)
    return torch.linspace(lo - margin, hi + margin, points, dtype=torch.float64)


class GridPosterior:
    """The exact posterior of ``model`` on a grid for episodes ``obs [N, T, K]``, ``act [N, T]``,
    ``rew [N, T]`` or None: filtering distributions and backward messages, ``[N, T, G]`` each
    (float32), computed in chunks of ``chunk`` episodes; the model's latent beyond the first
    coordinate is read at the prior's mean. ``include_step=False``: the messages of the rest of the
    episode alone (for a guide that puts the model's emission into its steps); ``include_first_step``
    decides it for ``t = 1`` alone (default: ``include_step``)."""

    def __init__(self, model, obs, act, rew, points: int = 241, chunk: int = 500, include_step: bool = True,
                 include_first_step: bool | None = None):
        self.grid = latent_grid(model, points)
        self.act = act
        alphas, messages = [], []
        with torch.no_grad():
            for i in range(0, len(act), chunk):
                sl = slice(i, i + chunk)
                log_p0, P, log_e = model_on_grid(model, self.grid, obs[sl].double(), act[sl], None if rew is None else rew[sl].double())
                alphas.append(forward(log_p0, P, log_e, act[sl])[1].float())
                messages.append(backward_messages(P, log_e, act[sl], include_step, include_first_step).float())
        self.P = P.float()
        self.alpha, self.messages = torch.cat(alphas), torch.cat(messages)

    @classmethod
    def for_guide(cls, model, guide_config, obs, act, rew, points: int = 241) -> "GridPosterior":
        """The exact messages a guide of ``guide_config`` learns: where its step holds the model's
        emission (:meth:`GuideConfig.tilts`), those of the rest of the episode alone."""
        return cls(model, obs, act, rew, points=points, include_step=not guide_config.tilts(False),
                   include_first_step=not guide_config.tilts(True))

    def draw(self, index: torch.Tensor, n_points: int, generator: torch.Generator,
             paths: bool = True) -> tuple[torch.Tensor | None, torch.Tensor]:
        """For episodes ``index [B]``: paths from the joint posterior ``[B, T, 1]`` (None unless
        ``paths``) and ``n_points`` draws from each step's backward message ``[B, T, n_points]``,
        spread uniformly within their cells."""
        grid, h = self.grid.float(), float(self.grid[1] - self.grid[0])
        cells = sample_paths(self.alpha[index], self.P, self.act[index], generator) if paths else None
        msg = self.messages[index]
        B, T, G = msg.shape
        points = torch.multinomial(msg.reshape(B * T, G) + 1e-30, n_points, replacement=True, generator=generator).view(B, T, n_points)

        def jitter(c):
            return grid[c] + h * (torch.rand(c.shape, generator=generator) - 0.5)

        return None if cells is None else jitter(cells)[..., None], jitter(points)


def fit_guide_to_posterior(
    guide, posterior: GridPosterior, obs, act, rew, steps: int, batch_size: int = 100, lr: float = 3e-3,
    n_points: int = 16, seed: int = 0, on_step: Callable[[float], None] | None = None, fit_paths: bool = True,
) -> list[float]:
    """Train ``guide`` on the exact posterior of the episodes ``posterior`` was computed on: maximise
    ``log q`` of its paths (``fit_paths``) and (smoother combiner) the messages' fit, per step.
    Returns the loss per step (nats per time step)."""
    if not fit_paths and guide.config.combiner != "smoother":
        raise ValueError(f"fit_paths=False leaves nothing to fit for the {guide.config.combiner!r} combiner (it has no message)")
    gen = torch.Generator().manual_seed(seed)
    D = guide.latent_dim

    def loss():
        b = torch.randint(0, len(act), (batch_size,), generator=gen)
        paths, points = posterior.draw(b, n_points, gen, paths=fit_paths)
        r = rew[b] if rew is not None and guide.config.reward_input else None
        total = 0.0
        if fit_paths:  # coordinates beyond the first are not on the grid: the guide learns them at the prior's mean, 0
            states = torch.cat([paths, torch.zeros(*paths.shape[:2], D - 1)], -1)
            total = -guide.log_prob(states, obs[b], act[b], r).mean() / act.shape[1]
        if guide.config.combiner == "smoother":
            weights = torch.full(points.shape, 1.0 / n_points)
            total = total + guide.message_cross_entropy(obs[b], act[b], r, points, weights).mean()
        return total

    return minimise(guide.parameters(), loss, steps, lr, on_step)


@torch.no_grad()
def exact_log_likelihoods(model, obs, act, rew, points: int = 241, chunk: int = 500) -> torch.Tensor:
    """The model's exact ``log p(o, r | a)`` of each episode ``[N]`` (float64) on a grid of its first
    latent coordinate (exact for a 1-D latent), for ``obs [N, T, K]``, ``act [N, T]``, ``rew [N, T]`` or None."""
    grid = latent_grid(model, points)
    out = []
    for i in range(0, len(act), chunk):
        sl = slice(i, i + chunk)
        log_p0, P, log_e = model_on_grid(model, grid, obs[sl].double(), act[sl], None if rew is None else rew[sl].double())
        out.append(forward(log_p0, P, log_e, act[sl])[0])
    return torch.cat(out)


START_LOG_FLOOR = -69.0  # log 1e-30: where the exact posterior of s_1 has no mass


@torch.no_grad()
def exact_start_log_posteriors(model, obs, act, rew, points: int = 241, chunk: int = 400) -> tuple[torch.Tensor, torch.Tensor]:
    """The grid ``[G]`` and the model's exact ``log p(s_1 | o, r, a)`` on it ``[N, G]`` (float64,
    normalised on the grid, floored at ``START_LOG_FLOOR``): the prior times the first step's
    backward message, no forward pass needed."""
    grid = latent_grid(model, points)
    out = []
    for i in range(0, len(act), chunk):
        sl = slice(i, i + chunk)
        log_p0, P, log_e = model_on_grid(model, grid, obs[sl].double(), act[sl], None if rew is None else rew[sl].double())
        beta = backward_messages(P, log_e, act[sl])[:, 0]  # [n, G]: what the whole episode says about s_1
        out.append(torch.log_softmax(log_p0 + torch.log(beta.clamp_min(1e-300)), -1).clamp_min(START_LOG_FLOOR))
    return grid, torch.cat(out)


def exact_log_likelihood(model, obs, act, rew, points: int = 241, chunk: int = 500) -> float:
    """The model's exact ``log p(o, r | a)`` per step over all episodes (:func:`exact_log_likelihoods`)."""
    return float(exact_log_likelihoods(model, obs, act, rew, points, chunk).sum()) / act.numel()
