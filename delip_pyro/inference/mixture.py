"""A mixture of diagonal Gaussians with implicit reparameterisation gradients, for any dimension.

Pyro's ``MixtureOfDiagNormals`` rejects a 1-D event, fails under ``JitTrace_ELBO`` and, measured
here, gives wrong gradients for the mixture logits. This one samples exactly (component, then
Gaussian) and attaches the implicit reparameterisation gradient of Figurnov et al. (2018):
coordinate ``d`` is pushed through the conditional CDF ``F_d(z_d | z_<d)`` of the mixture, whose
gradient is ``dz_d/dtheta = -(dF_d/dtheta) / q(z_d | z_<d)`` (``z_<d`` carrying their own
gradients). It is plain torch, so it also traces under JIT.
"""

from __future__ import annotations

import math

import torch
from pyro.distributions import TorchDistribution, constraints

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def implicit_mixture_rsample(z: torch.Tensor, locs: torch.Tensor, scales: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """Attach implicit reparameterisation gradients to a detached mixture sample.

    ``z [..., D]`` (a sample, no gradient), ``locs, scales [..., K, D]``, ``logits [..., K]``
    (broadcasting against ``z``'s leading dims). Returns a tensor equal to ``z`` whose gradient
    with respect to the parameters is the implicit (CDF-inverting) one, coordinate by coordinate.
    """
    z = z.detach()
    log_w = torch.log_softmax(logits, dim=-1)  # [..., K]
    out = []
    cum = log_w
    for d in range(z.shape[-1]):
        zd = z[..., d : d + 1]  # [..., 1] broadcast against components
        u = (zd - locs[..., d]) / scales[..., d]  # [..., K]
        cond_w = torch.softmax(cum, dim=-1)
        cdf = (cond_w * torch.special.ndtr(u)).sum(-1)
        log_pdf_k = -0.5 * u**2 - scales[..., d].log() - _LOG_SQRT_2PI
        pdf = (cond_w * log_pdf_k.exp()).sum(-1)
        zd_tilde = z[..., d] - (cdf - cdf.detach()) / pdf.detach().clamp_min(1e-30)
        out.append(zd_tilde)
        # the next conditional weights see this coordinate through its surrogate
        u_t = (zd_tilde.unsqueeze(-1) - locs[..., d]) / scales[..., d]
        cum = cum + (-0.5 * u_t**2 - scales[..., d].log())
    return torch.stack(out, dim=-1)


class MixtureOfDiagNormals(TorchDistribution):
    """``sum_k w_k N(z; locs_k, diag(scales_k^2))`` over ``z [..., D]``, any ``D >= 1``.

    Parameters: ``locs, scales [..., K, D]``, ``logits [..., K]`` (unnormalised log weights).
    ``batch_shape = [...]``, ``event_shape = [D]``. ``rsample`` has implicit gradients.
    """

    arg_constraints = {"locs": constraints.real, "scales": constraints.positive, "logits": constraints.real}
    support = constraints.real_vector
    has_rsample = True

    def __init__(self, locs: torch.Tensor, scales: torch.Tensor, logits: torch.Tensor, validate_args=None):
        if not torch.jit.is_tracing() and (locs.dim() < 2 or locs.shape != scales.shape or logits.shape != locs.shape[:-1]):
            raise ValueError(
                "MixtureOfDiagNormals needs locs and scales [..., K, D] and logits [..., K]; got "
                f"{list(locs.shape)}, {list(scales.shape)}, {list(logits.shape)}"
            )
        self.locs, self.scales, self.logits = locs, scales, logits
        super().__init__(logits.shape[:-1], locs.shape[-1:], validate_args=validate_args)

    @property
    def n_components(self) -> int:
        return self.logits.shape[-1]

    @property
    def mean(self) -> torch.Tensor:
        return (torch.softmax(self.logits, -1).unsqueeze(-1) * self.locs).sum(-2)

    @property
    def variance(self) -> torch.Tensor:
        w = torch.softmax(self.logits, -1).unsqueeze(-1)
        second = (w * (self.scales**2 + self.locs**2)).sum(-2)
        return second - self.mean**2

    def expand(self, batch_shape, _instance=None):
        batch_shape = torch.Size(batch_shape)
        k, d = self.locs.shape[-2:]
        return MixtureOfDiagNormals(
            self.locs.expand(batch_shape + (k, d)),
            self.scales.expand(batch_shape + (k, d)),
            self.logits.expand(batch_shape + (k,)),
        )

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        u = (value.unsqueeze(-2) - self.locs) / self.scales
        comp = (-0.5 * u**2 - self.scales.log() - _LOG_SQRT_2PI).sum(-1)  # [..., K]
        return torch.logsumexp(torch.log_softmax(self.logits, -1) + comp, dim=-1)

    def sample(self, sample_shape=torch.Size()) -> torch.Tensor:
        with torch.no_grad():
            shape = self._extended_shape(sample_shape)
            k = torch.distributions.Categorical(logits=self.logits).sample(sample_shape)  # [S..., B...]
            idx = k.unsqueeze(-1).unsqueeze(-1).expand(shape[:-1] + (1, shape[-1]))
            locs = self.locs.expand(shape[:-1] + self.locs.shape[-2:])
            scales = self.scales.expand(shape[:-1] + self.scales.shape[-2:])
            loc = locs.gather(-2, idx).squeeze(-2)
            scale = scales.gather(-2, idx).squeeze(-2)
            return loc + scale * torch.randn(shape, dtype=loc.dtype, device=loc.device)

    def rsample(self, sample_shape=torch.Size()) -> torch.Tensor:
        return implicit_mixture_rsample(self.sample(sample_shape), self.locs, self.scales, self.logits)
