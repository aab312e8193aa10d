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


def _two_modes(theta: torch.Tensor, regions: bool) -> TiltedNormal:
    """Two modes at -1.5 and +1.5 with a valley of 200 nats between them; ``theta`` lifts the right one."""
    x = KNOTS
    tilt = -200.0 * (x.abs() < 0.5).double() - 20.0 * (x.abs() - 1.5) ** 2 + theta * (x > 0).double()
    return TiltedNormal(torch.zeros(1, 1, dtype=torch.float64), torch.full((1, 1), 2.0, dtype=torch.float64), KNOTS, tilt, regions=regions)


def test_regions_split_at_the_valleys_and_keep_the_density():
    d = _two_modes(torch.tensor(0.0, dtype=torch.float64), regions=True)
    rid = d.region_ids()[0]
    assert int(rid.max()) == 1 and bool((rid[:-1] <= rid[1:]).all())  # two regions, in order
    s = d.rsample((4000,))
    below, log_mass = d._region_of(d._segment_of(s[..., 0].double()))
    right = s[..., 0] > 0
    assert torch.allclose(log_mass[right].exp(), torch.tensor(0.5, dtype=torch.float64), atol=1e-6)
    assert torch.allclose(below[right], torch.tensor(0.5, dtype=torch.float64), atol=1e-6) and float(below[~right].abs().max()) < 1e-12
    plain = _two_modes(torch.tensor(0.0, dtype=torch.float64), regions=False)
    assert torch.equal(d.log_prob(s), plain.log_prob(s))


def _mode_gradient(regions: bool = True, baseline=None, n: int = 20000, seed: int = 0) -> float:
    """-d ELBO / d theta on the two modes (f = -50 on the right one), by ``n`` draws; with ``regions``,
    the regions' score term taken against ``baseline`` (None: 0)."""
    import pyro
    from pyro.infer import Trace_ELBO

    theta = torch.tensor(0.0, dtype=torch.float64, requires_grad=True)

    def model():
        s = pyro.sample("s", pyro.distributions.Normal(torch.zeros(1, dtype=torch.float64), 100.0).to_event(1))
        pyro.factor("f", -50.0 * torch.sigmoid(s[..., 0] / 0.1))

    def guide():
        d = _two_modes(theta, regions)
        pyro.sample("s", (d if baseline is None else d.with_baseline(torch.tensor([baseline], dtype=torch.float64))).to_event(0))

    pyro.set_rng_seed(seed)
    loss = Trace_ELBO(num_particles=n, vectorize_particles=True, max_plate_nesting=1).differentiable_loss(model, guide)
    return float(torch.autograd.grad(loss, theta)[0])


@pytest.mark.parametrize("regions", [False, True])
def test_the_elbo_gradient_that_moves_mass_between_modes(regions):
    """E_q[f] with f = -50 on the right mode (smooth, flat in each mode): the true gradient in
    ``theta`` is -50 p (1 - p) = -12.5 at p = 1/2 (the loss's: +12.5). The implicit gradient through
    the whole CDF sees it only by draws in the valley (none here), so it misses it; the regions'
    score function sees it."""
    grad = _mode_gradient(regions)  # the entropy and the prior's parts are symmetric and vanish at theta = 0
    if regions:
        assert grad == pytest.approx(12.5, abs=1.5)
    else:
        assert abs(grad - 12.5) > 5


def test_a_baseline_keeps_the_score_terms_mean_and_cuts_its_spread():
    """The log weight is about -6 on the left mode and -56 on the right: against a baseline of -31 each
    draw's score term is -12.5 (the exact gradient's), where without one it is +3 or -28. Any baseline
    leaves the mean; the log density, and so the ELBO's value, is unchanged."""
    plain = [_mode_gradient(n=400, seed=k) for k in range(8)]
    based = [_mode_gradient(baseline=-31.0, n=400, seed=k) for k in range(8)]
    assert float(torch.tensor(based).std()) < 0.2 * float(torch.tensor(plain).std())
    assert _mode_gradient(baseline=-31.0) == pytest.approx(12.5, abs=0.3) and _mode_gradient(baseline=500.0) == pytest.approx(12.5, abs=6)
    d = _two_modes(torch.tensor(0.0, dtype=torch.float64), True)
    s = d.sample((5,))
    assert torch.equal(d.with_baseline(torch.tensor([3.0], dtype=torch.float64)).log_prob(s), d.log_prob(s))
    assert d.with_baseline(torch.tensor([3.0], dtype=torch.float64)).expand((4, 1)).baseline.shape == (4, 1)
    with pytest.raises(ValueError, match="needs regions=True"):
        _two_modes(torch.tensor(0.0, dtype=torch.float64), False).with_baseline(torch.tensor([0.0], dtype=torch.float64))


def test_the_density_on_sorted_points_is_log_prob_at_them():
    """log_prob_on (a sorted search of the knots) gives log_prob's values, batch by batch, and its gradient."""
    loc = torch.tensor([[0.3], [-1.0]], dtype=torch.float64, requires_grad=True)
    d = TiltedNormal(loc, torch.tensor([[0.7], [1.5]], dtype=torch.float64), KNOTS, torch.stack([STEP, 0.5 * STEP]))
    points = torch.linspace(-4.0, 4.0, 33, dtype=torch.float64)  # beyond the knots on both sides too
    on = d.log_prob_on(points)
    assert on.shape == (2, 33)
    assert torch.allclose(on, d.log_prob(points[:, None, None]).T, atol=1e-10)
    (g_on,) = torch.autograd.grad(on.sum(), loc, retain_graph=True)  # the segments are shared
    (g,) = torch.autograd.grad(d.log_prob(points[:, None, None]).sum(), loc)
    assert torch.allclose(g_on, g, atol=1e-8)


def test_the_grid_reverse_kl_is_the_gaussians_kl():
    """grid_reverse_kl on a fine grid: KL(N(m, 1) || N(0, 1)) = m^2 / 2, by log_prob_on (a tilted q) or by
    log_prob (any other 1-D q)."""
    import pyro.distributions as dist

    from delip_pyro.inference.objectives import grid_reverse_kl

    grid = torch.linspace(-12.0, 12.0, 2401, dtype=torch.float64)
    log_p = torch.log_softmax(-0.5 * grid**2, -1).expand(2, -1)
    m = torch.tensor([[0.0], [1.0]], dtype=torch.float64)
    normal = dist.Normal(m, torch.ones_like(m)).to_event(1)
    flat = TiltedNormal(m, torch.ones_like(m), torch.linspace(-12.0, 12.0, 5, dtype=torch.float64), torch.zeros(5, dtype=torch.float64))
    for q in (normal, flat):
        assert torch.allclose(grid_reverse_kl(q, grid, log_p), torch.tensor([0.0, 0.5], dtype=torch.float64), atol=1e-4)
