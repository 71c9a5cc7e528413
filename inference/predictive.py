r"""The posterior predictive of eq. ``our_integral``: one entry point for every encoder posterior.

.. math::
    p(y \mid x^*, A) = \iiint p(y \mid x, A, w)\, p(w \mid \mathcal D)\, p(x \mid z)\,
    p(z \mid x^*) \,dw\,dx\,dz
    \approx \frac1S \sum_{s=1}^S p(y \mid x_s, A, w_s),\quad
    z_s \sim p(z \mid x^*),\ x_s \sim p_\theta(x \mid z_s),\ w_s \sim p(w \mid \mathcal D).

:func:`posterior_predictive` queries :func:`~ppl_ood.models.joint.joint_model` with
:class:`pyro.infer.Predictive`. It does so in two steps, so that the VAE's work is done once per
image whatever the number of families:

1. :func:`draw_analogues`: the encoder posterior (a registered
   :class:`~ppl_ood.inference.encoders.EncoderPosterior`) gives ``z``, the only line that depends
   on it: the amortized one by tracing the guide's ``z`` site
   (:func:`~ppl_ood.models.joint.encoder_guide`, the VAE's :math:`q_\phi(z \mid x^*)`, the
   paper's method), ``mcmc``/``smc`` and any encoder that draws its own z by its sampler, and
   ``none`` not at all (no VAE; the predictor reads x* directly, the "without VAE" rows); then
   the decoder runs once and draws the analogues ``x``. The result is an :class:`Analogues`.
2. the model, conditioned on those ``z`` and ``x`` and on the family's S weight draws (a point
   mass per particle), runs the predictor and gives ``probs``; the time to collision, its mean
   and std follow.

Every family evaluated on the same images reads the same :class:`Analogues` (common random
numbers; ``inference.batched.predict_families``), so a family's predictions do not depend on
which others run beside it, and the decoder, the costliest pass of a decision, runs once.

``Predictive`` itself runs a model three times per call (a trace to guess the plate nesting,
one to find the return shapes, then the pass that counts). The particles here are a plate of
the model (``num_samples=1`` for Predictive), so one pass suffices: :class:`SinglePassPredictive`
keeps Predictive's interface and semantics (guide or posterior samples, ``return_sites``, no
gradients, observed sites unmasked) and runs the guide and the model once each. A test checks that
it returns exactly what ``pyro.infer.Predictive`` returns given the same samples.

Images: float32 (B, 3, 36, 64) in [0, 1], channels first (what ``load_motions`` gives); convert
8-bit channels-last arrays with :func:`images_from_uint8`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyro
import pyro.distributions as dist
import pyro.poutine as poutine
import torch
from pyro.infer import Predictive
from pyro.poutine.util import prune_subsample_sites
from torch import Tensor

from ppl_ood.config import choose
from ppl_ood.evaluation.ttc import TTCMethod, time_to_collision
from ppl_ood.inference.encoders import EncoderPosterior, get_encoder
from ppl_ood.inference.precision import autocast, resolve_precision
from ppl_ood.models.families.base import WEIGHT_SITE
from ppl_ood.models.joint import MEMBER_SITE, DecodeMode, encoder_guide, joint_model
from ppl_ood.models.validate import validate_batch, validate_images, validate_num_samples


class SinglePassPredictive(Predictive):
    """:class:`pyro.infer.Predictive` for models whose particles are a plate of the model.

    Same constructor (``model``, ``posterior_samples`` or ``guide``, ``num_samples`` (use 1),
    ``return_sites``); ``forward`` traces the guide once and the model once, conditioned on the
    guide's (or the given) samples, instead of three times each.
    """

    def forward(self, *args: Any, **kwargs: Any) -> dict[str, Tensor]:
        """Return ``{site: value}`` for ``return_sites`` (each with a leading axis of 1)."""
        if self.num_samples != 1:
            raise ValueError(
                f"num_samples: SinglePassPredictive draws its particles inside the model's plate; "
                f"got {self.num_samples}, use 1 (pass the particle count to the model)"
            )
        with torch.no_grad():
            if self.guide is not None:
                guide_tr = prune_subsample_sites(
                    poutine.trace(self.guide).get_trace(*args, **kwargs)
                )
                samples = {
                    name: site["value"]
                    for name, site in guide_tr.nodes.items()
                    if site["type"] == "sample" and not site["is_observed"]
                }
            else:
                samples = {k: v[0] for k, v in self.posterior_samples.items()}
            model = poutine.mask(self.model, mask=False)
            tr = poutine.trace(poutine.condition(model, samples)).get_trace(*args, **kwargs)
            tr = prune_subsample_sites(tr)
        sites = self.return_sites or [
            n for n, s in tr.nodes.items() if s["type"] == "sample" and n not in samples
        ]
        return {n: tr.nodes[n]["value"].unsqueeze(0) for n in sites}


@dataclass
class PredictiveResult:
    """S Monte Carlo samples of the posterior predictive for B motions.

    Attributes:
        probs: (S, B, 16) P(collided by step t) per sample.
        ttc: (S, B) time to collision per sample, seconds
            (:func:`ppl_ood.evaluation.ttc.time_to_collision`).
        ttc_mean: (B,) mean of ``ttc`` over the samples.
        ttc_std: (B,) its standard deviation (population, ``correction=0``).
        mean_probs: (B, 16) posterior-predictive P(collided by step t).
        config: Encoder, number of samples, TTC method, seed, family and decode mode.
        diagnostics: Per-image (B,) diagnostics of the encoder posterior (``r_hat``, ``ess``,
            ``divergences`` for ``mcmc``; empty for the amortized encoder).
        mcmc: The encoder's own record (the :class:`~ppl_ood.inference.mcmc.MCMCResult` for
            ``mcmc``), or ``None``.
    """

    probs: Tensor
    ttc: Tensor
    ttc_mean: Tensor
    ttc_std: Tensor
    mean_probs: Tensor
    config: dict = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)
    mcmc: Any = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-able per-motion summary (no per-sample arrays)."""
        out = {
            "config": self.config,
            "ttc_mean": self.ttc_mean.tolist(),
            "ttc_std": self.ttc_std.tolist(),
            "mean_probs": self.mean_probs.tolist(),
        }
        if self.mcmc is not None and hasattr(self.mcmc, "to_dict"):
            out["mcmc"] = self.mcmc.to_dict()
        return out


def images_from_uint8(images: np.ndarray | Tensor) -> Tensor:
    """8-bit channels-last images (B, 36, 64, 3) -> float32 (B, 3, 36, 64) in [0, 1]."""
    t = torch.as_tensor(images)
    if t.dtype != torch.uint8 or t.dim() != 4 or t.shape[-1] != 3:
        raise ValueError(
            f"images: expected uint8 (B, 36, 64, 3), got {t.dtype} {tuple(t.shape)}; float "
            "channels-first images need no conversion"
        )
    return t.permute(0, 3, 1, 2).float().div(255.0).contiguous()


@dataclass
class AnaloguePart:
    r"""The analogues of one chunk of images (``images[sl]``), as the model's sites hold them.

    Attributes:
        sl: Which images of the batch.
        z: (S, b, D) latents, or ``None`` without a VAE.
        x: (S, b, 3, 36, 64) the decoded analogues the predictor reads, or ``None``.
        likelihood: :math:`p_\theta(x \mid z)` with batch shape (S, b) (the decoder's one pass).
        member: (S,) each particle's member of an ensemble of VAEs, or ``None``.
    """

    sl: slice
    z: Tensor | None = None
    x: Tensor | None = None
    likelihood: Any = None
    member: Tensor | None = None


@dataclass
class Analogues:
    r"""An encoder's z draws and their decoded analogues x for B images: made once, read by all.

    Every family (and the row trained on reconstructions) that predicts on these images reads
    the same (z, x): common random numbers, so two families differ only in their weights, and the
    VAE runs once per batch instead of once per family. ``log_weights`` (amortized encoder only)
    are the importance weights of the same draws, :math:`\log p(z) + \log p_\theta(x^* \mid z)
    - \log q_\phi(z \mid x^*)`, from which :meth:`nll` gives the IWAE estimate of
    :math:`-\log p(x^*)` without another encoder or decoder pass.

    Attributes:
        parts: The chunks of images (:class:`AnaloguePart`), in order.
        num_images: B.
        num_samples: S.
        config: Encoder, its options, decode mode, seed, precision.
        diagnostics: Per-image (B,) diagnostics of the encoder posterior.
        record: The encoder's own record (the MCMC result), or ``None``.
        log_weights: (S, B) importance log-weights, or ``None``.
    """

    parts: list[AnaloguePart]
    num_images: int
    num_samples: int
    config: dict = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)
    record: Any = None
    log_weights: Tensor | None = None

    def nll(self, num_samples: int) -> Tensor:
        r"""IWAE :math:`-\log \hat p(x^*)` from the first K = ``num_samples`` draws, (B,) nats.

        The same estimator as :meth:`ppl_ood.models.vae.VAE.nll` (K draws of the encoder's
        :math:`q_\phi(z \mid x^*)`), on the draws the predictors read.

        Raises:
            ValueError: Without log-weights (not the amortized encoder, or not asked for), or
                for K above S.
        """
        import math

        if self.log_weights is None:
            raise ValueError(
                "num_samples: these analogues have no importance weights; draw them with the "
                "amortized encoder and log_weights=True"
            )
        if not 1 <= num_samples <= self.num_samples:
            raise ValueError(
                f"num_samples: the IWAE estimate takes K in 1..S={self.num_samples} of the drawn "
                f"latents; got {num_samples} (draw more samples, or lower nll_samples)"
            )
        lw = self.log_weights[:num_samples].double()  # (K, B)
        return (math.log(num_samples) - torch.logsumexp(lw, dim=0)).float()


class _Decoded:
    r"""The VAE as the model sees it once the analogues exist: ``likelihood(z)`` is the one pass.

    :func:`joint_model` asks ``vae.likelihood(z)`` for :math:`p_\theta(x \mid z)`; given the
    z the decoder already ran on, this returns that distribution instead of decoding again.
    """

    def __init__(self, latent_dim: int, part: AnaloguePart, num_members: int | None) -> None:
        self.latent_dim, self._part = latent_dim, part
        if num_members is not None:  # an ensemble: the model gains its site ``member``
            self.num_members = num_members

    def likelihood(self, z: Tensor, member: Tensor | None = None):
        if z is not self._part.z and not torch.equal(z, self._part.z):
            raise ValueError("z: not the latents these analogues were decoded from")
        if member is not None and not torch.equal(member, self._part.member):
            raise ValueError("member: not the members these analogues were decoded by")
        return self._part.likelihood


def draw_analogues(
    vae: Any | None,
    images: Tensor,
    encoder: EncoderPosterior | str = "amortized",
    num_samples: int = 100,
    seed: int | None = None,
    decode: DecodeMode | str = DecodeMode.SAMPLE,
    encoder_options: dict | None = None,
    chunk: int = 2048,
    precision: str = "fp32",
    log_weights: bool = False,
) -> Analogues:
    r"""Draw :math:`z \sim p(z \mid x^*)` and decode :math:`x \sim p_\theta(x \mid z)`, once.

    The encoder posterior gives z (the amortized one by tracing the guide's ``z`` site,
    :func:`~ppl_ood.models.joint.encoder_guide`; others by their own sampler); the decoder runs
    once per chunk of at most ``chunk`` decoded images. Pass the result to
    :func:`posterior_predictive` (``analogues=``) for each family.

    Args:
        vae: The VAE, or ``None`` (the encoder must then need none: ``"none"``).
        images: (B, 3, 36, 64) test images x* in [0, 1].
        encoder: A registered encoder-posterior name or an instance.
        num_samples: S.
        seed: Seeds Pyro/torch before the draws (``None``: the current global state).
        decode: :class:`~ppl_ood.models.joint.DecodeMode`.
        encoder_options: Options of an encoder given by name.
        chunk: Most decoded images (S x b) per decoder pass.
        precision: ``fp32`` or ``bf16`` arithmetic of the decoder pass.
        log_weights: Also keep the importance log-weights (amortized encoder, fp32) for
            :meth:`Analogues.nll`.

    Returns:
        The :class:`Analogues`.

    Raises:
        ValueError: On bad images, an unknown encoder, a VAE/encoder mismatch, or log-weights
            asked of an encoder that draws its own z.
    """
    enc = get_encoder(encoder, "encoder", **(encoder_options or {}))
    decode = choose(DecodeMode, decode, "decode")
    validate_images(images)
    validate_num_samples(num_samples)
    if vae is None and enc.needs_vae:
        raise ValueError(f"vae: encoder={enc.name!r} needs a VAE; pass one or use 'none'")
    if not enc.needs_vae:
        vae = None
    if seed is not None:
        pyro.set_rng_seed(seed)
    b = images.shape[0]
    drawn = enc.draw(vae, images, num_samples, seed)
    if drawn.z is not None and tuple(drawn.z.shape[:2]) != (num_samples, b):
        raise ValueError(
            f"encoder {enc.name!r}: draw() returned z of shape {tuple(drawn.z.shape)}; expected "
            f"(S={num_samples}, B={b}, D)"
        )
    if log_weights and (vae is None or not drawn.use_guide or drawn.vae is not None):
        raise ValueError(
            f"log_weights: the importance weights need the amortized encoder's q(z | x*) of "
            f"the one VAE; encoder {enc.name!r} draws its own z or uses other VAEs"
        )
    gen = vae if drawn.vae is None else drawn.vae  # the model that encodes and decodes
    members = getattr(gen, "num_members", None)
    if members is not None and not drawn.use_guide:
        raise ValueError(
            f"encoder {enc.name!r}: an ensemble of VAEs draws z through its guide (use_guide); "
            "its draw() returned z of its own"
        )
    config = {
        "encoder": enc.name,
        "encoder_options": enc.options(),
        "num_samples": num_samples,
        "decode": decode.value,
        "seed": seed,
        "precision": resolve_precision(precision, device_type=images.device.type).value,
    }
    if members is not None:
        config["members"] = members
    out = Analogues([], b, num_samples, config, drawn.diagnostics, drawn.record)
    if vae is None:
        out.parts.append(AnaloguePart(slice(0, b)))
        return out
    step = max(1, chunk // num_samples)
    weights = []
    with torch.no_grad(), pyro.validation_enabled(False):
        for start in range(0, b, step):
            sl = slice(start, start + step)
            xb = images[sl]
            with autocast(precision, images.device.type):
                member = None
                if drawn.use_guide:  # the guide's z site, q(z | x*)
                    tr = poutine.trace(encoder_guide).get_trace(gen, xb, num_samples)
                    z = tr.nodes["z"]["value"]  # (S, b, D)
                    if members is not None:  # (S, 1) -> (S,): each particle's member
                        member = tr.nodes[MEMBER_SITE]["value"].reshape(-1)
                else:
                    z = drawn.z[:, sl]
                # one decoder pass; batch (S, b)
                px = gen.likelihood(z) if member is None else gen.likelihood(z, member)
                if decode is DecodeMode.SAMPLE:
                    x = px.sample().clamp(0.0, 1.0)  # (S, b, 3, 36, 64)
                else:
                    x = px.mean.clamp(0.0, 1.0)
            if log_weights:
                prior = dist.Normal(torch.zeros_like(z), 1.0).to_event(1)
                lq = tr.nodes["z"]["fn"].log_prob(z)  # (S, b)
                weights.append((px.log_prob(xb) + prior.log_prob(z) - lq).float())
            out.parts.append(AnaloguePart(sl, z, x, px, member))
    if log_weights:
        out.log_weights = torch.cat(weights, dim=1)  # (S, B)
    return out


def posterior_predictive(
    vae: Any | None,
    fam: Any,
    images: Tensor,
    actions: Tensor,
    encoder: EncoderPosterior | str = "amortized",
    num_samples: int = 100,
    ttc: TTCMethod | str = TTCMethod.EXPECTED,
    encoder_options: dict | None = None,
    seed: int | None = None,
    decode: DecodeMode | str = DecodeMode.SAMPLE,
    chunk: int = 2048,
    weight_draws: Tensor | None = None,
    precision: str = "fp32",
    analogues: Analogues | None = None,
) -> PredictiveResult:
    """Sample the posterior predictive of eq. ``our_integral`` and the time to collision.

    Each of the S samples pairs one z (hence one decoded x) with one weight draw w. The z and x
    come from :func:`draw_analogues` (made here, or passed in to share them between families);
    the model :func:`~ppl_ood.models.joint.joint_model` then runs once, conditioned on them and
    on the weight draws.

    Args:
        vae: The VAE, or ``None`` (then the encoder must not need one, e.g. ``"none"``).
        fam: A trained predictor family.
        images: (B, 3, 36, 64) float test images x* in [0, 1] (see :func:`images_from_uint8`).
        actions: (B, 16) steering sequences in [-1, 1].
        encoder: A registered encoder-posterior name (``amortized``, ``mcmc``, ``none`` or a
            plugin's) or an :class:`~ppl_ood.inference.encoders.EncoderPosterior` instance.
        num_samples: S (the paper: 100).
        ttc: :class:`~ppl_ood.evaluation.ttc.TTCMethod`.
        encoder_options: Options of the encoder given by name (for ``mcmc`` those of
            :func:`~ppl_ood.inference.mcmc.mcmc_encoder_posterior` except ``num_samples``).
        seed: Seeds Pyro/torch for this call (``None``: use the current global state) and the
            time-to-collision draws.
        decode: :class:`~ppl_ood.models.joint.DecodeMode` of the predictor's input.
        chunk: Most decoded images (S x B_chunk) held at once; images are processed in chunks.
        weight_draws: Optional (S, P) draws of the family's posterior to reuse (default: fresh
            ``fam.sample_weight_draws(S)`` per call). A deployed robot can draw them once: each
            decision stays an unbiased S-sample estimate, and drawing 100 Bayes-by-backprop
            weight vectors (29 M normals) costs more than the rest of a decision.
        precision: ``fp32`` or ``bf16``: the arithmetic of the decoder and predictor passes
            (:func:`~ppl_ood.inference.precision.autocast`); the encoder's own sampler (MCMC)
            and the time to collision stay fp32.
        analogues: The :class:`Analogues` of these images (from :func:`draw_analogues` with the
            same encoder, S and decode mode); then ``encoder``, ``encoder_options`` and
            ``decode`` are read from them.

    Returns:
        A :class:`PredictiveResult`.

    Raises:
        ValueError: On bad images/actions, an unknown encoder, a VAE/encoder mismatch, or
            analogues of other images or another S.
    """
    ttc = choose(TTCMethod, ttc, "ttc")
    validate_batch(images, actions)
    validate_num_samples(num_samples)
    if analogues is None:
        analogues = draw_analogues(
            vae, images, encoder, num_samples, seed, decode, encoder_options, chunk, precision
        )
    elif (analogues.num_images, analogues.num_samples) != (images.shape[0], num_samples):
        raise ValueError(
            f"analogues: drawn for B={analogues.num_images} images and S={analogues.num_samples} "
            f"samples, but B={images.shape[0]}, S={num_samples} were asked; draw them for these "
            "images"
        )
    decode = DecodeMode(analogues.config["decode"])
    if weight_draws is None:
        with torch.no_grad():
            weight_draws = fam.sample_weight_draws(num_samples)  # (S, P)
    elif weight_draws.shape[0] != num_samples:
        raise ValueError(
            f"weight_draws: {weight_draws.shape[0]} draws for num_samples={num_samples}; "
            "pass one weight vector per sample"
        )
    parts = []  # (S, B_chunk, 16) each
    # The inputs were validated above; Pyro's and torch's per-distribution argument checks would
    # re-scan every (S, B, 3, 36, 64) pixel tensor and the (S, P) weight draws on each query
    # (measured: about 10 % of one decision).
    with pyro.validation_enabled(False), autocast(precision, images.device.type):
        for part in analogues.parts:
            post = {WEIGHT_SITE: weight_draws.unsqueeze(1)[None]}  # (1, S, 1, P)
            model_vae = None
            if part.z is not None:  # the model's z and x are the analogues' (no decoder pass)
                post |= {"z": part.z[None], "x": part.x[None]}  # (1, S, b, ...)
                if part.member is not None:
                    post[MEMBER_SITE] = part.member.reshape(1, -1, 1)  # (1, S, 1)
                model_vae = _Decoded(part.z.shape[-1], part, analogues.config.get("members"))
            sl = part.sl
            args = (model_vae, fam, images[sl], actions[sl], num_samples, None, decode)
            pred = SinglePassPredictive(
                joint_model, posterior_samples=post, num_samples=1, return_sites=("probs",)
            )
            parts.append(pred(*args)["probs"][0])  # (S, B_chunk, 16)
    probs = torch.cat(parts, dim=1).float()  # (S, B, 16); float32 even under autocast
    gen = torch.Generator(device=probs.device).manual_seed(seed) if seed is not None else None
    t = time_to_collision(probs, ttc, generator=gen)  # (S, B)
    config = {
        **analogues.config,
        "ttc": ttc.value,
        "seed": seed,
        "family": getattr(fam, "family_name", type(fam).__name__),
        "precision": resolve_precision(precision, device_type=images.device.type).value,
    }
    return PredictiveResult(
        probs=probs,
        ttc=t,
        ttc_mean=t.mean(0),
        ttc_std=t.std(0, correction=0),
        mean_probs=probs.mean(0),
        config=config,
        diagnostics=analogues.diagnostics,
        mcmc=analogues.record,
    )
