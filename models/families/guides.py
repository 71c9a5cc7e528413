r"""Hand-written guides over one flat vector site, shared by the families (and their tests).

* :class:`PointMassGuide`: :math:`q(w) = \delta(w - \hat w)` (MAP).
* :class:`MeanFieldNormalGuide`: :math:`q(w) = \mathcal N(\mu, \operatorname{diag}\sigma^2)`,
  :math:`\sigma = \operatorname{softplus}(\rho)`, as ``Normal(loc, scale).to_event(1)`` so that
  ``TraceMeanField_ELBO`` can use the analytic KL.

Each holds its ``nn.Parameter`` s and binds them to Pyro's param store on every call.
"""

from __future__ import annotations

import math

import pyro
import pyro.distributions as dist
import torch
import torch.nn.functional as F
from pyro import poutine
from torch import Tensor, nn

from ppl_ood.models.families.base import WEIGHT_SITE
from ppl_ood.models.families.distributions import PointMass
from ppl_ood.models.pyro_params import bind_param


def inv_softplus(x: float) -> float:
    r""":math:`\operatorname{softplus}^{-1}(x) = x + \log(1 - e^{-x})`."""
    return x + math.log(-math.expm1(-x))


class PointMassGuide(nn.Module):
    """Point mass at ``loc`` ``(P,)`` on site ``site``.

    Args:
        init_loc: Initial value ``(P,)``.
        pyro_name: Param-store prefix.
        site: Name of the sample site.
    """

    def __init__(self, init_loc: Tensor, pyro_name: str, site: str = WEIGHT_SITE) -> None:
        super().__init__()
        self.loc = nn.Parameter(init_loc.detach().clone())
        self.pyro_name, self.site = pyro_name, site

    def forward(self, *args, **kwargs) -> Tensor:
        """Sample the site (its value is ``loc``)."""
        loc = bind_param(f"{self.pyro_name}.loc", self.loc)
        return pyro.sample(self.site, PointMass(loc, event_dim=1))


class MeanFieldNormalGuide(nn.Module):
    """Mean-field Gaussian over ``(P,)`` on site ``site``.

    Args:
        init_loc: Initial means ``(P,)``.
        init_scale: Initial standard deviation of every coordinate.
        pyro_name: Param-store prefix.
        site: Name of the sample site.
        kl_weight: Scale of the site in the ELBO (its KL term), 1 for the ELBO.
    """

    def __init__(
        self,
        init_loc: Tensor,
        init_scale: float,
        pyro_name: str,
        site: str = WEIGHT_SITE,
        kl_weight: float = 1.0,
    ) -> None:
        super().__init__()
        if not init_scale > 0:
            raise ValueError(f"init_scale: must be positive, got {init_scale!r}")
        self.loc = nn.Parameter(init_loc.detach().clone())
        self.rho = nn.Parameter(torch.full_like(self.loc.detach(), inv_softplus(init_scale)))
        self.pyro_name, self.site, self.kl_weight = pyro_name, site, float(kl_weight)

    def scale(self) -> Tensor:
        """Standard deviations ``(P,)`` (detached)."""
        return F.softplus(self.rho.detach())

    def forward(self, *args, **kwargs) -> Tensor:
        """Sample the site from ``Normal(loc, softplus(rho)).to_event(1)``."""
        loc = bind_param(f"{self.pyro_name}.loc", self.loc)
        rho = bind_param(f"{self.pyro_name}.rho", self.rho)
        q = dist.Normal(loc, F.softplus(rho)).to_event(1)
        if self.kl_weight == 1.0:
            return pyro.sample(self.site, q)
        with poutine.scale(scale=self.kl_weight):
            return pyro.sample(self.site, q)

    def sample(self, num_samples: int) -> Tensor:
        """``(S, P)`` draws (no Pyro site)."""
        loc = self.loc.detach()
        noise = torch.randn(num_samples, loc.shape[-1], dtype=loc.dtype, device=loc.device)
        return loc + self.scale() * noise
