"""A 1-D Gaussian tilted by a piecewise-linear log-weight: ``q(s) ~ N(s; mu, sigma^2) exp(l(s))``.

``l`` is given by its values at sorted knots and is linear between them and flat beyond them, so
``q`` is a mixture of truncated Gaussians, one per segment, with closed-form weights: on a segment
where ``l(s) = l_j + c (s - x_j)``, ``N(s; mu, sigma) exp(l(s))`` is ``N(s; mu + c sigma^2, sigma)``
times ``exp(l_j + c (mu - x_j) + c^2 sigma^2 / 2)``. A step-like ``l`` (a door's signal switching
within a cell) then cuts the Gaussian where it should, which a product of Gaussians cannot
(docs/findings.md#the-models-emission-in-the-guide). Draws are exact (segment, then inverse CDF)
and carry implicit reparameterisation gradients through the CDF, as :mod:`.mixture` does.
Computed in float64: the segments far from ``mu`` have log-weights of thousands.

With ``regions``, a draw's gradient is split at the valleys between the modes: the mass of the
region it lands in learns by the score function (Pyro's ``score_parts``), the place within the
region by the implicit gradient of the region's own CDF. The implicit gradient through the whole
CDF moves mass between two modes only by the draws in the valley between them, which a sharp tilt
never makes, so a mode the rest of the episode rules out keeps its mass
(docs/findings.md#the-first-steps-lottery). A ``baseline`` per batch element, which must not depend
on the draw, is subtracted from the log weight that the score term is multiplied by: the gradient's
mean is unchanged and its variance falls (docs/findings.md#a-baseline-for-the-first-steps-score-term).
"""

from __future__ import annotations

import copy
import math

import torch
from pyro.distributions import TorchDistribution, constraints
from pyro.distributions.score_parts import ScoreParts

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)
_FAR = 1e4  # where the flat tails end, in the latent's units
REGION_FLOOR = 1e-9  # a segment with less mass than this belongs to the region on its left


def log_ndtr_diff(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``log(Phi(b) - Phi(a))`` for ``a < b``, accurate in both tails."""
    upper = (a + b) > 0  # both far right: mirror, Phi(b) - Phi(a) = Phi(-a) - Phi(-b)
    hi = torch.where(upper, -a, b)
    lo = torch.where(upper, -b, a)
    log_hi = torch.special.log_ndtr(hi)
    d = torch.special.log_ndtr(lo) - log_hi  # < 0
    return log_hi + torch.log(-torch.expm1(d.clamp_max(-1e-300)))


def _log_ndtri(log_p: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, steps: int = 8) -> torch.Tensor:
    """``z`` in ``[lo, hi]`` with ``log Phi(z) = log_p``: ``ndtri`` where ``exp(log_p)`` is representable, then
    Newton's steps on ``log Phi``, which is concave, so that they climb to the root from the left (from
    ``lo`` where ``p`` underflows: the far tails that a steep tilt samples)."""
    z = torch.special.ndtri(log_p.exp())
    far = ~torch.isfinite(z) | (log_p < -600)  # where exp(log_p) underflows or nearly so
    if bool(far.any()):
        zf, lf, lo_f, hi_f = lo[far], log_p[far], lo[far], hi[far]
        for _ in range(steps):
            log_cdf = torch.special.log_ndtr(zf)
            step = (log_cdf - lf) * torch.exp(log_cdf + 0.5 * zf**2 + _LOG_SQRT_2PI)  # f / f', f' = phi / Phi
            zf = torch.minimum(torch.maximum(zf - step, lo_f), hi_f)
        z = z.masked_scatter(far, zf)
    return torch.minimum(torch.maximum(z, lo), hi)


def _at(a: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
    """Per-segment ``a [..., W + 1]`` at segment indices ``j [S..., ...]`` -> ``[S..., ...]``."""
    return a.expand(j.shape + a.shape[-1:]).gather(-1, j.unsqueeze(-1)).squeeze(-1)


class TiltedNormal(TorchDistribution):
    """``q(s) ~ N(s; loc, scale^2) exp(l(s))`` over ``s [..., 1]``.

    ``loc, scale [..., 1]``; ``knots [..., W]`` sorted (broadcasting against the batch); ``log_tilt
    [..., W]``: ``l`` at the knots. ``batch_shape = [...]``, ``event_shape = [1]``.
    """

    arg_constraints = {"loc": constraints.real, "scale": constraints.positive}
    support = constraints.real_vector
    has_rsample = True

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor, knots: torch.Tensor, log_tilt: torch.Tensor, regions: bool = False,
                 baseline: torch.Tensor | None = None, validate_args=None):
        if loc.shape[-1:] != (1,) or scale.shape != loc.shape or knots.shape[-1] < 2 or log_tilt.shape[-1] != knots.shape[-1]:
            raise ValueError(
                "TiltedNormal needs loc and scale [..., 1] and knots and log_tilt [..., W >= 2]; got "
                f"{list(loc.shape)}, {list(scale.shape)}, {list(knots.shape)}, {list(log_tilt.shape)}"
            )
        self.loc, self.scale, self.regions = loc, scale, regions
        batch = torch.broadcast_shapes(loc.shape[:-1], knots.shape[:-1], log_tilt.shape[:-1])
        W = knots.shape[-1]
        self.knots = knots.expand(batch + (W,))
        self.log_tilt = log_tilt.expand(batch + (W,))
        if baseline is not None and not regions:
            raise ValueError("TiltedNormal's baseline is for the regions' score term: it needs regions=True")
        self.baseline = None if baseline is None else baseline.detach().expand(batch)
        super().__init__(batch, torch.Size([1]), validate_args=validate_args)
        self._segments()

    def _segments(self) -> None:
        """Per segment (the ``W - 1`` between the knots, and the two flat tails; ``[..., W + 1]``):
        bounds, slope, the tilted Gaussian's mean and the log of its mass."""
        x, l = self.knots.double(), self.log_tilt.double()
        mu, sig = self.loc.double(), self.scale.double()  # [..., 1]
        # the tails end far out, not at infinity: infinite bounds give NaN gradients through Phi
        far = torch.full_like(x[..., :1], _FAR)
        self._lo = torch.cat([x[..., :1] - far, x], -1)
        self._hi = torch.cat([x, x[..., -1:] + far], -1)
        slope = (l[..., 1:] - l[..., :-1]) / (x[..., 1:] - x[..., :-1]).clamp_min(1e-12)
        zero = torch.zeros_like(x[..., :1])
        self._slope = torch.cat([zero, slope, zero], -1)
        self._anchor = torch.cat([x[..., :1], x], -1)  # the point whose l is _level
        self._level = torch.cat([l[..., :1], l], -1)
        self._mean = mu + self._slope * sig**2
        self._alpha = (self._lo - self._mean) / sig
        self._beta = (self._hi - self._mean) / sig
        self._log_mass = (self._level + self._slope * (mu - self._anchor) + 0.5 * (self._slope * sig) ** 2
                          + log_ndtr_diff(self._alpha, self._beta))
        self._log_z = torch.logsumexp(self._log_mass, -1)

    def _segment_of(self, v: torch.Tensor) -> torch.Tensor:
        """The segment index ``[...]`` of values ``v [...]`` (0: left of the first knot)."""
        return (v.unsqueeze(-1) >= self.knots.double()).sum(-1)

    def _tilt_at(self, v: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
        """``l(v)`` ``[...]`` of values ``v [...]`` in segments ``j [...]``."""
        return _at(self._level, j) + _at(self._slope, j) * (v - _at(self._anchor, j))

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        v = value.double()[..., 0]
        return self._log_prob_in(v, self._segment_of(v)).to(self.loc.dtype)

    def log_prob_on(self, points: torch.Tensor) -> torch.Tensor:
        """``log q`` at each of ``points [G]`` (sorted) for every batch element, ``[..., G]``: a sorted
        search of the knots, where :meth:`log_prob` compares every value with every knot."""
        x = self.knots.double().contiguous()
        v = points.double().expand(x.shape[:-1] + points.shape).contiguous()
        j = torch.searchsorted(x, v, right=True)  # the segment: how many knots are <= v
        mu, sig = self.loc.double(), self.scale.double()  # [..., 1]
        log_n = -0.5 * ((v - mu) / sig) ** 2 - torch.log(sig) - _LOG_SQRT_2PI
        tilt = self._level.gather(-1, j) + self._slope.gather(-1, j) * (v - self._anchor.gather(-1, j))
        return (log_n + tilt - self._log_z.unsqueeze(-1)).to(self.loc.dtype)

    def _log_prob_in(self, v: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
        """``log q(v)`` ``[...]`` (float64) of values ``v [...]`` in segments ``j [...]``."""
        mu, sig = self.loc.double()[..., 0], self.scale.double()[..., 0]
        log_n = -0.5 * ((v - mu) / sig) ** 2 - torch.log(sig) - _LOG_SQRT_2PI
        return log_n + self._tilt_at(v, j) - self._log_z

    def cdf_of(self, v: torch.Tensor) -> torch.Tensor:
        """``F(v)`` ``[...]`` of values ``v [...]``, differentiable in the parameters."""
        v = v.double()
        return self._cdf_in(v, self._segment_of(v))

    def _cdf_in(self, v: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
        """``F(v)`` ``[...]`` (float64) of values ``v [...]`` in segments ``j [...]``."""
        w = torch.softmax(self._log_mass, -1)
        below = torch.cumsum(w, -1) - w  # mass of the segments left of each one
        z = (v - _at(self._mean, j)) / self.scale.double()[..., 0]
        alpha, beta = _at(self._alpha, j), _at(self._beta, j)
        part = torch.exp(log_ndtr_diff(alpha, torch.maximum(z, alpha + 1e-12)) - log_ndtr_diff(alpha, beta))
        return _at(below, j) + _at(w, j) * part.clamp(0, 1)

    def sample(self, sample_shape=torch.Size()) -> torch.Tensor:
        with torch.no_grad():
            shape = self._extended_shape(sample_shape)[:-1]
            logits = self._log_mass.expand(shape + self._log_mass.shape[-1:])
            j = torch.distributions.Categorical(logits=logits).sample()
            alpha, beta, mean = _at(self._alpha, j), _at(self._beta, j), _at(self._mean, j)
            upper = (alpha + beta) > 0  # sample the mirrored segment where it lies in the right tail
            lo, hi = torch.where(upper, -beta, alpha), torch.where(upper, -alpha, beta)
            log_lo = torch.special.log_ndtr(lo)
            log_u = torch.log(torch.rand(shape, dtype=torch.float64, device=mean.device).clamp_min(1e-300))
            # Phi(lo) + u (Phi(hi) - Phi(lo)), in logs
            log_p = torch.logaddexp(log_lo, log_u + log_ndtr_diff(lo, hi))
            z = _log_ndtri(log_p, lo, hi)
            z = torch.where(upper, -z, z)
            s = mean + self.scale.double().expand(shape + (1,))[..., 0] * z
            s = torch.minimum(torch.maximum(s, _at(self._lo, j)), _at(self._hi, j))
            return s.to(self.loc.dtype).unsqueeze(-1)

    def rsample(self, sample_shape=torch.Size()) -> torch.Tensor:
        s = self.sample(sample_shape)[..., 0].double()
        j = self._segment_of(s)
        cdf = self._cdf_in(s, j)
        pdf = self._log_prob_in(s, j).exp().detach().clamp_min(1e-30)
        if self.regions:  # the CDF within the draw's region: F_R = (F - F(region's left end)) / mass_R
            below, log_mass = self._region_of(j)
            mass = log_mass.exp()
            cdf, pdf = (cdf - below) / mass, pdf / mass.detach()
        return (s - (cdf - cdf.detach()) / pdf).to(self.loc.dtype).unsqueeze(-1)

    def region_ids(self) -> torch.Tensor:
        """Each segment's region ``[..., W + 1]`` (no gradient): a region starts at each run of
        segments holding at least ``REGION_FLOOR`` of the mass and takes the emptier ones after it."""
        with torch.no_grad():
            occupied = torch.softmax(self._log_mass, -1) >= REGION_FLOOR
            starts = occupied & ~torch.cat([torch.zeros_like(occupied[..., :1]), occupied[..., :-1]], -1)
            return (torch.cumsum(starts.long(), -1) - 1).clamp_min(0)

    def _region_of(self, j: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For draws in segments ``j [...]``: the mass left of their region and the log of its mass (float64)."""
        rid = self.region_ids().expand(j.shape + self._log_mass.shape[-1:])
        r = rid.gather(-1, j.unsqueeze(-1))  # [..., 1]
        log_w = self._log_mass - self._log_z.unsqueeze(-1)
        return (log_w.exp() * (rid < r)).sum(-1), torch.logsumexp(log_w.masked_fill(rid != r, -math.inf), -1)

    def score_parts(self, value: torch.Tensor) -> ScoreParts:
        """With ``regions``: the score function of the region's mass beside the pathwise parts."""
        if not self.regions:
            return super().score_parts(value)
        log_prob = self.log_prob(value)
        v = value.double()[..., 0]
        score = self._region_of(self._segment_of(v))[1].to(log_prob.dtype)
        # Trace_ELBO's surrogate is log_r * score - entropy_term: with b * score in the entropy term
        # it reads (log_r - b) * score - log q (both scaled alike by the site's scale)
        entropy = log_prob if self.baseline is None else log_prob + self.baseline.to(log_prob.dtype) * score
        return ScoreParts(log_prob=log_prob, score_function=score, entropy_term=entropy)

    def with_baseline(self, baseline: torch.Tensor) -> "TiltedNormal":
        """This distribution with the regions' score term taken against ``baseline [batch]`` (no gradient);
        its segments are shared, not recomputed."""
        if not self.regions:
            raise ValueError("TiltedNormal's baseline is for the regions' score term: it needs regions=True")
        out = copy.copy(self)
        out.baseline = baseline.detach().expand(self.batch_shape)
        return out

    def _moments(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``E[s]`` and ``E[s^2]`` ``[..., 1]`` (float64), from each segment's truncated Gaussian."""
        w = torch.softmax(self._log_mass, -1)
        sig = self.scale.double()
        log_d = log_ndtr_diff(self._alpha, self._beta)
        pa = torch.exp(-0.5 * self._alpha**2 - _LOG_SQRT_2PI - log_d)  # phi(alpha) / (Phi(beta) - Phi(alpha))
        pb = torch.exp(-0.5 * self._beta**2 - _LOG_SQRT_2PI - log_d)
        z1 = pa - pb  # E[z] on the segment
        z2 = 1 + self._alpha * pa - self._beta * pb  # E[z^2]
        m1 = (w * (self._mean + sig * z1)).sum(-1, keepdim=True)
        m2 = (w * (self._mean**2 + 2 * self._mean * sig * z1 + sig**2 * z2)).sum(-1, keepdim=True)
        return m1, m2

    @property
    def mean(self) -> torch.Tensor:
        return self._moments()[0].to(self.loc.dtype)

    @property
    def variance(self) -> torch.Tensor:
        m1, m2 = self._moments()
        return (m2 - m1**2).clamp_min(0).to(self.loc.dtype)

    def expand(self, batch_shape, _instance=None):
        batch_shape = torch.Size(batch_shape)
        if batch_shape == self.batch_shape:
            return self
        W = self.knots.shape[-1]
        return TiltedNormal(self.loc.expand(batch_shape + (1,)), self.scale.expand(batch_shape + (1,)),
                            self.knots.expand(batch_shape + (W,)), self.log_tilt.expand(batch_shape + (W,)), self.regions,
                            None if self.baseline is None else self.baseline.expand(batch_shape))
