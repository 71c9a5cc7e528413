r"""The convolutional VAE of the paper [III-C, III-D] as a Pyro model with an amortized guide.

Generative model (``VAE.model``; paper eq. (2), ``eqn:distributions``), for a minibatch of ``B``
images out of ``N``:

.. math::  z_i \sim \mathcal N(0, I_{32}), \qquad x_i \sim p_\theta(x \mid z_i),

with site ``"z"`` and observed site ``"x"`` inside ``pyro.plate("data", N, subsample=...)``, so
that the ELBO of a minibatch is scaled by ``N / B``. The amortized guide (``VAE.guide``) is
:math:`q_\phi(z\mid x) = \mathcal N(\mu_\phi(x), \operatorname{diag}\sigma^2_\phi(x))`.
Training (:func:`ppl_ood.inference.svi.train_vae`) maximises the ELBO of paper eq. (5)
(``eqn:vae``),

.. math:: \mathcal L(\theta, \phi; x) = \mathbb E_{q_\phi(z \mid x)}[\log p_\theta(x \mid z)]
    - \mathrm{KL}(q_\phi(z \mid x) \,\|\, p(z)).

Encoder: three 5x5 stride-2 convs (32/64/128, ReLU; padding 2): 36x64 -> 18x32 -> 9x16 -> 5x8,
then a linear map of the 5120 features to the 32 means and 32 (softplus) scales. Decoder: the
mirror image, a linear map to 128x5x8 and three 5x5 stride-2 transposed convs back to 3x36x64
(6 channels with per-pixel scales); ``output_padding`` = (0, 1), (1, 1), (1, 1) restores the
odd sizes exactly.

Pixel likelihoods (a registered :class:`PixelLikelihood`); the default, ``discretized_logistic``, is
a probability mass function over the 256 levels of an 8-bit image, so ``-log p(x)`` is a real
negative log-likelihood of the stored image in nats (:meth:`VAE.nll`, importance-sampled). Its scale
is learned per colour channel, predicted per pixel or fixed per channel (:class:`PixelScale`).
"""

from __future__ import annotations

import math

import pyro
import pyro.distributions as dist
import pyro.poutine as poutine
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ppl_ood.config import choose
from ppl_ood.models.pixel_likelihood import (
    LEVELS,
    MIN_LOG_SCALE,
    DiscretizedLogistic,
    PixelLikelihood,
    PixelScale,
    get_likelihood,
)
from ppl_ood.models.pyro_params import bind_module, bind_param, data_plate
from ppl_ood.models.validate import (
    IMAGE_CHW,
    validate_images,
    validate_num_samples,
    validate_vae_config,
)

__all__ = [
    "LEVELS",
    "MIN_LOG_SCALE",
    "VAE",
    "DiscretizedLogistic",
    "VAEEnsemble",
    "PixelLikelihood",
    "PixelScale",
    "importance_log_weights",
    "importance_nll",
]


class _Encoder(nn.Module):
    def __init__(self, latent_dim: int, channels: tuple[int, int, int], flat: int) -> None:
        super().__init__()
        c1, c2, c3 = channels
        self.conv1 = nn.Conv2d(IMAGE_CHW[0], c1, 5, stride=2, padding=2)
        self.conv2 = nn.Conv2d(c1, c2, 5, stride=2, padding=2)
        self.conv3 = nn.Conv2d(c2, c3, 5, stride=2, padding=2)
        self.fc = nn.Linear(flat, 2 * latent_dim)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        h = F.relu(self.conv1(x))  # (B, 32, 18, 32)
        h = F.relu(self.conv2(h))  # (B, 64, 9, 16)
        h = F.relu(self.conv3(h))  # (B, 128, 5, 8)
        # fp32 from here on under bf16 autocast: the posterior's scale needs its precision
        loc, raw = self.fc(h.flatten(1)).float().chunk(2, dim=-1)  # (B, L) each
        return loc, F.softplus(raw) + 1e-4


class _Decoder(nn.Module):
    def __init__(self, latent_dim: int, channels: tuple[int, int, int], out_channels: int) -> None:
        super().__init__()
        c1, c2, c3 = channels
        self.c3 = c3
        self.fc = nn.Linear(latent_dim, c3 * 5 * 8)
        self.deconv1 = nn.ConvTranspose2d(c3, c2, 5, stride=2, padding=2, output_padding=(0, 1))
        self.deconv2 = nn.ConvTranspose2d(c2, c1, 5, stride=2, padding=2, output_padding=(1, 1))
        self.deconv3 = nn.ConvTranspose2d(
            c1, out_channels, 5, stride=2, padding=2, output_padding=(1, 1)
        )

    def forward(self, z: Tensor) -> Tensor:
        batch = z.shape[:-1]
        h = F.relu(self.fc(z.reshape(-1, z.shape[-1]))).view(-1, self.c3, 5, 8)
        h = F.relu(self.deconv1(h))  # (., 64, 9, 16)
        h = F.relu(self.deconv2(h))  # (., 32, 18, 32)
        h = self.deconv3(h)  # (., C, 36, 64)
        return h.view(*batch, *h.shape[1:])


class VAE(nn.Module):
    r"""Convolutional VAE with a Pyro model and amortized guide.

    Args:
        latent_dim: Number of latents (32 in the paper).
        likelihood: The registered name of the pixel likelihood (:class:`PixelLikelihood`).
        channels: Filters of the three encoder convs (the decoder mirrors them).
        init_log_scale: Initial per-channel log-scale of the logistic / Gaussian likelihood
            (with ``pixel_scale = "fixed"``, the log-scale itself, never trained).
        pyro_name: Prefix of this module's parameters in Pyro's param store.
        pixel_scale: :class:`PixelScale` (or its name): one learned scale per colour channel
            (default), a scale per pixel predicted by the decoder, or one fixed scale per colour
            channel (``fixed``: a constant buffer at ``init_log_scale``, not a parameter).
            Ignored by ``continuous_bernoulli``, which has no scale.
        kl_weight: Weight :math:`\beta` of the KL term in the training ELBO (a beta-VAE,
            Higgins et al. 2017): the site ``z`` is scaled by it in :meth:`model` and
            :meth:`guide`. 1 (default) is the plain ELBO; the NLL (:meth:`nll`) always uses the
            unweighted model.

    Raises:
        UnknownNameError: For an unknown ``likelihood`` or ``pixel_scale`` (lists the names).
        ValueError: For a ``latent_dim`` or channel count outside the bounds of
            :func:`~ppl_ood.models.validate.validate_vae_config` (checked before any module is
            built), a ``kl_weight`` or ``init_log_scale`` that is not finite, or a fixed scale
            (``pixel_scale = "fixed"``) whose ``init_log_scale`` is below ``MIN_LOG_SCALE``.
    """

    def __init__(
        self,
        latent_dim: int = 32,
        likelihood: str = "discretized_logistic",
        channels: tuple[int, int, int] = (32, 64, 128),
        init_log_scale: float = -3.0,
        pyro_name: str = "vae",
        pixel_scale: PixelScale | str = PixelScale.CHANNEL,
        kl_weight: float = 1.0,
    ) -> None:
        super().__init__()
        # every size bounded before any module is built (models/validate.py states the bounds)
        validate_vae_config(latent_dim, channels, kl_weight, init_log_scale)
        self.latent_dim = int(latent_dim)
        self.pixel_likelihood = get_likelihood(likelihood, "likelihood")
        self.likelihood_name = self.pixel_likelihood.name
        self.pixel_scale = choose(PixelScale, pixel_scale, "pixel_scale")
        self.kl_weight = float(kl_weight)
        self.channels = tuple(int(c) for c in channels)
        self.init_log_scale = float(init_log_scale)
        self.pyro_name = str(pyro_name)
        has_scale = self.pixel_likelihood.has_scale
        self._per_pixel = has_scale and self.pixel_scale is PixelScale.PIXEL
        c = IMAGE_CHW[0]
        self.encoder = _Encoder(self.latent_dim, self.channels, self.channels[2] * 5 * 8)
        self.decoder = _Decoder(self.latent_dim, self.channels, 2 * c if self._per_pixel else c)
        start = torch.full((IMAGE_CHW[0], 1, 1), self.init_log_scale)  # (3, 1, 1)
        if not has_scale:
            self.log_scale = None
        elif self.pixel_scale is PixelScale.FIXED:
            if self.init_log_scale < MIN_LOG_SCALE:
                raise ValueError(
                    f"init_log_scale: a fixed pixel scale must be at least MIN_LOG_SCALE "
                    f"({MIN_LOG_SCALE}), got {self.init_log_scale}; pass a larger init_log_scale "
                    "or pixel_scale='channel' to learn the scale"
                )
            self.register_buffer("log_scale", start)  # saved with the weights, never trained
        else:
            self.log_scale = nn.Parameter(start)

    # ----------------------------------------------------------------- config
    def config(self) -> dict:
        """JSON-able constructor arguments."""
        return {
            "latent_dim": self.latent_dim,
            "likelihood": self.likelihood_name,
            "channels": list(self.channels),
            "init_log_scale": self.init_log_scale,
            "pyro_name": self.pyro_name,
            "pixel_scale": self.pixel_scale.value,
            "kl_weight": self.kl_weight,
        }

    @classmethod
    def from_config(cls, config: dict) -> VAE:
        """Rebuild (untrained) from :meth:`config`.

        A config without ``pixel_scale`` (written before the option existed) means
        ``"channel"``.

        Raises:
            ValueError: On keys that are not constructor arguments (the message lists them).
        """
        import inspect

        cfg = dict(config)
        valid = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
        bad = sorted(set(cfg) - set(valid))
        if bad:
            raise ValueError(f"config: unknown VAE option(s) {bad}; valid options are {valid}")
        cfg["channels"] = tuple(cfg.get("channels", (32, 64, 128)))
        cfg.setdefault("pixel_scale", PixelScale.CHANNEL.value)
        return cls(**cfg)

    # ----------------------------------------------------------------- networks
    def encode(self, x: Tensor) -> tuple[Tensor, Tensor]:
        r"""Amortized posterior :math:`q_\phi(z|x)`.

        Args:
            x: ``(B, 3, 36, 64)`` in ``[0, 1]``.

        Returns:
            ``(loc, scale)``, each ``(B, latent_dim)``.
        """
        return self.encoder(x)

    def _params(self, z: Tensor) -> tuple[Tensor, Tensor | None]:
        """Raw decoder output ``(..., 3, 36, 64)`` and the log-scale (``None`` without one)."""
        # fp32 under bf16 autocast: a bf16 location (8 mantissa bits) is coarser than a pixel
        # level (1/255), which breaks the discretized likelihood once the scale is small
        raw = self.decoder(z).float()  # (..., 3 or 6, 36, 64)
        if self.log_scale is None:
            return raw, None
        if not self._per_pixel:
            return raw, self.log_scale.expand_as(raw)  # (3, 1, 1) -> (..., 3, 36, 64)
        raw, raw_scale = raw.chunk(2, dim=-3)  # (..., 3, 36, 64) each
        return raw, (self.log_scale + raw_scale).clamp_min(MIN_LOG_SCALE)

    def likelihood(self, z: Tensor) -> dist.TorchDistribution:
        r""":math:`p_\theta(x|z)`: batch shape ``z.shape[:-1]``, event shape ``(3, 36, 64)``.

        The location is :math:`\sigma(\text{decoder}(z))` in ``[0, 1]`` (logistic and
        Gaussian); pixels are independent given ``z``.

        Args:
            z: ``(..., latent_dim)``.
        """
        raw, log_scale = self._params(z)  # (..., 3, 36, 64) each
        return self.pixel_likelihood.build(raw, log_scale).to_event(3)

    def decode_mean(self, z: Tensor) -> Tensor:
        r"""Mean image of :math:`p_\theta(x|z)`, ``(..., 3, 36, 64)`` in ``[0, 1]``."""
        mean = self.likelihood(z).mean
        return mean.clamp(0.0, 1.0)

    def sample_x(self, z: Tensor) -> Tensor:
        r"""Draw :math:`x \sim p_\theta(x|z)`, ``(..., 3, 36, 64)`` in ``[0, 1]``."""
        with torch.no_grad():
            return self.likelihood(z).sample().clamp(0.0, 1.0)

    # ----------------------------------------------------------------- pyro
    def model(self, x: Tensor, num_data: int | None = None) -> Tensor:
        """Pyro model: ``z ~ N(0, I)`` (site ``"z"``), ``x ~ p(x|z)`` observed (site ``"x"``).

        Args:
            x: ``(B, 3, 36, 64)`` observed images in ``[0, 1]``.
            num_data: Size ``N`` of the full data set; the minibatch is scaled by ``N / B``.
        """
        bind_module(self.pyro_name, self.decoder, prefix="decoder.")
        if isinstance(self.log_scale, nn.Parameter):  # a fixed scale is a buffer: not trained
            bind_param(f"{self.pyro_name}$$$log_scale", self.log_scale)
        b = x.shape[0]
        with data_plate(b, num_data):
            zero = x.new_zeros(b, self.latent_dim)
            with poutine.scale(scale=self.kl_weight):
                z = pyro.sample("z", dist.Normal(zero, 1.0).to_event(1))
            return pyro.sample("x", self.likelihood(z), obs=x)

    def guide(self, x: Tensor, num_data: int | None = None) -> Tensor:
        r"""Amortized guide :math:`q_\phi(z|x)` (site ``"z"``)."""
        bind_module(self.pyro_name, self.encoder, prefix="encoder.")
        b = x.shape[0]
        with data_plate(b, num_data):
            loc, scale = self.encode(x)
            with poutine.scale(scale=self.kl_weight):
                return pyro.sample("z", dist.Normal(loc, scale).to_event(1))

    # ----------------------------------------------------------------- NLL
    def log_weights(self, x: Tensor, num_samples: int) -> Tensor:
        r"""Importance log-weights :math:`\log p(x, z_k) - \log q(z_k|x)`, ``(K, B)``."""
        return importance_log_weights(self.encode, self.likelihood, x, num_samples)

    def nll(self, x: Tensor, num_samples: int = 100, chunk: int = 4096) -> Tensor:
        r"""Importance-sampled negative log-likelihood, ``(B,)`` in nats per image.

        See :func:`importance_nll` (the IWAE bound with ``K = num_samples``; an upper bound on
        :math:`-\log p(x)` that tightens as ``K`` grows, ``K = 1`` being the negative ELBO). For
        the default likelihood the unit is nats per 8-bit image.

        Args:
            x: ``(B, 3, 36, 64)`` in ``[0, 1]``.
            num_samples: ``K`` importance samples per image.
            chunk: Maximum number of decoded images held at once (``K_chunk * B_chunk``).
        """
        validate_images(x, "x")
        validate_num_samples(num_samples)
        return importance_nll(self.encode, self.likelihood, x, num_samples, chunk)


def importance_log_weights(encode, likelihood, x: Tensor, num_samples: int) -> Tensor:
    r"""Log-weights :math:`\log p(z_k) + \log p(x|z_k) - \log q(z_k|x)`, ``(K, B)``.

    Args:
        encode: ``x (B, ...) -> (loc, scale)`` each ``(B, L)`` of the Gaussian proposal.
        likelihood: ``z (K, B, L) ->`` distribution with batch shape ``(K, B)``.
        x: ``(B, ...)``.
        num_samples: ``K``.
    """
    loc, scale = encode(x)  # (B, L)
    q = dist.Normal(loc, scale).to_event(1)
    z = q.sample((num_samples,))  # (K, B, L)
    prior = dist.Normal(torch.zeros_like(loc), 1.0).to_event(1)
    return likelihood(z).log_prob(x) + prior.log_prob(z) - q.log_prob(z)  # (K, B)


def importance_nll(encode, likelihood, x: Tensor, num_samples: int, chunk: int = 4096) -> Tensor:
    r"""Importance-sampled :math:`-\log p(x)` with the encoder as proposal, ``(B,)`` nats.

    .. math:: -\log \hat p(x) = \log K - \operatorname{logsumexp}_{k=1}^K
        \big(\log p(z_k) + \log p(x|z_k) - \log q(z_k|x)\big),\qquad z_k \sim q(z|x)

    (Burda et al. 2016). Evaluated in chunks of at most ``chunk`` decoded samples.

    Args:
        encode: See :func:`importance_log_weights`.
        likelihood: See :func:`importance_log_weights`.
        x: ``(B, ...)``.
        num_samples: ``K``.
        chunk: Maximum ``K_chunk * B_chunk``.
    """
    out = []
    with torch.no_grad():
        b_chunk = max(1, min(x.shape[0], chunk // max(1, min(num_samples, chunk))))
        k_chunk = max(1, min(num_samples, chunk // b_chunk))
        for xb in x.split(b_chunk):
            parts = []
            for k0 in range(0, num_samples, k_chunk):
                k = min(k_chunk, num_samples - k0)
                parts.append(importance_log_weights(encode, likelihood, xb, k))  # (k, b)
            lw = torch.cat(parts, dim=0)  # (K, b)
            out.append(math.log(num_samples) - torch.logsumexp(lw, dim=0))
    return torch.cat(out) if out else x.new_zeros(0)


class VAEEnsemble(nn.Module):
    r"""K trained VAEs as one generative model whose member is a latent of each particle.

    The generative graph gains a site ``member`` :math:`m \sim \mathrm{Uniform}\{0..K-1\}`
    per Monte Carlo particle (:func:`~ppl_ood.models.joint.joint_model`); given it,
    :math:`z \sim \mathcal N(0, I)` and :math:`x^*, x \sim p_{\theta_m}(\cdot \mid z)`. Where
    the members were trained from different seeds, a familiar image decodes alike in every
    member and an unfamiliar one need not: the spread of the analogues across members is the
    generative model's own epistemic uncertainty (a deep ensemble of VAEs; not in the paper).

    The members must share the latent size and the pixel likelihood (their scales may differ);
    each keeps its own encoder :math:`q_{\phi_m}(z \mid x^*)` and decoder. The particles are
    assigned to members in turn (:meth:`assign`: particle s to member s mod K), stratified draws
    of the uniform prior over members, so that each member holds S/K of the S particles.

    Args:
        members: The trained VAEs (at least one).

    Raises:
        ValueError: For no members, or members of other latent sizes or pixel likelihoods.
    """

    def __init__(self, members: list[VAE]) -> None:
        super().__init__()
        if not members:
            raise ValueError("members: an ensemble of VAEs needs at least one VAE")
        first = members[0]
        for k, m in enumerate(members):
            if m.latent_dim != first.latent_dim or m.likelihood_name != first.likelihood_name:
                raise ValueError(
                    f"members: member {k} has {m.latent_dim} latents and the "
                    f"{m.likelihood_name!r} likelihood, member 0 {first.latent_dim} and "
                    f"{first.likelihood_name!r}; an ensemble's VAEs share both (train them "
                    "with one [vae] table and other seeds)"
                )
        self.members = nn.ModuleList(members)
        self.latent_dim = first.latent_dim
        self.pixel_likelihood = first.pixel_likelihood
        self.likelihood_name = first.likelihood_name

    @property
    def num_members(self) -> int:
        """K."""
        return len(self.members)

    def assign(self, num_samples: int, device: torch.device | None = None) -> Tensor:
        """(S,) member of each particle: particle s to member s mod K (stratified)."""
        return torch.arange(num_samples, device=device) % self.num_members

    def encode(self, x: Tensor, member: Tensor) -> tuple[Tensor, Tensor]:
        r"""Each particle's member's :math:`q_{\phi_m}(z \mid x^*)`: ``(loc, scale)``, (S, B, D).

        Args:
            x: ``(B, 3, 36, 64)`` in ``[0, 1]``.
            member: (S,) the member of each particle (:meth:`assign`).
        """
        locs, scales = zip(*(m.encode(x) for m in self.members))  # K x (B, D)
        idx = member.to(x.device).long()
        return torch.stack(locs)[idx], torch.stack(scales)[idx]  # (S, B, D) each

    def likelihood(self, z: Tensor, member: Tensor) -> dist.TorchDistribution:
        r""":math:`p_{\theta_m}(x \mid z)` per particle: batch ``(S, ...)``, event (3, 36, 64).

        Each member's decoder runs once, on the latents of its own particles.

        Args:
            z: ``(S, ..., latent_dim)``.
            member: (S,) the member of each particle.
        """
        idx = member.to(z.device).long().reshape(-1)
        if idx.numel() and not (0 <= int(idx.min()) and int(idx.max()) < self.num_members):
            raise ValueError(
                f"member: indices {int(idx.min())}..{int(idx.max())} outside the ensemble's "
                f"0..{self.num_members - 1}; give each particle one of its K members"
            )
        if idx.shape[0] != z.shape[0]:
            raise ValueError(
                f"member: {idx.shape[0]} members for {z.shape[0]} particles of z; give one per "
                "particle (VAEEnsemble.assign)"
            )
        raw = scale = None
        for k, m in enumerate(self.members):
            rows = torch.nonzero(idx == k).squeeze(-1)
            if rows.numel() == 0:
                continue
            r, s = m._params(z[rows])
            if raw is None:
                raw = r.new_empty((z.shape[0], *r.shape[1:]))
                scale = None if s is None else r.new_empty(raw.shape)
            raw[rows] = r
            if scale is not None:
                scale[rows] = s
        return self.pixel_likelihood.build(raw, scale).to_event(3)

    def decode_mean(self, z: Tensor, member: Tensor) -> Tensor:
        r"""Mean image of each particle's :math:`p_{\theta_m}(x \mid z)`, in ``[0, 1]``."""
        return self.likelihood(z, member).mean.clamp(0.0, 1.0)
