r"""The joint generative graph of the paper at test time (Fig. 1b, eq. ``our_integral``) [III].

One Pyro model over S Monte Carlo particles ("samples" plate) and B test images ("images" plate):

.. math::
    z_{s,i} \sim \mathcal N(0, I), \quad
    x^*_i \sim p_\theta(x^* \mid z_{s,i}) \text{ (observed)}, \quad
    x_{s,i} \sim p_\theta(x \mid z_{s,i}), \quad
    w_s \sim p(w), \quad
    y_{s,i,t} \sim \operatorname{Bernoulli}(f_{w_s}(x_{s,i}, A_i)_t).

Sites (:data:`SITES`):

=============  ===========================  ============================================
site           shape                        meaning
=============  ===========================  ============================================
``member``     (S, 1)                       which VAE of an ensemble (only then), uniform
``z``          (S, B, D)                    latent of the VAE, prior N(0, I)
``x_star``     (B, 3, 36, 64), observed     the test image x* (may be OOD)
``x``          (S, B, 3, 36, 64)            a draw from the decoder: the in-distribution
                                            analogue of x* that the predictor reads
``w``          (S, 1, P)                    the predictor's flat weight vector (the family's
                                            site ``"w"``), one per particle
``probs``      (S, B, 16), deterministic    :math:`\sigma(f_w(x, A))`: P(collided by step t)
``y``          (S, B, 16)                   collision labels (observed if ``collided``)
=============  ===========================  ============================================

The particle plate makes each particle an independent copy of the graph, so conditioning on x*
gives S independent draws of :math:`z \sim p(z \mid x^*)`; pairing particle s's x with its w is
simple Monte Carlo for the triple integral of eq. ``our_integral``. Replicating the observed x*
S times multiplies its likelihood by S in a joint density: that matters only if one computes the
model's total log density, never for Predictive, which only samples.

With ``vae=None`` ("without VAE", the prior Bayesian methods of the paper) there is no ``z``,
``x_star`` or ``x``: the predictor reads x* directly.

How it is queried (:mod:`ppl_ood.inference.predictive`): the posterior over ``z`` comes from the
amortized guide :func:`amortized_guide` (the VAE's :math:`q_\phi(z \mid x^*)`) or from MCMC
samples passed as ``posterior_samples``; the posterior over ``w`` is the family's own
(``fam.sample_weight_draws``), entered as a point mass per particle in the guide or as
posterior samples. The family's network is a pure function of ``w``, so the S pairs
:math:`(w_s, x_s)` run through one ``torch.func.vmap`` (``Predictive(parallel=True)`` and
``vectorize_particles`` fail on conv nets: the weights gain a sample dimension).
"""

from __future__ import annotations

from enum import Enum
from typing import Any

import pyro
import pyro.distributions as dist
import torch
from torch import Tensor

from ppl_ood.models.families.base import OBS_SITE, WEIGHT_SITE

SAMPLES_PLATE, IMAGES_PLATE = "samples", "images"
MEMBER_SITE = "member"
SITES = (MEMBER_SITE, "z", "x_star", "x", WEIGHT_SITE, "probs", OBS_SITE)
"""Site names of :func:`joint_model` (``z``, ``x_star`` and ``x`` only when a VAE is given;
``member`` only for an ensemble of VAEs, :class:`~ppl_ood.models.vae.VAEEnsemble`)."""


class DecodeMode(str, Enum):
    """How the predictor's input x is produced from a latent z."""

    SAMPLE = "sample"
    """Default, as the paper: :math:`x \\sim p_\\theta(x \\mid z)` (pixel noise included)."""

    MEAN = "mean"
    """The decoder's mean image (``vae.decode_mean``); a deterministic site ``x``."""


def paired_logits(fam: Any, w: Tensor, x: Tensor, actions: Tensor) -> Tensor:
    """Logits of particle s's weights on particle s's images.

    Args:
        fam: A predictor family (``fam.logits(w (P,), images, actions) -> (B, 16)``).
        w: (S, P) weight draws.
        x: (S, B, 3, H, W) images, or (B, 3, H, W) shared by all particles.
        actions: (B, 16).

    Returns:
        (S, B, 16) logits.
    """
    if x.dim() == 4:  # the same images for every particle (no VAE)
        return fam.batched_logits(w, x, actions)  # (S, B, 16)
    groups = _weight_groups(fam, w)
    if groups is not None:  # few distinct weight vectors (point estimate, ensemble): batch images
        b = x.shape[1]
        parts = []
        for idx in groups:
            xs = x[idx].reshape(-1, *x.shape[2:])  # (n_k * B, 3, H, W)
            logits = fam.logits(w[idx[0]], xs, actions.repeat(len(idx), 1))
            parts.append(logits.reshape(len(idx), b, -1))  # (n_k, B, 16)
        stacked = torch.cat(parts)  # (S, B, 16) in group order
        out = torch.empty_like(stacked)
        out[torch.cat(groups)] = stacked
        return out  # (S, B, 16)
    return torch.func.vmap(fam.logits, in_dims=(0, 0, None), randomness="different")(
        w, x, actions
    )  # (S, B, 16)


def _weight_groups(fam: Any, w: Tensor) -> list[Tensor] | None:
    """Indices of equal rows of ``w`` (S, P) for point estimates and ensembles, else ``None``.

    A deterministic family repeats one vector; an ensemble cycles K members. Running each
    distinct vector once on all its particles' images is one large conv batch instead of S
    matrix-vector products (the predictor is memory-bound under ``vmap`` with B = 1).
    """
    if not getattr(fam, "stochastic", True) and bool((w == w[:1]).all()):
        return [torch.arange(w.shape[0], device=w.device)]  # one point estimate repeated
    if not getattr(fam, "is_ensemble", False):
        return None
    gen = torch.Generator().manual_seed(0)
    probe = torch.randn(w.shape[-1], dtype=w.dtype, generator=gen).to(w.device)
    keys = w @ probe  # (S,) equal rows have equal keys; distinct rows almost surely differ
    _, inverse = torch.unique(keys, return_inverse=True)
    groups = [torch.nonzero(inverse == k).squeeze(-1) for k in range(int(inverse.max()) + 1)]
    cols = torch.randint(0, w.shape[-1], (256,), generator=gen).to(w.device)  # a spot check
    wc = w[:, cols]  # (S, 256)
    if any(not torch.equal(wc[g], wc[g[:1]].expand(len(g), -1)) for g in groups):
        return None  # a hash collision: fall back to vmap
    return groups


def joint_model(
    vae: Any | None,
    fam: Any,
    images: Tensor,
    actions: Tensor,
    num_samples: int = 1,
    collided: Tensor | None = None,
    decode: DecodeMode | str = DecodeMode.SAMPLE,
) -> Tensor:
    """The joint graph of eq. ``our_integral`` as one Pyro model (sites in :data:`SITES`).

    Args:
        vae: The VAE (``likelihood(z)``, ``latent_dim``), or ``None`` for "without VAE".
        fam: A predictor family (its weight prior ``weight_prior()`` and network ``logits``).
        images: (B, 3, 36, 64) test images x* in [0, 1].
        actions: (B, 16) steering sequences in [-1, 1].
        num_samples: S, the number of Monte Carlo particles (the "samples" plate).
        collided: (B, 16) labels to condition ``y`` on, or ``None`` to sample them.
        decode: :class:`DecodeMode`.

    Returns:
        (S, B, 16) collision probabilities (also the deterministic site ``probs``).
    """
    decode = DecodeMode(decode)
    b = images.shape[0]
    with pyro.plate(SAMPLES_PLATE, num_samples, dim=-2):
        w = pyro.sample(WEIGHT_SITE, fam.weight_prior())  # (S, 1, P)
        k = getattr(vae, "num_members", None)
        if k is not None:  # an ensemble of VAEs: each particle's member is a latent
            uniform = images.new_zeros(k)
            member = pyro.sample(MEMBER_SITE, dist.Categorical(logits=uniform))  # (S, 1)
        with pyro.plate(IMAGES_PLATE, b, dim=-1):
            if vae is None:
                x = images  # (B, 3, 36, 64): the predictor reads x* itself
            else:
                zero = images.new_zeros(b, vae.latent_dim)
                z = pyro.sample("z", dist.Normal(zero, 1.0).to_event(1))  # (S, B, D)
                if k is None:
                    px = vae.likelihood(z)  # batch (S, B), event (3, 36, 64)
                else:  # member m's decoder: p_{theta_m}(x | z)
                    px = vae.likelihood(z, member.reshape(-1))
                pyro.sample("x_star", px, obs=images)
                if decode is DecodeMode.SAMPLE:
                    x = pyro.sample("x", px).clamp(0.0, 1.0)  # (S, B, 3, 36, 64)
                else:
                    x = pyro.deterministic("x", px.mean.clamp(0.0, 1.0), event_dim=3)
            w_flat = w.reshape(w.shape[0], -1)  # (S, P)
            logits = paired_logits(fam, w_flat, x, actions)  # (S, B, 16)
            probs = pyro.deterministic("probs", torch.sigmoid(logits), event_dim=1)
            pyro.sample(OBS_SITE, dist.Bernoulli(logits=logits).to_event(1), obs=collided)
    return probs


def amortized_guide(
    vae: Any | None,
    fam: Any,
    images: Tensor,
    actions: Tensor,
    num_samples: int = 1,
    collided: Tensor | None = None,
    decode: DecodeMode | str = DecodeMode.SAMPLE,
    weight_draws: Tensor | None = None,
) -> None:
    r"""Guide for :func:`joint_model`: :math:`z \sim q_\phi(z \mid x^*)`, w from the family.

    Args:
        vae: As :func:`joint_model` (``None``: no ``z`` site).
        fam: As :func:`joint_model`.
        images: (B, 3, 36, 64) test images x*.
        actions: (B, 16), unused by the guide (same signature as the model).
        num_samples: S particles.
        collided: Unused (same signature as the model).
        decode: Unused (same signature as the model).
        weight_draws: (S, P) draws of the family's posterior (default
            ``fam.sample_weight_draws(S)``), entered as one point mass per particle.
    """
    if weight_draws is None:
        weight_draws = fam.sample_weight_draws(num_samples)  # (S, P)
    with pyro.plate(SAMPLES_PLATE, num_samples, dim=-2):
        pyro.sample(WEIGHT_SITE, dist.Delta(weight_draws.unsqueeze(1), event_dim=1))
        if vae is not None:
            _latent_site(vae, images, num_samples)


def encoder_guide(vae: Any, images: Tensor, num_samples: int = 1) -> None:
    r"""The latent part of :func:`amortized_guide`: :math:`z \sim q_\phi(z \mid x^*)`, (S, B, D).

    Traced on its own by :func:`~ppl_ood.inference.predictive.draw_analogues`, which draws the
    z of a batch once for every family (its site ``z`` and the plates are the guide's).
    """
    with pyro.plate(SAMPLES_PLATE, num_samples, dim=-2):
        _latent_site(vae, images, num_samples)


def _latent_site(vae: Any, images: Tensor, num_samples: int) -> None:
    r"""The site ``z`` of the guides, inside the samples plate.

    For an ensemble of VAEs also the site ``member``: particle s's member is fixed in turn
    (``vae.assign``, stratified draws of the model's uniform prior over members), and its z
    comes from that member's encoder :math:`q_{\phi_m}(z \mid x^*)`.
    """
    member = None
    if getattr(vae, "num_members", None) is not None:
        assigned = vae.assign(num_samples, images.device).unsqueeze(-1)  # (S, 1)
        member = pyro.sample(MEMBER_SITE, dist.Delta(assigned))
    with pyro.plate(IMAGES_PLATE, images.shape[0], dim=-1):
        if member is None:
            loc, scale = vae.encode(images)  # (B, D) each
        else:
            loc, scale = vae.encode(images, member.reshape(-1))  # (S, B, D) each
        pyro.sample("z", dist.Normal(loc, scale).to_event(1))  # (S, B, D)
