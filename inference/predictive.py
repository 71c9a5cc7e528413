r"""The posterior predictive of eq. ``our_integral``: one entry point for every encoder posterior.

.. math::
    p(y \mid x^*, A) = \iiint p(y \mid x, A, w)\, p(w \mid \mathcal D)\, p(x \mid z)\,
    p(z \mid x^*) \,dw\,dx\,dz
    \approx \frac1S \sum_{s=1}^S p(y \mid x_s, A, w_s),\quad
    z_s \sim p(z \mid x^*),\ x_s \sim p_\theta(x \mid z_s),\ w_s \sim p(w \mid \mathcal D).

:func:`posterior_predictive` queries :func:`~ppl_ood.models.joint.joint_model` with
:class:`pyro.infer.Predictive`; the only line that depends on the encoder posterior
(a registered :class:`~ppl_ood.inference.encoders.EncoderPosterior`) is how ``z`` is given:

* as a guide, :func:`~ppl_ood.models.joint.amortized_guide` (``amortized``: the VAE's
  :math:`q_\phi(z \mid x^*)`, the paper's method);
* as ``posterior_samples={"z": ...}`` of shape (S, B, D) (``mcmc`` and any encoder that draws
  its own z);
* not at all (``none``: no VAE; the predictor reads x* directly, the "without VAE" rows).

The S weight draws of the family enter the same way in every case (a point mass per particle),
and everything after ``z`` (decode, predictor, time to collision, mean and std) is shared.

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
import pyro.poutine as poutine
import torch
from pyro.infer import Predictive
from pyro.poutine.util import prune_subsample_sites
from torch import Tensor

from ppl_ood.config import choose
from ppl_ood.evaluation.ttc import TTCMethod, time_to_collision
from ppl_ood.inference.encoders import EncoderPosterior, get_encoder
from ppl_ood.inference.precision import autocast, precision_of
from ppl_ood.models.families.base import WEIGHT_SITE
from ppl_ood.models.joint import DecodeMode, amortized_guide, joint_model
from ppl_ood.models.validate import validate_batch, validate_num_samples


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
) -> PredictiveResult:
    """Sample the posterior predictive of eq. ``our_integral`` and the time to collision.

    Each of the S samples pairs one z (hence one decoded x) with one weight draw w.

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
        seed: Seeds Pyro/torch for this call (``None``: use the current global state).
        decode: :class:`~ppl_ood.models.joint.DecodeMode` of the predictor's input.
        chunk: Most decoded images (S x B_chunk) held at once; images are processed in chunks.
        weight_draws: Optional (S, P) draws of the family's posterior to reuse (default: fresh
            ``fam.sample_weight_draws(S)`` per call). A deployed robot can draw them once: each
            decision stays an unbiased S-sample estimate, and drawing 100 Bayes-by-backprop
            weight vectors (29 M normals) costs more than the rest of a decision.
        precision: ``fp32`` or ``bf16``: the arithmetic of the decoder and predictor passes
            (:func:`~ppl_ood.inference.precision.autocast`); the encoder's own sampler (MCMC)
            and the time to collision stay fp32.

    Returns:
        A :class:`PredictiveResult`.

    Raises:
        ValueError: On bad images/actions, an unknown encoder, or a VAE/encoder mismatch.
    """
    enc = get_encoder(encoder, "encoder", **(encoder_options or {}))
    ttc = choose(TTCMethod, ttc, "ttc")
    decode = choose(DecodeMode, decode, "decode")
    validate_batch(images, actions)
    validate_num_samples(num_samples)
    if vae is None and enc.needs_vae:
        raise ValueError(f"vae: encoder={enc.name!r} needs a VAE; pass one or use 'none'")
    if not enc.needs_vae:
        vae = None
    if seed is not None:
        pyro.set_rng_seed(seed)
    drawn = enc.draw(vae, images, num_samples, seed)
    if drawn.z is not None and tuple(drawn.z.shape[:2]) != (num_samples, images.shape[0]):
        raise ValueError(
            f"encoder {enc.name!r}: draw() returned z of shape {tuple(drawn.z.shape)}; expected "
            f"(S={num_samples}, B={images.shape[0]}, D)"
        )

    if weight_draws is None:
        with torch.no_grad():
            weight_draws = fam.sample_weight_draws(num_samples)  # (S, P)
    elif weight_draws.shape[0] != num_samples:
        raise ValueError(
            f"weight_draws: {weight_draws.shape[0]} draws for num_samples={num_samples}; "
            "pass one weight vector per sample"
        )
    step = max(1, chunk // num_samples) if vae is not None else images.shape[0]
    parts = []  # (S, B_chunk, 16) each
    # The inputs were validated above; Pyro's and torch's per-distribution argument checks would
    # re-scan every (S, B, 3, 36, 64) pixel tensor and the (S, P) weight draws on each query
    # (measured: about 10 % of one decision).
    with pyro.validation_enabled(False), autocast(precision, images.device.type):
        for start in range(0, images.shape[0], max(1, step)):
            sl = slice(start, start + step)
            args = (vae, fam, images[sl], actions[sl], num_samples, None, decode)
            if drawn.use_guide:  # z from the guide q(z | x*)
                pred = SinglePassPredictive(
                    joint_model,
                    guide=lambda *a: amortized_guide(*a, weight_draws=weight_draws),
                    num_samples=1,
                    return_sites=("probs",),
                )
            else:  # z from the encoder's samples (or no z at all)
                post = {WEIGHT_SITE: weight_draws.unsqueeze(1)[None]}  # (1, S, 1, P)
                if drawn.z is not None:
                    post["z"] = drawn.z[:, sl][None]  # (1, S, B_chunk, D)
                pred = SinglePassPredictive(
                    joint_model, posterior_samples=post, num_samples=1, return_sites=("probs",)
                )
            parts.append(pred(*args)["probs"][0])  # (S, B_chunk, 16)
    probs = torch.cat(parts, dim=1).float()  # (S, B, 16); float32 even under autocast
    gen = torch.Generator(device=probs.device).manual_seed(seed) if seed is not None else None
    t = time_to_collision(probs, ttc, generator=gen)  # (S, B)
    config = {
        "encoder": enc.name,
        "encoder_options": enc.options(),
        "num_samples": num_samples,
        "ttc": ttc.value,
        "decode": decode.value,
        "seed": seed,
        "family": getattr(fam, "family_name", type(fam).__name__),
        "precision": precision_of(precision).value,
    }
    return PredictiveResult(
        probs=probs,
        ttc=t,
        ttc_mean=t.mean(0),
        ttc_std=t.std(0, correction=0),
        mean_probs=probs.mean(0),
        config=config,
        diagnostics=drawn.diagnostics,
        mcmc=drawn.record,
    )
