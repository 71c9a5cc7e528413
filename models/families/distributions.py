r"""Weight distributions shared by the families: the Gaussian prior and the point mass.

* :class:`DiagNormalPrior`: :math:`p(w) = \mathcal N(0, \operatorname{diag}\sigma^2)` over the
  flat weight vector ``(P,)``, with its analytic KL from a mean-field Normal guide registered,
  .. math:: \mathrm{KL}(\mathcal N(\mu, s^2) \,\|\, \mathcal N(0, \sigma^2)) = \sum_j
      \log\frac{\sigma_j}{s_j} + \frac{s_j^2 + \mu_j^2}{2\sigma_j^2} - \frac12 .
* :class:`PointMass`: the Delta of the MAP guides, scored only at its own value.
"""

from __future__ import annotations

import math

import pyro.distributions as dist
import torch
from torch import Tensor
from torch.distributions import Independent, Normal, constraints
from torch.distributions.kl import register_kl


class DiagNormalPrior(dist.TorchDistribution):
    r"""Zero-mean diagonal Gaussian :math:`\mathcal N(0, \operatorname{diag}\sigma^2)` on ``(P,)``.

    The same density as ``Normal(0, std).to_event(1)`` with the normaliser and
    :math:`1 / (2\sigma^2)` precomputed, so ``log_prob`` is one multiply-add per weight (the
    prior is evaluated every SVI step); its KL from a mean-field Normal guide is registered
    (analytic, for ``TraceMeanField_ELBO``).

    Args:
        std: ``(P,)`` standard deviations.
    """

    arg_constraints = {"std": constraints.positive}
    support = constraints.real_vector
    has_rsample = True

    def __init__(self, std: Tensor, validate_args=None) -> None:
        self.std = std
        self.half_precision = 0.5 / std**2  # (P,)
        self.log_std_sum = float(torch.log(std).sum())
        self.log_norm = -self.log_std_sum - 0.5 * std.shape[-1] * math.log(2 * math.pi)
        super().__init__(torch.Size(), std.shape[-1:], validate_args=validate_args)

    def log_prob(self, value: Tensor) -> Tensor:  # noqa: D102
        return self.log_norm - (value * value * self.half_precision).sum(-1)

    def rsample(self, sample_shape=()) -> Tensor:  # noqa: D102
        shape = self._extended_shape(sample_shape)
        return torch.randn(shape, dtype=self.std.dtype, device=self.std.device) * self.std

    @property
    def mean(self) -> Tensor:  # noqa: D102
        return torch.zeros_like(self.std)

    @property
    def variance(self) -> Tensor:  # noqa: D102
        return self.std**2

    def expand(self, batch_shape, _instance=None):  # noqa: D102
        if tuple(batch_shape) == ():
            return self
        return dist.Normal(torch.zeros_like(self.std), self.std).to_event(1).expand(batch_shape)


@register_kl(Independent, DiagNormalPrior)
def _kl_normal_diag_prior(q: Independent, p: DiagNormalPrior) -> Tensor:
    """Analytic KL of ``Normal(loc, scale).to_event(1)`` from :class:`DiagNormalPrior`."""
    if not isinstance(q.base_dist, Normal) or q.reinterpreted_batch_ndims != 1:
        raise NotImplementedError
    loc, scale = q.base_dist.loc, q.base_dist.scale
    # sum_j [log s_p - log s_q + (s_q^2 + mu^2) / (2 s_p^2) - 1/2]
    per = (scale * scale + loc * loc) * p.half_precision - torch.log(scale)
    return per.sum(-1) + (p.log_std_sum - 0.5 * loc.shape[-1])


class PointMass(dist.Delta):
    """A ``Delta`` over a vector whose ``log_prob`` skips the elementwise equality test.

    It is only ever scored at its own sample (the guide's value), where the Delta's log-density
    is 0; returning that constant avoids a ``(P,)`` comparison per step. Use it only where the
    value scored is the one it produced (guides).
    """

    def log_prob(self, x: Tensor) -> Tensor:  # noqa: D102
        return x.new_zeros(x.shape[: x.dim() - self.event_dim])
