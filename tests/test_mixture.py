"""The mixture's implicit reparameterisation gradients against exact expectations, any dimension."""

import pytest
import torch

from delip_pyro.inference.mixture import MixtureOfDiagNormals


def _params(D, K=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    locs = torch.randn(K, D, generator=g, dtype=torch.float64).requires_grad_()
    log_s = (0.3 * torch.randn(K, D, generator=g, dtype=torch.float64) - 0.3).requires_grad_()
    logits = torch.randn(K, generator=g, dtype=torch.float64).requires_grad_()
    return locs, log_s, logits


@pytest.mark.parametrize("D", [1, 2, 4])
def test_gradients_match_exact_expectation(D):
    # E[sum_d sin(2 z_d)] has a closed form under a Gaussian mixture: sum_k w_k sum_d sin(2 mu) exp(-2 sigma^2)
    locs, log_s, logits = _params(D, seed=D)
    w = torch.softmax(logits, -1)
    exact = (w[:, None] * torch.sin(2 * locs) * torch.exp(-2 * log_s.exp() ** 2)).sum()
    g_exact = torch.autograd.grad(exact, [locs, log_s, logits])
    torch.manual_seed(D)
    z = MixtureOfDiagNormals(locs, log_s.exp(), logits).rsample((200_000,))
    g_mc = torch.autograd.grad(torch.sin(2 * z).sum(-1).mean(), [locs, log_s, logits])
    for name, a, b in zip(("locs", "log_scales", "logits"), g_exact, g_mc):
        # logits are shift-invariant: compare the centred gradients
        if name == "logits":
            a, b = a - a.mean(), b - b.mean()
        err = (a - b).abs().max().item()
        assert err < 0.015, f"D={D}: {name} gradient off by {err:.4f} (exact {a.tolist()}, MC {b.tolist()})"


def test_log_prob_matches_torch_mixture():
    locs, log_s, logits = _params(3, seed=7)
    ours = MixtureOfDiagNormals(locs, log_s.exp(), logits)
    ref = torch.distributions.MixtureSameFamily(
        torch.distributions.Categorical(logits=logits),
        torch.distributions.Independent(torch.distributions.Normal(locs, log_s.exp()), 1),
    )
    z = torch.randn(50, 3, dtype=torch.float64)
    assert torch.allclose(ours.log_prob(z), ref.log_prob(z), atol=1e-10)


def test_sample_moments_and_batch_shapes():
    locs = torch.tensor([[[-2.0], [3.0]]]).expand(5, 2, 1)  # batch 5, K=2, D=1
    scales = torch.full((5, 2, 1), 0.5)
    logits = torch.log(torch.tensor([0.25, 0.75])).expand(5, 2)
    d = MixtureOfDiagNormals(locs, scales, logits)
    assert d.batch_shape == (5,) and d.event_shape == (1,)
    torch.manual_seed(0)
    z = d.rsample((40_000,))
    assert z.shape == (40_000, 5, 1)
    assert abs(z.mean().item() - d.mean[0, 0].item()) < 0.03
    assert abs(z.var().item() - d.variance[0, 0].item()) < 0.1
    assert d.log_prob(z).shape == (40_000, 5)


def test_rsample_traces_under_jit():
    locs, log_s, logits = _params(1, seed=3)

    def f(locs, log_s, logits, eps_seed):
        return MixtureOfDiagNormals(locs, log_s.exp(), logits).rsample((8,)).sum()

    torch.manual_seed(0)
    traced = torch.jit.trace(f, (locs, log_s, logits, torch.tensor(0)), check_trace=False)
    out = traced(locs, log_s, logits, torch.tensor(0))
    (g,) = torch.autograd.grad(out, [locs])
    assert torch.isfinite(g).all() and g.abs().sum() > 0
