"""Where Rewards-Only learns the reward: the pretrained model's own posterior over states.

A pretrained model's reward-free posterior places the robot (exact R^2 0.94-0.99 on the grid) where
its amortised guide may not (docs/findings.md#where-rewards-only-learns-the-reward). Rewards-Only
draws paths from that posterior for every episode, exactly on a grid for a 1-D latent and by the
particle smoother (:mod:`.smoother`) for a larger one, and fits the reward net by SVI at them:
the Monte Carlo EM step. With the environment model held, the ``Trace_ELBO`` of the full model
under :class:`PathGuide` (each episode at one of its paths, a point mass) has the reward net's
gradient ``E_posterior[grad log p(r | s, a)]`` of the reward site alone; the training step runs that
site (``DelipModel.reward_model``), which gives the same gradient without the environment's
100 sites per episode, and the reward stays a site of the Pyro model.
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


class PathScore:
    """:func:`heldout_score` of fixed ``paths [N, M, T, D]`` as the reward net changes, to the bit:
    the environment's sites, held, are scored once, and each call adds the reward site's
    log-probability as ``Trace.log_prob_sum`` would (the reward site comes last in the trace)."""

    @torch.no_grad()
    def __init__(self, model, paths: torch.Tensor, obs: torch.Tensor, act: torch.Tensor, rew: torch.Tensor):
        from pyro import poutine
        from pyro.poutine.util import prune_subsample_sites

        N, M = paths.shape[:2]
        rep = torch.arange(N, device=act.device).repeat(M)
        guide = PathGuide(paths, draw="all")
        self.model, self.paths, self.per = model, paths, M * act.numel()
        self.states, self.act, self.rew, self.rep = guide.states(rep), act[rep], rew[rep], rep
        guide_trace = poutine.trace(guide.guide).get_trace(obs[rep], self.act, None, rep)
        env = poutine.trace(poutine.replay(model.model, trace=guide_trace)).get_trace(obs[rep], self.act, None, index=rep, register=False)
        self.environment = prune_subsample_sites(env).log_prob_sum()

    @torch.no_grad()
    def __call__(self) -> float:
        from pyro import poutine
        from pyro.poutine.util import prune_subsample_sites

        trace = poutine.trace(self.model.reward_model).get_trace(self.states, self.act, self.rew, index=self.rep, register=False)
        return float(self.environment + prune_subsample_sites(trace).log_prob_sum()) / self.per
