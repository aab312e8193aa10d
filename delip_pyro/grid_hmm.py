"""Exact inference for a 1-D latent discretised on a grid: the forward and forward-backward algorithms.

The probes use it to separate the model's likelihood landscape from amortised inference: on a grid,
``log p(o, r | a)`` and the smoothing posteriors are exact (and differentiable, for the forward pass).
"""

from __future__ import annotations

import torch


def resolvable_scale(grid: torch.Tensor, scale):
    """A Gaussian's ``scale`` widened by half a grid cell: a narrower one cannot be represented on ``grid``."""
    return (scale**2 + (float(grid[1] - grid[0]) / 2) ** 2) ** 0.5


def move_matrices(grid: torch.Tensor, moves, scale: float, clip: float | None = None) -> torch.Tensor:
    """Row-normalised Gaussian moves ``s' ~ N(clip(s + move_a), scale)`` on ``grid [G]``, one per
    action: ``[A, G, G]``. ``clip`` bounds the mean to ``[-clip, clip]`` (walls); None: linear moves."""
    mats = []
    for d in moves:
        loc = grid[:, None] + float(d)
        if clip is not None:
            loc = loc.clamp(-clip, clip)
        mats.append(torch.softmax(torch.distributions.Normal(loc, scale).log_prob(grid[None, :]), dim=1))
    return torch.stack(mats)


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
