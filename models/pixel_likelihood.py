r"""Pixel likelihoods :math:`p_\theta(x \mid z)` of the VAE decoder, chosen by name.

A :class:`PixelLikelihood` (registered by name with :func:`~ppl_ood.registry.register_likelihood`)
turns the decoder's raw output into the distribution of every pixel; its default,
``discretized_logistic`` (:class:`DiscretizedLogistic`), is a probability mass function over the 256
levels of an 8-bit image (PixelCNN++, Salimans et al. 2017), so :math:`-\log p_\theta(x \mid z)` and
the VAE's NLL are in nats per stored image. :class:`PixelScale` says where the scale comes from
(learned per colour channel, predicted per pixel by the decoder, or fixed per colour channel).

For a pixel value :math:`x = k / 255` and a logistic with location :math:`\mu` and scale
:math:`s` (:math:`\sigma` the logistic sigmoid, :math:`\delta = 1/510` half a bin):

.. math:: P(x) = \begin{cases}
    \sigma\big((x - \mu + \delta)/s\big) & k = 0, \\
    1 - \sigma\big((x - \mu - \delta)/s\big) & k = 255, \\
    \sigma\big((x - \mu + \delta)/s\big) - \sigma\big((x - \mu - \delta)/s\big) & \text{else.}
    \end{cases}
"""

from __future__ import annotations

from enum import Enum

import pyro.distributions as dist
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.distributions import constraints

from ppl_ood.registry import LIKELIHOODS, register_likelihood

LEVELS = 256  # 8-bit images
_HALF_BIN = 0.5 / (LEVELS - 1)  # images are k / 255, k = 0..255
MIN_LOG_SCALE = -8.0
"""Floor of a per-pixel log-scale (``PixelScale.PIXEL``): at ``exp(-8)`` a centred bin holds
99 % of the logistic's mass, so the floor costs at most 0.006 nats per pixel."""


class PixelScale(str, Enum):
    """Where the scale of the logistic / Gaussian pixel likelihood comes from."""

    CHANNEL = "channel"
    """Default. One learned log-scale per colour channel, shared by every pixel and image
    (3 numbers): samples carry the same noise level everywhere."""

    PIXEL = "pixel"
    """The decoder predicts a log-scale for every pixel of every image (a second set of ``C``
    output channels, as PixelCNN++), added to the learned per-channel log-scale and floored at
    ``MIN_LOG_SCALE``: the model can be sure of flat regions and unsure of textures. Measured
    on the ``textures`` data after 5 epochs (validation split): 12 % lower NLL than
    ``channel``, but a sharper posterior p(z | x*) that MCMC mixed worse on (R-hat 1.36 against
    1.14 on 4 images) and no better predictions from decoded images."""

    FIXED = "fixed"
    """One log-scale per colour channel held at the VAE's ``init_log_scale`` (a constant buffer,
    never trained; it is saved with the checkpoint): the Gaussian with a fixed variance, whose
    reconstruction term is a weighted squared error. At the default ``init_log_scale`` of -3 the
    scale is exp(-3) = 0.050 of the [0, 1] range (about 13 of the 255 levels). A fixed
    log-scale must be at least ``MIN_LOG_SCALE``: below it a level's bin holds all the mass of
    the logistic and the Gaussian's density diverges."""


class DiscretizedLogistic(dist.TorchDistribution):
    """Per-pixel discretized logistic over ``LEVELS`` levels in ``[0, 1]`` (edge bins open).

    Args:
        loc: Location in ``[0, 1]``, any shape.
        log_scale: Log-scale, broadcastable to ``loc``.
    """

    arg_constraints = {"loc": constraints.real, "log_scale": constraints.real}
    support = constraints.unit_interval
    has_rsample = False

    def __init__(self, loc: Tensor, log_scale: Tensor, validate_args=None) -> None:
        self.loc, self.log_scale = torch.broadcast_tensors(loc, log_scale)
        super().__init__(self.loc.shape, validate_args=validate_args)

    def expand(self, batch_shape, _instance=None):  # noqa: D102
        batch_shape = torch.Size(batch_shape)
        return DiscretizedLogistic(self.loc.expand(batch_shape), self.log_scale.expand(batch_shape))

    def log_prob(self, value: Tensor) -> Tensor:  # noqa: D102
        # Snap to the grid so that float round-off in k/255 cannot move a value between bins.
        x = torch.round(value * (LEVELS - 1)) / (LEVELS - 1)
        inv_s = torch.exp(-self.log_scale)
        centred = x - self.loc
        plus = inv_s * (centred + _HALF_BIN)
        minus = inv_s * (centred - _HALF_BIN)
        log_cdf_plus = F.logsigmoid(plus)  # log P(X <= upper edge): the k = 0 bin
        log_sf_minus = -F.softplus(minus)  # log P(X > lower edge): the k = 255 bin
        # log(sigmoid(a) - sigmoid(b)) for a > b, exactly and stably at any scale:
        # sigmoid(a) - sigmoid(b) = sigmoid(a) sigmoid(-b) (1 - exp(b - a)), b - a = -2 h / s.
        log_mid = (
            F.logsigmoid(plus)
            + F.logsigmoid(-minus)
            + torch.log(-torch.expm1(-2.0 * _HALF_BIN * inv_s))
        )
        lo_edge = x < _HALF_BIN
        hi_edge = x > 1.0 - _HALF_BIN
        return torch.where(lo_edge, log_cdf_plus, torch.where(hi_edge, log_sf_minus, log_mid))

    def sample(self, sample_shape=()) -> Tensor:  # noqa: D102
        shape = self._extended_shape(sample_shape)
        with torch.no_grad():
            u = torch.rand(shape, dtype=self.loc.dtype, device=self.loc.device)
            u = u.clamp(1e-6, 1.0 - 1e-6)
            y = self.loc + torch.exp(self.log_scale) * (torch.log(u) - torch.log1p(-u))
            return torch.round(y.clamp(0.0, 1.0) * (LEVELS - 1)) / (LEVELS - 1)

    @property
    def mean(self) -> Tensor:
        r"""Mean of the logistic censored to ``[0, 1]`` (within half a bin of the exact mean).

        :math:`E[\min(\max(Y,0),1)] = s\,[\operatorname{softplus}(\mu/s) -
        \operatorname{softplus}((\mu-1)/s)]` for :math:`Y \sim \text{Logistic}(\mu, s)`.
        """
        s = torch.exp(self.log_scale)
        return s * (F.softplus(self.loc / s) - F.softplus((self.loc - 1.0) / s))


# ----------------------------------------------------------------------------- the registry
class PixelLikelihood:
    r"""A pixel likelihood :math:`p_\theta(x \mid z)`: decoder output -> per-pixel distribution.

    Subclasses implement :meth:`build`; they are registered with
    ``@register_likelihood("name")`` and chosen with ``VAE(likelihood="name")``, ``ppl-ood train
    vae --likelihood name`` or an experiment's ``[vae] likelihood = "name"``.

    Class attributes:
        name: The registered name.
        has_scale: Whether it takes a log-scale (then the VAE learns one per channel, predicts
            one per pixel with ``pixel_scale = "pixel"`` or holds one fixed per channel with
            ``pixel_scale = "fixed"``); ``False``: the decoder output alone.
    """

    name: str = ""
    has_scale: bool = True

    @staticmethod
    def build(raw: Tensor, log_scale: Tensor | None) -> dist.TorchDistribution:
        """The per-pixel distribution (batch shape that of ``raw``, no event dims).

        Args:
            raw: (..., 3, 36, 64) raw decoder output (logits).
            log_scale: (..., 3, 36, 64) log-scales, or ``None`` when ``has_scale`` is False.
        """
        raise NotImplementedError


LIKELIHOODS.bind(PixelLikelihood)


@register_likelihood("discretized_logistic")
class DiscretizedLogisticLikelihood(PixelLikelihood):
    """Default: the discretized logistic, a probability mass over the 256 levels.

    Each pixel is one of the 256 levels ``k/255``; the probability of a level is the mass of a
    logistic (location sigmoid(decoder), scale per :class:`PixelScale`) on the bin ``[k/255 - 1/510,
    k/255 + 1/510]``, the two edge bins open to -inf / +inf (PixelCNN++, Salimans et al. 2017).
    ``-log p(x)`` is in nats per *8-bit image* (a probability, not a density).
    """

    @staticmethod
    def build(raw, log_scale):  # noqa: D102
        return DiscretizedLogistic(torch.sigmoid(raw), log_scale)


@register_likelihood("gaussian")
class GaussianLikelihood(PixelLikelihood):
    """Independent Normal per pixel (a density on ``[0, 1]^D``).

    The image is a point in ``[0, 1]^D`` (location sigmoid(decoder), scale per :class:`PixelScale`).
    A *density*: ``-log p(x)`` is in nats relative to Lebesgue measure on ``[0, 1]^D`` (add ``D log
    255`` for an approximate per-8-bit-image figure). Samples are clamped to ``[0, 1]``.
    """

    @staticmethod
    def build(raw, log_scale):  # noqa: D102
        return dist.Normal(torch.sigmoid(raw), torch.exp(log_scale))


@register_likelihood("continuous_bernoulli")
class ContinuousBernoulliLikelihood(PixelLikelihood):
    """The continuous Bernoulli of Loaiza-Ganem & Cunningham (2019), no scale parameter.

    A proper density on ``[0, 1]`` per pixel; ``-log p(x)`` is a density in nats.
    """

    has_scale = False

    @staticmethod
    def build(raw, log_scale):  # noqa: D102
        return dist.ContinuousBernoulli(logits=raw)


def get_likelihood(name: str | type[PixelLikelihood], arg: str = "likelihood"):
    """The :class:`PixelLikelihood` class registered as ``name`` (a class passes through).

    Raises:
        UnknownNameError: For an unregistered name (the message lists the registered ones).
    """
    if isinstance(name, type) and issubclass(name, PixelLikelihood):
        return name
    return LIKELIHOODS.get(name, arg)
