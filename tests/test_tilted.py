"""The tilted Gaussian of the guide's steps with the model's emission: density, draws, mean and gradients."""

import math

import pytest
import torch

from delip_pyro.inference.tilted import TiltedNormal, log_ndtr_diff

KNOTS = torch.linspace(-3, 3, 61, dtype=torch.float64)
STEP = torch.where(KNOTS > 0.3, 0.0, -40.0).double()  # a door's edge: 40 nats between two knots


def _tilted(loc=0.2, scale=0.3, tilt=STEP, batch=(1,)):
    loc = torch.full(batch + (1,), loc, dtype=torch.float64)
    return TiltedNormal(loc, torch.full_like(loc, scale), KNOTS, tilt)


def _grid_density(d, lo=-5.0, hi=5.0, n=200_001):
    g = torch.linspace(lo, hi, n, dtype=torch.float64)
    return g, d.log_prob(g[:, None, None]).exp()[:, 0], float(g[1] - g[0])


def test_log_ndtr_diff_is_accurate_in_both_tails():
    a = torch.tensor([-1.0, 30.0, -40.0, 5.0], dtype=torch.float64)
    b = torch.tensor([1.0, 31.0, -39.0, math.inf], dtype=torch.float64)
    exact = []
    for lo, hi in zip(a.tolist(), b.tolist()):  # log of the integral of phi, by quadrature in logs
        z = torch.linspace(lo, min(hi, lo + 40), 400_001, dtype=torch.float64)
        exact.append(float(torch.logsumexp(-0.5 * z**2, 0) + math.log(float(z[1] - z[0])) - 0.5 * math.log(2 * math.pi)))
    assert torch.allclose(log_ndtr_diff(a, b), torch.tensor(exact, dtype=torch.float64), rtol=1e-4)
    assert torch.isfinite(log_ndtr_diff(torch.tensor([-1e5]), torch.tensor([-9e4]))).all()


def test_the_density_is_the_normalised_product():
    d = _tilted()
    g, p, h = _grid_density(d)
    assert float(p.sum() * h) == pytest.approx(1.0, abs=1e-5)
    ratio = p / torch.distributions.Normal(0.2, 0.3).log_prob(g).exp()
    inside = (g > 0.45) & (g < 1.5)  # past the step the tilt is flat: the density is the Normal's, rescaled
    assert torch.allclose(ratio[inside], ratio[inside].mean(), rtol=1e-6)
    assert float(p[g < 0.3].sum() * h) < 1e-10  # before the step: 40 nats below


def test_a_flat_tilt_is_the_normal():
    d = _tilted(tilt=torch.zeros(61, dtype=torch.float64))
    v = torch.linspace(-4, 4, 33, dtype=torch.float64)[:, None, None]
    assert torch.allclose(d.log_prob(v)[:, 0], torch.distributions.Normal(0.2, 0.3).log_prob(v[:, 0, 0]), atol=1e-9)


def test_draws_follow_the_cdf_and_the_mean_even_past_a_steep_step():
    torch.manual_seed(0)
    d = _tilted()
    s = d.sample((100_000,))[..., 0, 0]
    assert float(s.min()) > 0.3  # the step's 40 nats keep every draw beyond it
    g, p, h = _grid_density(d)
    assert float(s.mean()) == pytest.approx(float((g * p).sum() * h), abs=0.005)
    assert float(d.mean[0]) == pytest.approx(float((g * p).sum() * h), abs=1e-5)
    mean = float((g * p).sum() * h)
    assert float(d.variance[0]) == pytest.approx(float(((g - mean) ** 2 * p).sum() * h), rel=1e-4)
    for v in (0.45, 0.6, 1.0):
        assert float((s <= v).double().mean()) == pytest.approx(float(d.cdf_of(torch.tensor([v], dtype=torch.float64))[0]), abs=0.005)


def test_implicit_gradients_match_finite_differences():
    torch.manual_seed(1)
    loc = torch.tensor([0.2], dtype=torch.float64, requires_grad=True)
    tilt = STEP.clone().requires_grad_(True)
    d = TiltedNormal(loc, torch.tensor([0.3], dtype=torch.float64), KNOTS, tilt)
    g_loc, g_tilt = torch.autograd.grad(d.rsample((200_000,)).mean(), (loc, tilt))

    def mean(dl=0.0, j=None, dt=0.0):
        t = STEP.clone()
        if j is not None:
            t[j] += dt
        return float(TiltedNormal(torch.tensor([0.2 + dl], dtype=torch.float64), torch.tensor([0.3], dtype=torch.float64), KNOTS, t).mean)

    assert float(g_loc) == pytest.approx((mean(1e-5) - mean(-1e-5)) / 2e-5, rel=0.03)
    j = 36  # a knot past the step, where the mass is
    assert float(g_tilt[j]) == pytest.approx((mean(j=j, dt=1e-4) - mean(j=j, dt=-1e-4)) / 2e-4, rel=0.05, abs=1e-4)


def test_a_batch_scores_each_row_and_validates_its_shapes():
    d = _tilted(batch=(4,))
    assert d.batch_shape == (4,) and d.event_shape == (1,)
    assert d.log_prob(torch.full((7, 4, 1), 1.0, dtype=torch.float64)).shape == (7, 4)
    assert d.rsample((2,)).shape == (2, 4, 1)
    with pytest.raises(ValueError, match="TiltedNormal needs"):
        TiltedNormal(torch.zeros(3), torch.ones(3), KNOTS, STEP)
