r"""``bbb``: Bayes-by-backprop (Blundell et al. 2015) with a hand-written mean-field guide.

Guide: :math:`q(w) = \mathcal N(w;\, \mu, \operatorname{diag}\sigma^2)` over the flat weight
vector, :math:`\sigma = \operatorname{softplus}(\rho)`, written by hand (``Normal(loc, scale)
.to_event(1)`` on site ``"w"``, two ``pyro.param`` s) so that ``TraceMeanField_ELBO`` uses the
analytic KL (an ``AutoNormal`` guide samples an auxiliary site and forfeits it; measured loss
std 95 against 0.008). Means start from the predictor's Kaiming initialisation (or from a
deterministic fit, :meth:`BBBFamily.init_from`), scales at ``init_scale`` (1e-3).

Priors (:class:`BBBPrior`): a zero-mean Gaussian (default; the paper's better variant) or the
scale mixture :math:`\pi\,\mathcal N(0, \sigma_1^2) + (1-\pi)\,\mathcal N(0, \sigma_2^2)` (no
closed-form KL: the ELBO then uses the Monte Carlo estimate of that term).

The weight site is outside the data plate, so the KL counts once per data set; ``kl_weight``
(default 1, the true ELBO) scales it, for tempered posteriors.
"""

from __future__ import annotations

import math
from enum import Enum

import pyro
import pyro.distributions as dist
import torch
from pyro import poutine
from torch import Tensor, nn
from torch.distributions import constraints

from ppl_ood.config import choose
from ppl_ood.models.families.base import WEIGHT_SITE, PredictorFamily
from ppl_ood.models.families.guides import MeanFieldNormalGuide


class BBBPrior(str, Enum):
    """Weight prior of Bayes-by-backprop."""

    GAUSSIAN = "gaussian"
    """``Normal(0, prior_std)`` per weight (``prior_scale``, default 1; ``None``: fan-in
    scaled): analytic KL."""

    SCALE_MIXTURE = "scale_mixture"
    """Blundell et al.'s ``pi N(0, sigma1^2) + (1 - pi) N(0, sigma2^2)`` (Monte Carlo KL)."""


class ScaleMixtureNormal(dist.TorchDistribution):
    """Elementwise two-component zero-mean Gaussian scale mixture.

    Args:
        pi: Weight of the wide component.
        sigma1: Scale of the wide component (tensor, broadcastable).
        sigma2: Scale of the narrow component.
    """

    arg_constraints = {"sigma1": constraints.positive, "sigma2": constraints.positive}
    support = constraints.real
    has_rsample = False

    def __init__(self, pi: float, sigma1: Tensor, sigma2: Tensor, validate_args=None) -> None:
        self.pi = float(pi)
        self.sigma1, self.sigma2 = torch.broadcast_tensors(sigma1, sigma2)
        super().__init__(self.sigma1.shape, validate_args=validate_args)

    def log_prob(self, value: Tensor) -> Tensor:  # noqa: D102
        a = dist.Normal(0.0, self.sigma1).log_prob(value) + math.log(self.pi)
        b = dist.Normal(0.0, self.sigma2).log_prob(value) + math.log1p(-self.pi)
        return torch.logaddexp(a, b)

    def sample(self, sample_shape=()) -> Tensor:  # noqa: D102
        shape = self._extended_shape(sample_shape)
        like = self.sigma1
        wide = torch.rand(shape, dtype=like.dtype, device=like.device) < self.pi
        return torch.randn(shape, dtype=like.dtype, device=like.device) * torch.where(
            wide, self.sigma1, self.sigma2
        )

    def expand(self, batch_shape, _instance=None):  # noqa: D102
        s = torch.Size(batch_shape)
        return ScaleMixtureNormal(self.pi, self.sigma1.expand(s), self.sigma2.expand(s))


class BBBFamily(PredictorFamily):
    """Mean-field Gaussian variational posterior over the weights (Bayes-by-backprop).

    Args:
        prior: :class:`BBBPrior` or its name.
        init_scale: Initial posterior standard deviation of every weight.
        kl_weight: Multiplier of the KL term (1: the ELBO).
        mixture_pi: Scale-mixture weight of the wide component.
        mixture_sigma1: Wide scale (``None``: the Gaussian prior's per-tensor scale).
        mixture_sigma2: Narrow scale (``exp(-6)`` as Blundell et al.).
        net_config: Keyword arguments of the predictor.
        prior_scale: Gaussian prior standard deviation (default 1;
            ``None``: fan-in scaled ``sqrt(2 / fan_in)``).
        seed: Seed of the initial means (Kaiming draw).
        pyro_name: Param-store prefix.
    """

    family_name = "bbb"

    def __init__(
        self,
        prior: BBBPrior | str = BBBPrior.GAUSSIAN,
        init_scale: float = 1e-3,
        kl_weight: float = 1.0,
        mixture_pi: float = 0.5,
        mixture_sigma1: float | None = None,
        mixture_sigma2: float = math.exp(-6),
        net_config=None,
        prior_scale=1.0,
        seed=0,
        pyro_name=None,
    ) -> None:
        if not float(init_scale) > 0:
            raise ValueError(f"init_scale: must be positive, got {init_scale!r}")
        if not float(kl_weight) > 0:
            raise ValueError(f"kl_weight: must be positive, got {kl_weight!r}")
        if not 0.0 < float(mixture_pi) < 1.0:
            raise ValueError(f"mixture_pi: must lie in (0, 1), got {mixture_pi!r}")
        super().__init__(net_config, prior_scale, seed, pyro_name)
        self.prior = choose(BBBPrior, prior, "prior")
        self.init_scale, self.kl_weight = float(init_scale), float(kl_weight)
        self.mixture_pi = float(mixture_pi)
        self.mixture_sigma1 = None if mixture_sigma1 is None else float(mixture_sigma1)
        self.mixture_sigma2 = float(mixture_sigma2)
        self.q = MeanFieldNormalGuide(
            self._init_w, self.init_scale, self.pyro_name, kl_weight=self.kl_weight
        )

    @property
    def loc(self) -> nn.Parameter:
        """Posterior means ``(P,)``."""
        return self.q.loc

    @property
    def rho(self) -> nn.Parameter:
        """Unconstrained posterior scales ``(P,)`` (``scale = softplus(rho)``)."""
        return self.q.rho

    def options(self) -> dict:  # noqa: D102
        return {
            **super().options(),
            "prior": self.prior.value,
            "init_scale": self.init_scale,
            "kl_weight": self.kl_weight,
            "mixture_pi": self.mixture_pi,
            "mixture_sigma1": self.mixture_sigma1,
            "mixture_sigma2": self.mixture_sigma2,
        }

    def init_from(self, fam: PredictorFamily) -> BBBFamily:
        """Start the posterior means at another family's point estimate (``fam.loc``)."""
        with torch.no_grad():
            self.loc.copy_(fam.loc.detach())
        return self

    def scale(self) -> Tensor:
        """Posterior standard deviations ``(P,)``."""
        return self.q.scale()

    def weight_prior(self) -> dist.TorchDistribution:  # noqa: D102
        if self.prior is BBBPrior.GAUSSIAN:
            return super().weight_prior()
        s1 = (
            self.prior_std
            if self.mixture_sigma1 is None
            else torch.full_like(self.prior_std, self.mixture_sigma1)
        )
        return ScaleMixtureNormal(
            self.mixture_pi, s1, torch.full_like(self.prior_std, self.mixture_sigma2)
        ).to_event(1)

    def sample_weights(self) -> Tensor:  # noqa: D102
        if self.kl_weight == 1.0:
            return pyro.sample(WEIGHT_SITE, self.weight_prior())
        with poutine.scale(scale=self.kl_weight):
            return pyro.sample(WEIGHT_SITE, self.weight_prior())

    def guide(self, images, actions, collided=None, num_data=None) -> Tensor:
        """Mean-field Gaussian ``Normal(loc, softplus(rho)).to_event(1)`` on site ``"w"``."""
        return self.q()

    def elbo(self, num_particles: int = 1) -> pyro.infer.ELBO:
        """The lean ``TraceMeanField_ELBO`` (:class:`~ppl_ood.models.elbo.MeanField_ELBO`).

        Analytic Gaussian KL; the scale-mixture prior falls back to the Monte Carlo term.
        """
        from ppl_ood.models.elbo import MeanField_ELBO

        return MeanField_ELBO(num_particles=num_particles)

    def sample_weight_draws(self, num_samples: int) -> Tensor:
        """``(S, P)`` draws ``loc + scale * eps``."""
        return self.q.sample(num_samples)
