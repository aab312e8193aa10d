"""Exact grid inference: forward and forward-backward against brute-force enumeration."""

import itertools

import torch

from delip_pyro.inference.init.grid_hmm import forward, move_matrices, smooth


def _random_hmm(B=3, T=4, G=4, A=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    log_p0 = torch.log_softmax(torch.randn(G, generator=g, dtype=torch.float64), 0)
    P = torch.softmax(torch.randn(A, G, G, generator=g, dtype=torch.float64), -1)
    log_e = torch.randn(B, T, G, generator=g, dtype=torch.float64) * 2
    act = torch.randint(0, A, (B, T), generator=g)
    return log_p0, P, log_e, act


def _brute_force(log_p0, P, log_e, act):
    """log p per trajectory and marginals p(s_t = i | everything), by summing over every path."""
    B, T, G = log_e.shape
    logp = torch.full((B,), -float("inf"), dtype=torch.float64)
    marg = torch.zeros(B, T, G, dtype=torch.float64)
    for path in itertools.product(range(G), repeat=T):
        lp = log_p0[path[0]] + log_e[:, 0, path[0]]
        for t in range(1, T):
            lp = lp + torch.log(P[act[:, t - 1], path[t - 1], path[t]]) + log_e[:, t, path[t]]
        logp = torch.logaddexp(logp, lp)
        for t in range(T):
            marg[:, t, path[t]] += torch.exp(lp)
    return logp, marg / marg.sum(-1, keepdim=True)


def test_forward_and_smoothing_match_enumeration():
    log_p0, P, log_e, act = _random_hmm()
    logp, marg = _brute_force(log_p0, P, log_e, act)
    total, alpha = forward(log_p0, P, log_e, act)
    assert torch.allclose(total, logp, atol=1e-9)
    # the filtering distribution at the last step is the smoothing one
    assert torch.allclose(alpha[:, -1], marg[:, -1], atol=1e-9)
    total2, gamma = smooth(log_p0, P, log_e, act)
    assert torch.allclose(total2, logp, atol=1e-9)
    assert torch.allclose(gamma, marg, atol=1e-9)


def test_forward_is_differentiable():
    log_p0, P, log_e, act = _random_hmm()
    log_e.requires_grad_(True)
    forward(log_p0, P, log_e, act)[0].sum().backward()
    # d log p / d log_e[b, t, i] is the smoothing marginal of cell i
    _, gamma = smooth(log_p0, P, log_e.detach(), act)
    assert torch.allclose(log_e.grad, gamma, atol=1e-9)


def test_move_matrices_shift_and_clip():
    grid = torch.linspace(-5.0, 5.0, 11, dtype=torch.float64)
    P = move_matrices(grid, (-1.0, 1.0, 0.0), scale=0.2)
    assert torch.allclose(P.sum(-1), torch.ones(3, 11, dtype=torch.float64))
    assert P[1, 5].argmax() == 6 and P[0, 5].argmax() == 4 and P[2, 5].argmax() == 5
    clipped = move_matrices(grid, (-1.0, 1.0, 0.0), scale=0.2, clip=3.0)
    assert clipped[1, 8].argmax() == 8  # a right move from 3 stays at the wall
    assert clipped[1, 2].argmax() == 3  # and is unchanged inside
