"""Exact inference for a 1-D latent discretised on a grid: the forward and forward-backward algorithms.

The probes use it to separate the model's likelihood landscape from amortised inference: on a grid,
``log p(o, r | a)`` and the smoothing posteriors are exact (and differentiable, for the forward pass).
"""

from __future__ import annotations

import math

import torch


def resolvable_scale(grid: torch.Tensor, scale):
    """A Gaussian's ``scale`` widened by half a grid cell: a narrower one cannot be represented on ``grid``."""
    return (scale**2 + (float(grid[1] - grid[0]) / 2) ** 2) ** 0.5


def gaussian_moves(grid: torch.Tensor, loc: torch.Tensor, scale) -> torch.Tensor:
    """Row-normalised ``s' ~ N(loc[a, i], scale)`` from each cell ``i`` of ``grid [G]``: ``loc [A, G]``,
    ``scale`` a number or ``[A, G]`` -> ``[A, G, G]``."""
    scale = torch.as_tensor(scale, dtype=grid.dtype)
    if scale.dim():
        scale = scale[..., None]
    return torch.softmax(torch.distributions.Normal(loc[..., None], scale).log_prob(grid), dim=-1)


def move_matrices(grid: torch.Tensor, moves, scale: float, clip: float | None = None) -> torch.Tensor:
    """Row-normalised Gaussian moves ``s' ~ N(clip(s + move_a), scale)`` on ``grid [G]``, one per
    action: ``[A, G, G]``. ``clip`` bounds the mean to ``[-clip, clip]`` (walls); None: linear moves."""
    loc = grid + torch.as_tensor([float(d) for d in moves], dtype=grid.dtype)[:, None]
    if clip is not None:
        loc = loc.clamp(-clip, clip)
    return gaussian_moves(grid, loc, scale)


def model_on_grid(model, grid: torch.Tensor, obs: torch.Tensor, act: torch.Tensor, rew: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A state-space model (``prior_params``, ``transition_params``, ``observation_params``,
    ``reward_params`` and ``n_actions``, as :class:`~delip_pyro.inference.model.DelipModel`) as an HMM on ``grid [G]``
    along its first latent coordinate (exact for a 1-D latent; further coordinates are held at the prior's mean):
    ``(log_p0 [G], P [A, G, G], log_e [B, T, G])`` for ``obs [B, T, K]``, ``act [B, T]``, ``rew [B, T]``
    or None, in ``grid``'s dtype; differentiable in the model's parameters."""
    G, A = len(grid), model.n_actions
    loc0, scale0 = model.prior_params()
    g = loc0.detach().expand(G, -1).clone()
    g[:, 0] = grid.to(loc0.dtype)
    log_p0 = torch.log_softmax(torch.distributions.Normal(loc0[0].to(grid.dtype), scale0[0].to(grid.dtype)).log_prob(grid), 0)
    moves = [model.transition_params(g, torch.full((G,), a, dtype=torch.long)) for a in range(A)]
    loc = torch.stack([m[0][:, 0] for m in moves]).to(grid.dtype)  # [A, G]
    P = gaussian_moves(grid, loc, resolvable_scale(grid, torch.stack([m[1][:, 0] for m in moves]).to(grid.dtype)))
    o_loc, o_scale = (v.to(grid.dtype) for v in model.observation_params(g))
    r_loc = r_scale = None
    if rew is not None:
        r_loc, r_scale = model.reward_params(g.repeat(A, 1), torch.arange(A).repeat_interleave(G))
        r_loc, r_scale = r_loc.view(A, G).to(grid.dtype), r_scale.view(A, G).to(grid.dtype)
    log_e = gaussian_emissions(obs.to(grid.dtype), act, None if rew is None else rew.to(grid.dtype), o_loc, o_scale, r_loc, r_scale)
    return log_p0, P, log_e


def gaussian_emissions(obs: torch.Tensor, act: torch.Tensor, rew: torch.Tensor | None, o_loc: torch.Tensor, o_scale: torch.Tensor,
                       r_loc: torch.Tensor | None = None, r_scale: torch.Tensor | None = None) -> torch.Tensor:
    """``log p(o_t, r_t | s_t = cell)`` ``[B, T, G]`` for ``obs [B, T, K]``, ``act [B, T]``, ``rew [B, T]``
    or None, per-cell observation Gaussians ``o_loc, o_scale [G, K]`` and reward Gaussians per action
    ``r_loc, r_scale [A, G]`` (each step reads its own action's row)."""
    log_e = _gaussian_terms(obs) @ _gaussian_weights(o_loc.T, o_scale.T)
    if rew is not None:
        # the action's one-hot spreads each step's reward terms over A blocks, one per action
        one_hot = torch.nn.functional.one_hot(act, r_loc.shape[0]).to(obs.dtype)
        terms = (_gaussian_terms(rew[..., None])[..., :, None] * one_hot[..., None, :]).flatten(-2)
        log_e = log_e + terms @ _gaussian_weights(r_loc, r_scale)  # rows (term, action), as terms' columns
    return log_e


def _gaussian_terms(x: torch.Tensor) -> torch.Tensor:
    """``x [..., K]`` -> ``[..., 3K]``: ``(x^2, x, 1)`` per coordinate, what :func:`_gaussian_weights` weighs."""
    return torch.cat([x * x, x, torch.ones_like(x)], -1)


def _gaussian_weights(loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``loc, scale [K, G]`` -> ``W [3K, G]`` with ``_gaussian_terms(x) @ W = sum_k log N(x_k; loc[k, g], scale[k, g])``:
    the square expanded, so that every step is scored on the whole grid by one matrix product
    (the broadcast log-density over ``[B, T, G, K]`` was 15x slower)."""
    prec = scale.pow(-2)
    const = -0.5 * loc * loc * prec - scale.log() - 0.5 * math.log(2 * math.pi)
    return torch.cat([-0.5 * prec, loc * prec, const], 0)


def _flush(x: torch.Tensor, tiny: float = 1e-150) -> torch.Tensor:
    """``x`` with entries below ``tiny`` set to 0: products of such entries are subnormal numbers,
    and arithmetic on those is 10x slower."""
    return x.masked_fill(x < tiny, 0.0)


def _predict(alpha: torch.Tensor, P: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """``sum_i alpha[b, i] P[act[b], i, j]`` for ``alpha [B, G]``, ``act [B]`` -> ``[B, G]``."""
    B, G = alpha.shape
    A = P.shape[0]
    # one matrix product for every action at once ([G, A*G]), then each row's own: einsum's path was 6x slower
    every = (alpha @ P.permute(1, 0, 2).reshape(G, A * G)).view(B, A, G)
    return every.gather(1, act.view(-1, 1, 1).expand(B, 1, G))[:, 0]


def forward(log_p0: torch.Tensor, P: torch.Tensor, log_e: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Initial ``log_p0 [G]``, moves ``P [A, G, G]``, emission log-densities ``log_e [B, T, G]``,
    actions ``act [B, T]`` (``act[:, t]`` moves from ``t`` to ``t + 1``) -> ``(log p [B], filtering
    distributions [B, T, G])``."""
    T = act.shape[1]
    P = _flush(P)
    la = log_p0 + log_e[:, 0]
    total, alphas = 0.0, []
    for t in range(T):
        if t > 0:
            la = torch.log(_predict(alphas[-1], P, act[:, t - 1]).clamp_min(1e-30)) + log_e[:, t]
        c = torch.logsumexp(la, -1, keepdim=True)
        total = total + c[:, 0]
        alphas.append(_flush(torch.exp(la - c)))
    return total, torch.stack(alphas, 1)


@torch.no_grad()
def smooth(log_p0: torch.Tensor, P: torch.Tensor, log_e: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward-backward: ``(log p [B], smoothing posteriors p(s_t | o_{1:T}, r_{1:T}, a) [B, T, G])``
    for the arguments of :func:`forward`."""
    total, alpha = forward(log_p0, P, log_e, act)
    T = act.shape[1]
    m = log_e.max(-1, keepdim=True).values
    P = _flush(P)
    e = _flush(torch.exp(log_e - m))  # emissions up to a per-step constant, which the normalisation removes
    gamma = torch.empty_like(alpha)
    gamma[:, T - 1] = alpha[:, T - 1]
    beta = torch.ones_like(alpha[:, 0])
    A, B, G = P.shape[0], *beta.shape
    P_back = P.permute(2, 0, 1).reshape(G, A * G)  # [j, (a, i)] = P[a, i, j]
    for t in range(T - 2, -1, -1):
        # beta_t(i) = sum_j P[a_t](i, j) e_{t+1}(j) beta_{t+1}(j), rescaled each step (only ratios matter)
        every = ((beta * e[:, t + 1]) @ P_back).view(B, A, G)
        beta = every.gather(1, act[:, t].view(-1, 1, 1).expand(B, 1, G))[:, 0]
        beta = _flush(beta / beta.sum(-1, keepdim=True).clamp_min(1e-300))
        g = alpha[:, t] * beta
        gamma[:, t] = g / g.sum(-1, keepdim=True).clamp_min(1e-300)
    return total, gamma


@torch.no_grad()
def backward_messages(P: torch.Tensor, log_e: torch.Tensor, act: torch.Tensor, include_step: bool = True,
                      include_first_step: bool | None = None) -> torch.Tensor:
    """``p(o_{t:T}, r_{t:T} | s_t, a)`` as a function of ``s_t``, normalised over the grid: what the step
    and the rest of the episode say about ``s_t`` ``[B, T, G]`` (the arguments of :func:`forward`).
    Times the one-step prediction ``p(s_t | o_{<t})`` it is the smoothing posterior. Without
    ``include_step``, what the rest of the episode alone says, ``p(o_{t+1:T}, r_{t+1:T} | s_t, a)``;
    ``include_first_step`` (default: ``include_step``) decides it for ``t = 1`` alone."""
    first = include_step if include_first_step is None else include_first_step
    B, T, G = log_e.shape
    A = P.shape[0]
    P = _flush(P)
    e = _flush(torch.exp(log_e - log_e.max(-1, keepdim=True).values))
    P_back = P.permute(2, 0, 1).reshape(G, A * G)  # [j, (a, i)] = P[a, i, j]
    out = torch.empty_like(e)
    beta = torch.ones(B, G, dtype=e.dtype)
    for t in range(T - 1, -1, -1):
        with_step = first if t == 0 else include_step
        if not with_step:
            out[:, t] = beta / beta.sum(-1, keepdim=True).clamp_min(1e-300)
        msg = e[:, t] * beta
        msg = msg / msg.sum(-1, keepdim=True).clamp_min(1e-300)
        if with_step:
            out[:, t] = msg
        if t > 0:
            beta = (msg @ P_back).view(B, A, G).gather(1, act[:, t - 1].view(-1, 1, 1).expand(B, 1, G))[:, 0]
            beta = _flush(beta / beta.sum(-1, keepdim=True).clamp_min(1e-300))
    return out


@torch.no_grad()
def sample_paths(alpha: torch.Tensor, P: torch.Tensor, act: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Grid paths drawn from the joint smoothing posterior by backward sampling: filtering
    distributions ``alpha [B, T, G]`` (from :func:`forward`), moves ``P [A, G, G]`` -> cell indices ``[B, T]``."""
    B, T, G = alpha.shape
    idx = torch.empty(B, T, dtype=torch.long)
    idx[:, -1] = torch.multinomial(alpha[:, -1] + 1e-30, 1, generator=generator)[:, 0]
    for t in range(T - 2, -1, -1):
        w = alpha[:, t] * P[act[:, t], :, idx[:, t + 1]]  # p(s_t | o_{<=t}) p(s_{t+1} | s_t, a_t)
        idx[:, t] = torch.multinomial(w + 1e-30, 1, generator=generator)[:, 0]
    return idx


@torch.no_grad()
def sample_path_sets(alpha: torch.Tensor, P: torch.Tensor, act: torch.Tensor, n_paths: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """``n_paths`` paths per episode ``[B, n_paths, T]`` drawn at once by backward sampling, as
    :func:`sample_paths` draws one: every path of every episode is a row of one inverse-CDF draw per
    step (``n_paths`` calls of :func:`sample_paths` took 6x longer, mostly in ``torch.multinomial``)."""
    B, T, G = alpha.shape
    P_cols = P.transpose(1, 2).contiguous()  # [a, j, i] = P[a, i, j]: a column as a row
    idx = torch.empty(B, n_paths, T, dtype=torch.long)
    idx[:, :, -1] = _inverse_cdf(alpha[:, -1, None, :].expand(B, n_paths, G), generator)
    for t in range(T - 2, -1, -1):
        w = alpha[:, t, None, :] * P_cols[act[:, t, None], idx[:, :, t + 1]]  # [B, n_paths, G]
        idx[:, :, t] = _inverse_cdf(w, generator)
    return idx


def _inverse_cdf(w: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """One index per row of the unnormalised weights ``w [..., G]``, drawn in proportion to ``w + 1e-30``
    (as ``torch.multinomial`` draws from ``w + 1e-30`` in :func:`sample_paths`) -> ``[...]``."""
    c = (w + 1e-30).cumsum(-1)
    u = torch.rand(c.shape[:-1] + (1,), generator=generator, dtype=c.dtype) * c[..., -1:]
    return torch.searchsorted(c, u, right=True)[..., 0].clamp_max(w.shape[-1] - 1)


@torch.no_grad()
def posterior_cells(model, grid: torch.Tensor, obs: torch.Tensor, act: torch.Tensor, rew: torch.Tensor | None, n_paths: int,
                    generator: torch.Generator | None = None) -> torch.Tensor:
    """``n_paths`` grid paths ``[B, n_paths, T]`` (cell indices) per episode from ``model``'s exact
    posterior on ``grid``: :func:`model_on_grid`, :func:`forward`, then :func:`sample_path_sets` (``generator``
    None: torch's global one)."""
    log_p0, P, log_e = model_on_grid(model, grid, obs.double(), act, None if rew is None else rew.double())
    alpha = forward(log_p0, P, log_e, act)[1]
    return sample_path_sets(alpha, P, act, n_paths, generator)
