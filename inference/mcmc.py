r"""MCMC for the encoder posterior :math:`p(z \mid x^*) \propto p(z)\, p_\theta(x^* \mid z)` [III].

The paper encodes a test image with the amortized guide :math:`q_\phi(z \mid x^*)` and notes that
"alternative approximate inference methods, such as sampling" could avoid the recognition
network's errors on OOD inputs. This module is that alternative: Hamiltonian Monte Carlo on

.. math:: U(z) = \tfrac12 \lVert z \rVert^2 - \log p_\theta(x^* \mid z),

for a batch of B images at once (the kernel and the Laplace whitening live in
:mod:`ppl_ood.inference.hmc`; every public name is importable from here).

Kernels (:class:`MCMCKernelName`):

* ``hmc`` (default): :class:`~ppl_ood.inference.hmc.BatchedHMC` under :class:`pyro.infer.MCMC`.
  C chains per image are a tensor dimension (Pyro runs ``num_chains > 1`` in processes), each
  chain adapts its own step size by dual averaging (Hoffman & Gelman 2014) and each image its own
  diagonal mass matrix. By default (:class:`Preconditioner` ``laplace``) chains run in coordinates
  whitened by each image's Laplace approximation (a dense mass matrix). Trajectory lengths are
  jittered per chain and transition.
* ``nuts``: Pyro's NUTS on the joint potential of the batch (one shared step size and tree, a
  diagonal mass matrix over all B x D coordinates), chains run one after the other.

Measured on the trained VAE of the benchmark (``scripts/_bench_mcmc.py``): the posterior is
sharp and multimodal; chains of one image settle in local modes whose mean potentials differ by
about 20 nats (the typical-set spread is about 4 nats for 32 dims) and do not cross within a few
hundred transitions, so split R-hat stays far above 1.05 there. The multi-start mode search
(``num_starts``) puts every chain near the best mode found, which helps but does not fix this.

Diagnostics are per image: rank-normalised split-chain :math:`\hat R` and bulk ESS from arviz,
computed on every post-warm-up draw (``draws_per_chain`` per chain; the ``num_samples`` returned
are an even thinning of them), divergences (energy error > 1000 or
non-finite), step size and acceptance rate. The decoder is anything with ``likelihood(z)`` that
returns a Distribution whose batch shape is ``z.shape[:-1]`` (the VAE of ppl_ood.models.vae, or the
linear-Gaussian decoder of the tests), or such a callable itself.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import pyro
import torch
from torch import Tensor

from ppl_ood.atomic import write_json_atomic
from ppl_ood.config import choose
from ppl_ood.inference.hmc import (
    BatchedHMC,
    find_mode,
    laplace_whitening,
    run_batched_hmc,
    run_nuts,
    standard_potential,
)

__all__ = [
    "BatchedHMC",
    "MCMCKernelName",
    "MCMCResult",
    "Preconditioner",
    "find_mode",
    "laplace_whitening",
    "mcmc_encoder_posterior",
]


class MCMCKernelName(str, Enum):
    """Which MCMC kernel samples the encoder posterior."""

    HMC = "hmc"
    """Batched HMC (:class:`BatchedHMC`): vectorised chains, per-chain step size, per-image mass
    matrix. Fast when many images are processed together (the default)."""

    NUTS = "nuts"
    """Pyro's NUTS on the batch's joint potential; one step size for all images, chains
    sequential. The reference implementation; slower."""


class Preconditioner(str, Enum):
    """How the batched HMC kernel whitens each image's posterior before sampling."""

    LAPLACE = "laplace"
    r"""Default. Adam from the encoder mean, then saddle-free Newton steps, find the posterior
    mode :math:`\hat z`; HMC then runs in :math:`u` with :math:`z = \hat z + L u`, where
    :math:`L L^T` is the inverse of the Hessian of :math:`U` at the mode (eigenvalues floored at
    1, the prior's curvature): a dense mass matrix per image. Measured on a trained VAE: the
    posterior's scales range over 0.02-1 (Hessian eigenvalues about 6 to 2000) with strong
    correlations, which a diagonal mass matrix cannot absorb, and the mode lies 2.5-3.5 prior
    units from the encoder mean (12-18 for OOD images). A windowed diagonal adaptation in
    :math:`u` then corrects the remaining scale."""

    DIAG = "diag"
    """Windowed diagonal mass-matrix adaptation only, initialised from the encoder's variance."""


@dataclass
class MCMCResult:
    """What one MCMC run of the encoder posterior did (the same small record for every kernel).

    Attributes:
        samples: (B, N, D) posterior draws per image, chains interleaved (draw i is kept draw
            i // C of chain i % C; each chain evenly thinned when ``draws_per_chain`` exceeds
            ``ceil(N / C)``), N = ``num_samples``.
        chains: (C, n, B, D) the draws grouped by chain (n draws per chain after warm-up).
        r_hat: (B,) max over latent dims of the rank-normalised split-chain R-hat.
        ess: (B,) min over latent dims of the bulk effective sample size.
        divergences: (B,) divergent transitions after warm-up (for ``nuts``: of the joint run,
            the same count for every image).
        step_size: (B,) mean step size after warm-up.
        accept_rate: (B,) mean acceptance probability after warm-up.
        seconds: Wall time of warm-up plus sampling.
        config: Kernel name, chains, samples, warm-up steps and kernel options.
        idata: The :class:`arviz.InferenceData` (posterior ``z`` with dims chain, draw, image,
            latent; sample_stats ``diverging``, ``acceptance_rate``, ``step_size``).
    """

    samples: Tensor
    chains: Tensor
    r_hat: Tensor
    ess: Tensor
    divergences: Tensor
    step_size: Tensor
    accept_rate: Tensor
    seconds: float
    config: dict = field(default_factory=dict)
    idata: Any = None

    @property
    def r_hat_max(self) -> float:
        """Worst R-hat over all images and dims."""
        return float(self.r_hat.max())

    @property
    def ess_min(self) -> float:
        """Smallest bulk ESS over all images and dims."""
        return float(self.ess.min())

    @property
    def seconds_per_image(self) -> float:
        """Wall time divided by the number of images."""
        return self.seconds / self.samples.shape[0]

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary: totals and per-image lists (no samples)."""
        return {
            "config": self.config,
            "num_images": int(self.samples.shape[0]),
            "seconds": self.seconds,
            "seconds_per_image": self.seconds_per_image,
            "r_hat_max": self.r_hat_max,
            "ess_min": self.ess_min,
            "divergences_total": int(self.divergences.sum()),
            "r_hat_method": "rank-normalised split-chain R-hat (arviz), max over latent dims",
            "per_image": {
                "r_hat": self.r_hat.tolist(),
                "ess_bulk": self.ess.tolist(),
                "divergences": self.divergences.tolist(),
                "step_size": self.step_size.tolist(),
                "accept_rate": self.accept_rate.tolist(),
            },
        }

    def save(self, out_dir: str | Path) -> Path:
        """Write ``mcmc.json`` (this record) and ``mcmc.nc`` (the InferenceData, via arviz)."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "mcmc.json", self.to_dict(), indent=2, sort_keys=False)
        if self.idata is not None:
            self.idata.to_netcdf(str(out / "mcmc.nc"), engine="h5netcdf")
        return out


def import_arviz():
    """arviz, imported without its FutureWarnings (shared by the MCMC and SMC records)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        import arviz

    return arviz


def resolve_likelihood(decoder: Any) -> Callable[[Tensor], Any]:
    """``decoder.likelihood`` (the VAE), or ``decoder`` itself when it is a callable."""
    if hasattr(decoder, "likelihood"):
        return decoder.likelihood
    if callable(decoder):
        return decoder
    raise ValueError(
        f"decoder: expected an object with .likelihood(z) or a callable z -> Distribution, "
        f"got {type(decoder).__name__}"
    )


def mcmc_encoder_posterior(
    decoder: Any,
    images: Tensor,
    *,
    num_samples: int = 100,
    warmup_steps: int = 100,
    num_chains: int = 4,
    draws_per_chain: int | None = None,
    kernel: MCMCKernelName | str = MCMCKernelName.HMC,
    preconditioner: Preconditioner | str = Preconditioner.LAPLACE,
    mode_steps: int = 300,
    newton_steps: int = 2,
    num_starts: int = 4,
    init_loc: Tensor | None = None,
    init_scale: Tensor | None = None,
    latent_dim: int | None = None,
    trajectory_length: float = 3.0,
    max_leapfrog: int = 32,
    target_accept: float = 0.8,
    max_tree_depth: int = 6,
    seed: int | None = None,
    out_dir: str | Path | None = None,
    progress: bool = False,
) -> MCMCResult:
    r"""Sample :math:`p(z \mid x^*) \propto \mathcal N(z; 0, I)\, p_\theta(x^* \mid z)` per image.

    Start: with the default ``laplace`` preconditioner the encoder mean ``init_loc`` is where the
    mode search starts; chain 0 starts at the mode found and chains c > 0 at draws from the
    Laplace approximation (measured on a trained VAE, the mode is 2.5-3.5 prior units and
    thousands of nats away from the encoder mean, a trip that would eat the warm-up). With
    ``diag`` or ``nuts``, chain 0 starts exactly at ``init_loc`` and chain c > 0 at a draw from
    :math:`\mathcal N(\text{init\_loc}, \text{init\_scale}^2)`. Without ``init_loc``, a
    decoder with ``encode(images) -> (loc, scale)`` (the VAE) provides both; otherwise chains
    start at 0 with scale 1.

    Args:
        decoder: An object with ``likelihood(z)`` (e.g. the VAE) or a callable
            ``z (..., B, D) -> Distribution`` with batch shape ``(..., B)`` and event shape that
            of one image.
        images: (B, *event_shape) the observed x*, e.g. (B, 3, 36, 64) floats in [0, 1].
        num_samples: Draws kept per image after warm-up, over all chains (rounded up to a
            multiple of ``num_chains`` and then trimmed).
        warmup_steps: Adaptation transitions per chain (discarded).
        num_chains: Chains per image (>= 2 for a between-chain R-hat). Chains are a tensor
            dimension of the ``hmc`` kernel, so 4 cost about twice 2 per transition, not more.
        draws_per_chain: Post-warm-up draws per chain (default ``ceil(num_samples /
            num_chains)``). When larger, R-hat and ESS use every draw and ``samples`` is an even
            thinning of each chain to ``num_samples`` in all: with only 100 draws per image the
            max over 32 latent dims of split R-hat exceeds 1.05 for about half of the images
            even for independent draws, so a trustworthy R-hat needs more draws than are kept.
        kernel: :class:`MCMCKernelName`.
        preconditioner: ``hmc`` only: :class:`Preconditioner` (dense Laplace by default).
        mode_steps: ``laplace`` only: Adam steps of the mode search from the encoder mean.
        newton_steps: ``laplace`` only: Newton refinements of the mode.
        num_starts: ``laplace`` only: starts of the mode search per image (the encoder mean
            and draws of N(encoder mean, I)); the lowest-U end point is kept.
        init_loc: (B, D) starting point; default the encoder mean.
        init_scale: (B, D) initial posterior-scale guess (mass matrix and chain dispersion).
        latent_dim: D when neither ``init_loc`` nor ``decoder.encode`` gives it.
        trajectory_length: ``hmc`` only: mean integration time in whitened units (3.0: on a
            trained VAE it gave 4x the bulk ESS per second of 1.5).
        max_leapfrog: ``hmc`` only: cap on leapfrog steps per transition.
        target_accept: Target acceptance probability of step-size adaptation.
        max_tree_depth: ``nuts`` only.
        seed: Seed of this run's random numbers (None: a draw from torch's global generator).
        out_dir: If given, the record and the InferenceData are saved there.
        progress: Show Pyro's progress bar.

    Returns:
        An :class:`MCMCResult`.
    """
    kernel = choose(MCMCKernelName, kernel, "kernel")
    preconditioner = choose(Preconditioner, preconditioner, "preconditioner")
    if num_chains < 1 or num_samples < 1 or warmup_steps < 0:
        raise ValueError(
            f"num_chains={num_chains}, num_samples={num_samples}, warmup_steps={warmup_steps}: "
            "chains and samples must be >= 1 and warmup_steps >= 0"
        )
    if draws_per_chain is not None and draws_per_chain < 1:
        raise ValueError(f"draws_per_chain={draws_per_chain}: must be >= 1 (or None)")
    likelihood = resolve_likelihood(decoder)
    images = images.detach()
    num_images = images.shape[0]
    if init_loc is None and hasattr(decoder, "encode"):
        with torch.no_grad():
            init_loc, enc_scale = decoder.encode(images)
        init_scale = enc_scale if init_scale is None else init_scale
    if init_loc is None:
        if latent_dim is None:
            raise ValueError("latent_dim: needed when neither init_loc nor decoder.encode is given")
        init_loc = torch.zeros(num_images, latent_dim, dtype=images.dtype)
    init_loc = init_loc.detach()
    init_scale = torch.ones_like(init_loc) if init_scale is None else init_scale.detach()
    if init_loc.shape[0] != num_images:
        raise ValueError(
            f"init_loc: shape {tuple(init_loc.shape)} does not match {num_images} images"
        )
    gen = torch.Generator().manual_seed(
        int(torch.randint(0, 2**62, ()).item()) if seed is None else seed
    )
    per_chain = max(-(-num_samples // num_chains), draws_per_chain or 0)  # ceil
    noise = torch.randn((num_chains, *init_loc.shape), generator=gen, dtype=init_loc.dtype)
    noise[0] = 0.0
    init = init_loc + init_scale * noise  # (C, B, D)
    potential = standard_potential(likelihood, images)

    training = getattr(decoder, "training", None)
    if training:
        decoder.eval()
    t0 = time.perf_counter()
    # One potential evaluation with validation on (Pyro/torch check the likelihood's arguments
    # and that the images lie in its support); the thousands of evaluations that follow skip
    # those checks (measured: 3-5 % of a gradient evaluation of the paper-sized VAE).
    try:
        with torch.no_grad():
            potential(init_loc)
        with pyro.validation_enabled(False):
            options = {"trajectory_length": trajectory_length, "max_leapfrog": max_leapfrog,
                       "target_accept": target_accept}  # fmt: skip
            if kernel is MCMCKernelName.HMC and preconditioner is Preconditioner.LAPLACE:
                mode, chol = laplace_whitening(
                    potential, init_loc, mode_steps, newton_steps, num_starts, generator=gen
                )  # (B,D), (B,D,D)

                def to_z(u: Tensor) -> Tensor:  # (C, B, D) whitened -> latent
                    return mode + torch.einsum("bij,cbj->cbi", chol, u)

                u_init = noise  # chain 0 at the mode, the others at Laplace draws
                chains, stats = run_batched_hmc(
                    lambda u: potential(to_z(u)), u_init, torch.ones_like(init_loc), per_chain,
                    warmup_steps, gen, progress, **options,
                )  # fmt: skip
                chains = to_z(chains.flatten(0, 1)).reshape(chains.shape)  # (C, n, B, D)
            elif kernel is MCMCKernelName.HMC:
                chains, stats = run_batched_hmc(
                    potential,
                    init,
                    init_scale**2,
                    per_chain,
                    warmup_steps,
                    gen,
                    progress,
                    **options,
                )
            else:
                chains, stats = run_nuts(
                    potential, init, per_chain, warmup_steps, gen, progress,
                    target_accept=target_accept, max_tree_depth=max_tree_depth,
                )  # fmt: skip
    finally:
        if training:
            decoder.train()
    seconds = time.perf_counter() - t0
    config = {
        "kernel": kernel.value,
        "num_chains": num_chains,
        "num_samples": num_samples,
        "draws_per_chain": per_chain,
        "warmup_steps": warmup_steps,
        "target_accept": target_accept,
        "seed": seed,
    }
    if kernel is MCMCKernelName.HMC:
        config |= {"trajectory_length": trajectory_length, "max_leapfrog": max_leapfrog,
                   "preconditioner": preconditioner.value}  # fmt: skip
        if preconditioner is Preconditioner.LAPLACE:
            config |= {"mode_steps": mode_steps, "newton_steps": newton_steps,
                       "num_starts": num_starts}  # fmt: skip
    else:
        config |= {"max_tree_depth": max_tree_depth}
    result = _summarise(chains, stats, num_samples, seconds, config)
    if out_dir is not None:
        result.save(out_dir)
    return result


def _summarise(chains: Tensor, stats: dict[str, Tensor], num_samples: int, seconds: float,
               config: dict) -> MCMCResult:  # fmt: skip
    az = import_arviz()
    num_chains, per_chain, num_images, latent = chains.shape
    idata = az.from_dict(
        posterior={"z": chains.numpy()},
        sample_stats={
            "diverging": stats["diverging"].numpy().astype(bool),
            "acceptance_rate": stats["accept_prob"].numpy(),
            "step_size": stats["step_size"].numpy(),
        },
        dims={
            "z": ["image", "latent"],
            "diverging": ["image"],
            "acceptance_rate": ["image"],
            "step_size": ["image"],
        },
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r_hat = torch.as_tensor(az.rhat(idata, var_names=["z"])["z"].values)  # (B, D)
        ess = torch.as_tensor(az.ess(idata, var_names=["z"], method="bulk")["z"].values)
    keep = -(-num_samples // num_chains)  # draws kept per chain, evenly spaced (thinning)
    idx = torch.linspace(0, per_chain - 1, keep).round().long()
    kept = chains[:, idx]  # (C, keep, B, D)
    flat = kept.permute(2, 1, 0, 3).reshape(num_images, keep * num_chains, latent)
    return MCMCResult(
        samples=flat[:, :num_samples].contiguous(),  # (B, N, D), chains interleaved
        chains=chains,
        r_hat=r_hat.nan_to_num(nan=math.inf).amax(-1).float(),
        ess=ess.amin(-1).float(),
        divergences=stats["diverging"].sum((0, 1)).long(),
        step_size=stats["step_size"].mean((0, 1)),
        accept_rate=stats["accept_prob"].mean((0, 1)),
        seconds=seconds,
        config=config,
        idata=idata,
    )
