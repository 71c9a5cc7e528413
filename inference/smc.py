r"""Tempered sequential Monte Carlo for the encoder posterior :math:`p(z \mid x^*)` [III, VI].

The paper encodes a test image with the amortized :math:`q_\phi(z \mid x^*)` and suggests
sampling instead where the recognition network errs on unfamiliar inputs. HMC
(:mod:`ppl_ood.inference.mcmc`) samples the posterior of a trained VAE poorly: the chains of one
image settle in local modes about 20 nats apart. SMC moves a population of N particles per image
through a sequence of tempered targets from a reference :math:`r(z)` to the posterior,

.. math:: \pi_\beta(z) \propto r(z)^{1-\beta}\,\bigl[p(z)\,p_\theta(x^* \mid z)\bigr]^\beta,
          \qquad 0 = \beta_0 < \beta_1 < \dots < \beta_T = 1,

reweighting by :math:`w \propto (p(z) p_\theta(x^* \mid z) / r(z))^{\beta_t - \beta_{t-1}}`,
resampling, and moving every particle by a few HMC (or MALA: one leapfrog step) transitions that
leave :math:`\pi_{\beta_t}` invariant. The reweighting puts particles in better modes ahead of
worse ones, which a single chain cannot do.

* **Reference** ``encoder`` (default): :math:`r = q_\phi(z \mid x^*)`, its scale widened by
  ``reference_scale``: most images need few temperatures; ``prior``: :math:`r = \mathcal N(0, I)`.
* **Temperatures** are chosen per image by bisection, so that the ESS of each reweighting is
  ``ess_target`` x N (Jasra et al. 2011); ``max_temperatures`` caps them (the last step then
  goes to 1 whatever its ESS, and the per-image ESS says so).
* **Moves** run in coordinates whitened by each image's weighted particle standard deviation per
  dimension (a diagonal mass matrix), with a step size per image adapted to ``target_accept``
  from the acceptance of the previous move.
* **Vectorised**: the particles of every image of a batch are one (N, B, D) tensor and one
  decoder pass; images whose temperature has reached 1 leave the batch.
* **By-product**: :math:`\log \hat Z = \sum_t \log \frac1N \sum_i w_t^i` is an unbiased
  estimate of :math:`p(x^*)` (in Z), so :math:`-\log \hat Z` is an NLL of x* to set beside the
  importance-sampled (IWAE) one of :meth:`ppl_ood.models.vae.VAE.nll`.

Diagnostics per image: temperatures used, the smallest ESS of a reweighting, the mean acceptance
of the moves, the share of distinct particles at the end and :math:`\log \hat Z`. Agreement
between independent runs is the test of mixing: :func:`smc_r_hat` is arviz's rank-normalised
R-hat with the runs as chains.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import pyro
import torch
from torch import Tensor

from ppl_ood.config import choose
from ppl_ood.inference.hmc import laplace_whitening
from ppl_ood.inference.mcmc import import_arviz, resolve_likelihood
from ppl_ood.inference.precision import autocast

__all__ = [
    "DIAGNOSTICS",
    "Reference",
    "SMCResult",
    "smc_encoder_posterior",
    "smc_r_hat",
    "systematic_resample",
]


class Reference(str, Enum):
    """Where the tempering starts (the distribution at temperature 0)."""

    LAPLACE = "laplace"
    r"""Default. The Laplace approximation at the posterior mode found from the encoder mean
    (:func:`~ppl_ood.inference.hmc.laplace_whitening`: Adam, Newton steps, the Hessian with
    eigenvalues floored at 1), its covariance times ``reference_scale**2``; the moves are
    whitened by its Cholesky factor (a dense mass matrix)."""

    ENCODER = "encoder"
    r"""The amortized :math:`q_\phi(z \mid x^*)` (its scale times ``reference_scale``)."""

    PRIOR = "prior"
    r"""The prior :math:`\mathcal N(0, I)` (the classical annealing path; many more steps)."""


#: The per-image (B,) diagnostics of an SMC run, as :meth:`SMCResult.diagnostics` names them.
DIAGNOSTICS = ("log_evidence", "num_temperatures", "ess_min", "accept_rate", "unique")


@dataclass
class SMCResult:
    r"""What one SMC run of the encoder posterior did.

    Attributes:
        samples: (B, N, D) equally weighted draws per image (the resampled particles after the
            final moves).
        log_evidence: (B,) :math:`\log \hat p(x^*)`, nats.
        num_temperatures: (B,) reweighting steps to reach temperature 1.
        ess_min: (B,) the smallest ESS of a reweighting step, as a fraction of N (``ess_target``
            unless ``max_temperatures`` forced the last step).
        accept_rate: (B,) mean acceptance probability of the moves.
        unique: (B,) share of distinct particles after the final moves.
        seconds: Wall time.
        evaluations: Gradient evaluations of :math:`\log p_\theta(x^* \mid z)` per particle
            (the most any image used).
        config: The options.
    """

    samples: Tensor
    log_evidence: Tensor
    num_temperatures: Tensor
    ess_min: Tensor
    accept_rate: Tensor
    unique: Tensor
    seconds: float
    evaluations: int
    config: dict = field(default_factory=dict)

    @property
    def seconds_per_image(self) -> float:
        """Wall time divided by the number of images."""
        return self.seconds / max(1, self.samples.shape[0])

    def diagnostics(self) -> dict[str, Tensor]:
        """Per-image (B,) arrays worth storing beside predictions (:data:`DIAGNOSTICS`)."""
        return {name: getattr(self, name) for name in DIAGNOSTICS}

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary: totals and per-image lists (no samples)."""
        return {
            "config": self.config,
            "num_images": int(self.samples.shape[0]),
            "seconds": self.seconds,
            "seconds_per_image": self.seconds_per_image,
            "evaluations_per_particle": self.evaluations,
            "per_image": {k: v.tolist() for k, v in self.diagnostics().items()},
        }

    def save(self, out_dir: str | Path) -> Path:
        """Write ``smc.json`` (this record; strict JSON, atomically) into ``out_dir``."""
        from ppl_ood.atomic import write_json_atomic

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "smc.json", self.to_dict(), indent=2, sort_keys=False)
        return out


def systematic_resample(log_w: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Systematic resampling per column: (N, B) log weights -> (N, B) particle indices."""
    n, b = log_w.shape
    w = torch.softmax(log_w.double(), 0)  # (N, B)
    cdf = w.cumsum(0)
    cdf[-1] = 1.0
    u0 = torch.rand(b, generator=generator, dtype=torch.float64, device=log_w.device)
    points = (torch.arange(n, dtype=torch.float64, device=log_w.device)[:, None] + u0) / n
    idx = torch.searchsorted(cdf.T.contiguous(), points.T.contiguous()).T  # (N, B)
    return idx.clamp_(max=n - 1)


def _ess_fraction(log_w: Tensor) -> Tensor:
    """(N, B) log weights -> (B,) ESS / N."""
    lw = log_w.double()
    ess = torch.exp(2 * torch.logsumexp(lw, 0) - torch.logsumexp(2 * lw, 0))
    return (ess / lw.shape[0]).to(log_w.dtype)


def _next_increment(ell: Tensor, remaining: Tensor, target: float, iters: int = 40) -> Tensor:
    """Per column, the largest step d in (0, remaining] with ESS(d * ell) >= target (bisection)."""
    ell = torch.where(torch.isfinite(ell), ell, torch.full_like(ell, -1e30)).double()
    rem = remaining.double()
    full = _ess_fraction(rem * ell) >= target
    lo, hi = torch.zeros_like(rem), rem.clone()
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        ok = _ess_fraction(mid * ell) >= target
        lo = torch.where(ok, mid, lo)
        hi = torch.where(ok, hi, mid)
    # lo may be 0 when even a tiny step collapses the weights: take the smallest tried step
    step = torch.where(lo > 0, lo, hi)
    return torch.where(full, rem, step).to(remaining.dtype)


def smc_encoder_posterior(
    decoder: Any,
    images: Tensor,
    *,
    num_samples: int = 100,
    num_particles: int | None = None,
    reference: Reference | str = Reference.LAPLACE,
    reference_scale: float = 1.5,
    mode_steps: int = 100,
    newton_steps: int = 1,
    num_starts: int = 1,
    ess_target: float = 0.5,
    num_moves: int = 2,
    final_moves: int = 4,
    leapfrog_steps: int = 1,
    step_size: float = 0.5,
    target_accept: float = 0.6,
    max_temperatures: int = 40,
    init_loc: Tensor | None = None,
    init_scale: Tensor | None = None,
    latent_dim: int | None = None,
    precision: str = "fp32",
    seed: int | None = None,
    out_dir: str | Path | None = None,
) -> SMCResult:
    r"""Sample :math:`p(z \mid x^*) \propto \mathcal N(z; 0, I)\,p_\theta(x^* \mid z)` per image.

    Args:
        decoder: An object with ``likelihood(z)`` (the VAE) or a callable
            ``z (..., B, D) -> Distribution`` with batch shape ``(..., B)``.
        images: (B, *event_shape) the observed x*.
        num_samples: Draws returned per image (the first ``num_samples`` of a random order of
            the particles).
        num_particles: N particles per image (default ``num_samples``; must be >= it).
        reference: :class:`Reference`: the encoder's q (default) or the prior.
        reference_scale: The factor on the reference's scale (``laplace`` and ``encoder``): a
            wider reference covers the posterior where the approximation is too confident.
        mode_steps: ``laplace`` only: Adam steps of the mode search from the encoder mean.
        newton_steps: ``laplace`` only: Newton refinements of the mode.
        num_starts: ``laplace`` only: starts of the mode search per image (the encoder mean and
            draws around it); the lowest-potential end point is kept.
        ess_target: ESS fraction each reweighting keeps (0 < x < 1).
        num_moves: Move transitions per particle after each reweighting.
        final_moves: Extra transitions at temperature 1 (to spread resampled duplicates).
        leapfrog_steps: Leapfrog steps per transition (1: MALA).
        step_size: Initial step size in whitened units (then adapted per image).
        target_accept: Acceptance rate the step-size adaptation aims at.
        max_temperatures: Cap on reweighting steps per image (the last one goes to 1).
        init_loc: (B, D) reference mean (default the encoder's mean via ``decoder.encode``).
        init_scale: (B, D) reference scale (default the encoder's scale).
        latent_dim: D when neither ``init_loc`` nor ``decoder.encode`` gives it.
        precision: ``fp32`` or ``bf16`` (autocast of the decoder's passes).
        seed: Seed of this run's random numbers (None: a draw from torch's global generator).
        out_dir: If given, the record (``smc.json``) is written there.

    Returns:
        An :class:`SMCResult`.
    """
    reference = choose(Reference, reference, "reference")
    num_particles = num_samples if num_particles is None else int(num_particles)
    checks = {
        "num_samples": num_samples >= 1,
        "num_particles": num_particles >= max(2, num_samples),
        "ess_target": 0.0 < ess_target < 1.0,
        "num_moves": num_moves >= 0,
        "final_moves": final_moves >= 0,
        "leapfrog_steps": leapfrog_steps >= 1,
        "step_size": step_size > 0,
        "target_accept": 0.0 < target_accept < 1.0,
        "max_temperatures": max_temperatures >= 1,
        "reference_scale": reference_scale > 0,
        "mode_steps": mode_steps >= 0,
        "newton_steps": newton_steps >= 0,
        "num_starts": num_starts >= 1,
    }
    bad = [k for k, ok in checks.items() if not ok]
    if bad:
        raise ValueError(
            f"{bad[0]}: out of range (num_samples >= 1, num_particles >= max(2, num_samples), "
            "0 < ess_target < 1, moves >= 0, leapfrog_steps >= 1, step_size > 0, "
            "0 < target_accept < 1, max_temperatures >= 1, reference_scale > 0)"
        )
    likelihood = resolve_likelihood(decoder)
    images = images.detach()
    num_images = images.shape[0]
    if init_loc is None and reference is not Reference.PRIOR and hasattr(decoder, "encode"):
        with torch.no_grad():
            init_loc, enc_scale = decoder.encode(images)
        init_scale = enc_scale if init_scale is None else init_scale
    if init_loc is None:
        if latent_dim is None:
            latent_dim = getattr(decoder, "latent_dim", None)
        if latent_dim is None or reference is not Reference.PRIOR:
            raise ValueError(
                "init_loc: needed when the decoder has no encode() (or pass reference='prior' "
                "and latent_dim)"
            )
        init_loc = torch.zeros(num_images, latent_dim, device=images.device)
    loc = init_loc.detach().float()
    if loc.shape[0] != num_images:
        raise ValueError(f"init_loc: shape {tuple(loc.shape)} does not match {num_images} images")
    dev, d = loc.device, loc.shape[-1]
    gen = torch.Generator(device=dev).manual_seed(
        int(torch.randint(0, 2**62, ()).item()) if seed is None else seed
    )
    half_log_2pi_d = 0.5 * d * math.log(2 * math.pi)

    def log_target(z: Tensor, cols: Tensor) -> Tensor:  # (N, b, D) -> (N, b): log p(z) p(x*|z)
        with autocast(precision, dev.type):
            ll = likelihood(z).log_prob(images[cols])
        return -0.5 * (z * z).sum(-1) - half_log_2pi_d + ll.float()

    def grad_target(z: Tensor, cols: Tensor) -> tuple[Tensor, Tensor]:
        with torch.enable_grad():
            z = z.detach().requires_grad_(True)
            lp = log_target(z, cols)
            (g,) = torch.autograd.grad(lp.sum(), z)
        return lp.detach(), g.detach()

    training = getattr(decoder, "training", None)
    if training:
        decoder.eval()
    t0 = time.perf_counter()
    n = num_particles
    evals = torch.zeros(num_images, dtype=torch.long, device=dev)
    beta = torch.zeros(num_images, device=dev, dtype=torch.float64)
    log_z = torch.zeros(num_images, device=dev, dtype=torch.float64)
    temps = torch.zeros(num_images, dtype=torch.long, device=dev)
    ess_min = torch.ones(num_images, device=dev)
    acc_sum = torch.zeros(num_images, device=dev)
    acc_count = torch.zeros(num_images, device=dev)
    eps = torch.full((num_images,), float(step_size), device=dev)
    try:
        with pyro.validation_enabled(False):
            # The reference r = N(ref_loc, ref_chol ref_chol^T), per image.
            if reference is Reference.PRIOR:
                ref_loc, ref_chol = torch.zeros_like(loc), torch.eye(d, device=dev).expand(
                    num_images, d, d
                )
            elif reference is Reference.ENCODER:
                scale = torch.ones_like(loc) if init_scale is None else init_scale.float()
                ref_loc, ref_chol = loc, torch.diag_embed(scale * reference_scale)
            else:
                all_b = torch.arange(num_images, device=dev)
                ref_loc, chol = laplace_whitening(
                    lambda z: -log_target(z, all_b), loc, mode_steps, newton_steps, num_starts,
                    generator=gen,
                )  # fmt: skip
                ref_chol = chol * reference_scale
            ref_chol = ref_chol.contiguous()
            ref_logdet = ref_chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)  # (B,)

            def log_ref(z: Tensor, cols: Tensor) -> tuple[Tensor, Tensor]:
                """Log r(z) (N, b) and its gradient (N, b, D)."""
                diff = (z - ref_loc[cols]).unsqueeze(-1)  # (N, b, D, 1)
                chol = ref_chol[cols]
                u = torch.linalg.solve_triangular(chol, diff, upper=False)  # L^-1 (z - m)
                g = -torch.linalg.solve_triangular(chol.transpose(-1, -2), u, upper=True)
                lr_ = -0.5 * (u * u).sum((-1, -2)) - ref_logdet[cols] - half_log_2pi_d
                return lr_, g.squeeze(-1)

            z = ref_loc + torch.einsum(
                "bij,nbj->nbi", ref_chol, torch.randn((n, num_images, d), generator=gen, device=dev)
            )
            lt, g_lt = grad_target(z, torch.arange(num_images, device=dev))  # (N, B), (N, B, D)
            evals += 1
            # the moves' whitening W (z = W u): the reference's factor, then (for the diagonal
            # references) the weighted per-dimension spread of the particles
            whiten = ref_chol.clone()

            def move(cols, z_a, lt_a, g_a, b_a, steps):
                """``steps`` HMC transitions of the particles of images ``cols``.

                At temperature ``b_a`` (b,), in the coordinates u of z = W u (W: ``whiten``).
                """
                evals[cols] += steps * leapfrog_steps
                w_mat = whiten[cols]  # (b, D, D)
                bb = b_a.float()[None, :, None]  # (1, b, 1)

                def pi(z_, lt_, g_):  # log pi_beta and its gradient in u
                    lr_, g_ref = log_ref(z_, cols)
                    lp_ = (1 - bb[..., 0]) * lr_ + bb[..., 0] * lt_
                    g_z = (1 - bb) * g_ref + bb * g_
                    return lp_, torch.einsum("bji,nbj->nbi", w_mat, g_z)  # W^T grad

                def step_z(p_, e_):  # z-displacement of a u-step e * p
                    return torch.einsum("bij,nbj->nbi", w_mat, e_ * p_)

                lp, gp = pi(z_a, lt_a, g_a)
                for _ in range(steps):
                    e = eps[cols][None, :, None]  # (1, b, 1)
                    p0 = torch.randn(z_a.shape, generator=gen, device=dev)
                    zq = z_a
                    p = p0 + 0.5 * e * gp
                    for k in range(leapfrog_steps):
                        zq = zq + step_z(p, e)
                        ltq, gq = grad_target(zq, cols)
                        lpq, gpq = pi(zq, ltq, gq)
                        if k < leapfrog_steps - 1:
                            p = p + e * gpq
                    p = p + 0.5 * e * gpq
                    log_acc = lpq - lp - 0.5 * (p * p).sum(-1) + 0.5 * (p0 * p0).sum(-1)
                    log_acc = torch.where(torch.isfinite(log_acc), log_acc, -torch.inf)
                    acc_p = log_acc.clamp(max=0).exp()  # (N, b)
                    accept = torch.rand(acc_p.shape, generator=gen, device=dev) < acc_p
                    z_a = torch.where(accept[..., None], zq, z_a)
                    lt_a = torch.where(accept, ltq, lt_a)
                    g_a = torch.where(accept[..., None], gq, g_a)
                    lp = torch.where(accept, lpq, lp)
                    gp = torch.where(accept[..., None], gpq, gp)
                    mean_acc = acc_p.mean(0)  # (b,)
                    acc_sum[cols] += mean_acc
                    acc_count[cols] += 1
                    eps[cols] = (eps[cols] * torch.exp(mean_acc - target_accept)).clamp(1e-3, 2.0)
                return z_a, lt_a, g_a

            while bool((beta < 1).any()):
                cols = (beta < 1).nonzero().squeeze(-1)
                ell = (lt[:, cols] - log_ref(z[:, cols], cols)[0]).double()  # log target/ref
                last = temps[cols] + 1 >= max_temperatures
                rem = 1.0 - beta[cols]
                delta = torch.where(last, rem, _next_increment(ell, rem, ess_target))
                log_w = delta[None] * ell  # (N, b); particles are equally weighted before it
                log_z[cols] += torch.logsumexp(log_w, 0) - math.log(n)
                ess_min[cols] = torch.minimum(ess_min[cols], _ess_fraction(log_w).float())
                b_new = torch.where(rem - delta < 1e-9, torch.ones_like(rem), beta[cols] + delta)
                beta[cols] = b_new
                temps[cols] += 1
                z_c = z[:, cols]
                if reference is not Reference.LAPLACE:
                    w = torch.softmax(log_w, 0).float()  # (N, b)
                    mean = (w[..., None] * z_c).sum(0)
                    var = (w[..., None] * (z_c - mean) ** 2).sum(0)
                    whiten[cols] = torch.diag_embed(var.sqrt().clamp(min=1e-3))
                idx = systematic_resample(log_w, gen)  # (N, b)
                take = idx[..., None].expand(-1, -1, d)
                z_a = torch.gather(z_c, 0, take)
                lt_a = torch.gather(lt[:, cols], 0, idx)
                g_a = torch.gather(g_lt[:, cols], 0, take)
                z_a, lt_a, g_a = move(cols, z_a, lt_a, g_a, b_new, num_moves)
                z[:, cols], lt[:, cols], g_lt[:, cols] = z_a, lt_a, g_a
            if final_moves:
                all_cols = torch.arange(num_images, device=dev)
                z, lt, g_lt = move(all_cols, z, lt, g_lt, beta, final_moves)
    finally:
        if training:
            decoder.train()
    seconds = time.perf_counter() - t0
    order = torch.argsort(torch.rand((n, num_images), generator=gen, device=dev), 0)[:num_samples]
    draws = torch.gather(z, 0, order[..., None].expand(-1, -1, d))  # (S, B, D)
    unique = torch.tensor(
        [torch.unique(z[:, b], dim=0).shape[0] / n for b in range(num_images)], device=dev
    )
    config = {
        "num_samples": num_samples,
        "num_particles": n,
        "reference": reference.value,
        "reference_scale": reference_scale,
        "mode_steps": mode_steps,
        "newton_steps": newton_steps,
        "num_starts": num_starts,
        "ess_target": ess_target,
        "num_moves": num_moves,
        "final_moves": final_moves,
        "leapfrog_steps": leapfrog_steps,
        "step_size": step_size,
        "target_accept": target_accept,
        "max_temperatures": max_temperatures,
        "precision": precision,
        "seed": seed,
    }
    result = SMCResult(
        samples=draws.transpose(0, 1).contiguous(),
        log_evidence=log_z.float(),
        num_temperatures=temps,
        ess_min=ess_min,
        accept_rate=acc_sum / acc_count.clamp(min=1),
        unique=unique,
        seconds=seconds,
        evaluations=int(evals.max()),
        config=config,
    )
    if out_dir is not None:
        result.save(out_dir)
    return result


def smc_r_hat(runs: list[Tensor] | Tensor) -> Tensor:
    """Rank-normalised R-hat per image over independent runs (the runs as chains), via arviz.

    Args:
        runs: R >= 2 tensors (B, N, D) of equally weighted draws (``SMCResult.samples``).

    Returns:
        (B,) the max over latent dims of R-hat.
    """
    stack = torch.stack(list(runs)) if not torch.is_tensor(runs) else runs  # (R, B, N, D)
    if stack.shape[0] < 2:
        raise ValueError("runs: R-hat needs at least 2 independent runs")
    az = import_arviz()
    idata = az.from_dict(
        posterior={"z": stack.permute(0, 2, 1, 3).cpu().numpy()},  # (chain, draw, B, D)
        dims={"z": ["image", "latent"]},
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r = torch.as_tensor(az.rhat(idata, var_names=["z"])["z"].values)  # (B, D)
    return r.nan_to_num(nan=math.inf).amax(-1).float()
