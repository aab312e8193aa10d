"""Where Rewards-Only learns the reward: the pretrained model's own posterior over states.

A pretrained model's reward-free posterior places the robot (exact R^2 0.94-0.99 on the grid) where
its amortised guide may not (docs/findings.md#where-rewards-only-learns-the-reward). Rewards-Only
draws paths from that posterior once for every episode, exactly on a grid for a 1-D latent and by
the particle smoother (:mod:`.smoother`) for a larger one. It then fits the reward net by SVI with
:class:`PathGuide`, which gives each episode one of its paths as a point mass. With the environment
model held, the ``Trace_ELBO`` gradient in the reward net is then
``E_posterior[grad log p(r | s, a)]``: the Monte Carlo EM step, and the reward stays a site of the
Pyro model.
"""

from __future__ import annotations

import torch

from .init.exact_guide import latent_grid
from .init.grid_hmm import posterior_cells
from .objectives import point_mass_guide
from .smoother import particle_smoother


@torch.no_grad()
def posterior_paths(
    model, obs: torch.Tensor, act: torch.Tensor, n_paths: int = 16, seed: int = 0, rew: torch.Tensor | None = None,
    points: int = 241, chunk: int = 500, smoother_particles: int = 512,
) -> torch.Tensor:
    """``n_paths`` state paths ``[N, n_paths, T, D]`` per episode from ``model``'s posterior
    ``p(s | o, a)`` for ``obs [N, T, K]``, ``act [N, T]`` (``p(s | o, r, a)`` given ``rew [N, T]``,
    with the model's current reward net): backward sampling on a grid of
    ``points`` for a 1-D latent (each draw spread uniformly within its cell), otherwise the particle
    smoother's backward paths with ``smoother_particles`` per episode. A seed gives the same paths."""
    if not (isinstance(n_paths, int) and n_paths >= 1):
        raise ValueError(f"n_paths must be a positive integer, got {n_paths!r}")
    if model.latent_dim > 1:
        return particle_smoother(model, obs, act, rew, n_particles=smoother_particles, n_paths=n_paths, seed=seed).paths
    gen = torch.Generator().manual_seed(seed)
    grid = latent_grid(model, points)
    h = float(grid[1] - grid[0])
    out = []
    for i in range(0, len(act), chunk):
        sl = slice(i, i + chunk)
        cells = posterior_cells(model, grid, obs[sl], act[sl], None if rew is None else rew[sl], n_paths, gen)  # [n, M, T]
        out.append(grid.float()[cells] + h * (torch.rand(cells.shape, generator=gen) - 0.5))
    return torch.cat(out)[..., None].to(obs.device)


class PathGuide:
    """A Pyro guide over the model's latent sites that places each episode at one of its stored
    ``paths [N, M, T, D]``, a point mass per site: ``draw="random"`` picks one of the ``M`` per episode
    at each call (training), ``"all"`` scores every path (``guide`` is then called on the episodes
    repeated ``M`` times, path-major, as :func:`heldout_score` does)."""

    def __init__(self, paths: torch.Tensor, draw: str = "random"):
        if draw not in ("random", "all"):
            raise ValueError(f"draw must be 'random' or 'all', got {draw!r}")
        self.paths, self.draw = paths, draw

    def states(self, index: torch.Tensor) -> torch.Tensor:
        """The paths ``[B, T, D]`` for episodes ``index [B]`` (for ``"all"``: ``index`` repeated, path-major)."""
        N, M = self.paths.shape[:2]
        if self.draw == "all":
            return self.paths[index, torch.arange(len(index), device=index.device) // (len(index) // M)]
        return self.paths[index, torch.randint(0, M, (len(index),), device=index.device)]

    def guide(self, observations, actions, rewards=None, index=None, n_total=None, annealing=1.0, **_):
        """The guide's Pyro program on a batch (the arguments of ``DelipModel.model``); no parameters."""
        index = torch.arange(actions.shape[0], device=actions.device) if index is None else index
        point_mass_guide(self.states(index), index, n_total, annealing)


@torch.no_grad()
def heldout_score(model, paths: torch.Tensor, obs: torch.Tensor, act: torch.Tensor, rew: torch.Tensor) -> float:
    """``E_posterior[log p(o, r, s | a)]`` per step, averaged over every stored path ``paths [N, M, T, D]``
    of the episodes ``obs``, ``act``, ``rew``: the ELBO of :class:`PathGuide` (whose entropy term is 0),
    by Pyro's ``Trace_ELBO``; with the environment model held it moves with the reward's fit alone."""
    from pyro.infer import Trace_ELBO

    N, M = paths.shape[:2]
    guide = PathGuide(paths, draw="all")
    rep = torch.arange(N, device=act.device).repeat(M)
    loss = Trace_ELBO().loss(
        lambda o, a, r, i: model.model(o, a, r, index=i, register=False),
        lambda o, a, r, i: guide.guide(o, a, r, index=i),
        obs[rep], act[rep], rew[rep], rep,
    )
    return -loss / (M * act.numel())
