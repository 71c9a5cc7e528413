r"""Batched HMC for the encoder posterior: the kernel, its potential and the Laplace whitening.

The target per image is :math:`U(z) = \tfrac12 \lVert z \rVert^2 - \log p_\theta(x^* \mid z)`
(the prior :math:`\mathcal N(0, I)` times the decoder's pixel likelihood, paper section III).
The B posteriors of a batch are independent, so the joint target over (C chains, B images) is a
product and every chain of every image takes its own step size and its own accept/reject decision
while one batched decoder pass evaluates all gradients. :class:`BatchedHMC` is a
:class:`pyro.infer.mcmc.MCMCKernel`, run under :class:`pyro.infer.MCMC`;
:func:`laplace_whitening` gives the per-image dense preconditioner (mode and Cholesky factor of
the Laplace covariance). The public entry point is
:func:`ppl_ood.inference.mcmc.mcmc_encoder_posterior`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from pyro.infer import MCMC
from pyro.infer.mcmc import NUTS
from pyro.infer.mcmc.mcmc_kernel import MCMCKernel
from torch import Tensor

__all__ = [
    "BatchedHMC",
    "find_mode",
    "laplace_whitening",
    "run_batched_hmc",
    "run_nuts",
    "standard_potential",
]


def standard_potential(
    likelihood: Callable[[Tensor], Any], images: Tensor
) -> Callable[[Tensor], Tensor]:
    """``U(z) = |z|^2 / 2 - log p(x*|z)`` per (chain, image): (..., B, D) -> (..., B)."""

    def potential(z: Tensor) -> Tensor:
        return 0.5 * (z * z).sum(-1) - likelihood(z).log_prob(images)

    return potential


def _value_and_grad(potential: Callable[[Tensor], Tensor], z: Tensor) -> tuple[Tensor, Tensor]:
    """U and dU/dz, both without a graph; only the path to ``z`` is differentiated."""
    with torch.enable_grad():
        z = z.detach().requires_grad_(True)
        u = potential(z)  # (C, B)
        (g,) = torch.autograd.grad(u.sum(), z)
    return u.detach(), g.detach()


def _hessian(potential: Callable[[Tensor], Tensor], z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """U (B,), dU/dz (B, D) and the Hessian (B, D, D) by double backward (D extra passes)."""
    with torch.enable_grad():
        z = z.detach().requires_grad_(True)
        u = potential(z)  # (B,)
        (g,) = torch.autograd.grad(u.sum(), z, create_graph=True)  # (B, D)
        cols = [
            torch.autograd.grad(g[..., d].sum(), z, retain_graph=d < z.shape[-1] - 1)[0]
            for d in range(z.shape[-1])
        ]
    h = torch.stack(cols, -1)  # (B, D, D); images are independent, so blocks are exact
    return u.detach(), g.detach(), 0.5 * (h + h.transpose(-1, -2)).detach()


def _floor_eigenvalues(h: Tensor, floor: float = 1.0) -> Tensor:
    """Symmetric (B, D, D) with eigenvalues raised to ``floor`` (positive definite)."""
    evals, evecs = torch.linalg.eigh(h)
    return evecs @ torch.diag_embed(evals.clamp(min=floor)) @ evecs.transpose(-1, -2)


def find_mode(
    potential: Callable[[Tensor], Tensor], z0: Tensor, steps: int = 300, lr: float = 0.05
) -> Tensor:
    """Adam with a cosine schedule on ``U`` from ``z0``; (B, D) -> (B, D).

    Adam is elementwise, so the images of a batch do not interact (the sum of independent
    potentials is minimised coordinate block by block).
    """
    z = z0.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([z], lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, steps))
    with torch.enable_grad():
        for _ in range(steps):
            opt.zero_grad()
            # Gradient w.r.t. z only: never leave .grad on the decoder's parameters.
            (z.grad,) = torch.autograd.grad(potential(z).sum(), z)
            opt.step()
            sched.step()
    return z.detach()


def laplace_whitening(
    potential: Callable[[Tensor], Tensor],
    z0: Tensor,
    mode_steps: int = 300,
    newton_steps: int = 2,
    num_starts: int = 1,
    start_scale: float = 1.0,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    r"""Mode and Cholesky factor of the Laplace covariance, per image.

    :func:`find_mode` from ``z0`` and from ``num_starts - 1`` draws of
    :math:`\mathcal N(z_0, \text{start\_scale}^2 I)` (all starts in one batch), keeping per
    image the end point of lowest U (measured on a trained VAE, single starts end in local
    modes up to about 20 nats above the best one), then saddle-free Newton steps (Hessian
    eigenvalues replaced by their absolute values, floored at 1; per-image backtracking until U
    decreases), then the Hessian at the final point with its eigenvalues floored at 1.

    Args:
        potential: ``U``, (B, D) -> (B,).
        z0: (B, D) start (the encoder mean).
        mode_steps: Adam steps of the mode search.
        newton_steps: Newton refinements after it.
        num_starts: Starts of the mode search per image (the first at ``z0``).
        start_scale: Spread of the other starts around ``z0`` (prior units).
        generator: Random source of the starts.

    Returns:
        ``(mode (B, D), chol (B, D, D))`` with ``chol @ chol.T`` the Laplace covariance.
    """
    noise = torch.randn(
        (num_starts, *z0.shape), generator=generator, dtype=z0.dtype, device=z0.device
    )
    noise[0] = 0.0
    ends = find_mode(potential, z0 + start_scale * noise, mode_steps)  # (K, B, D)
    with torch.no_grad():
        best = potential(ends).argmin(0)  # (B,)
    z = ends[best, torch.arange(z0.shape[0])]  # (B, D)
    for _ in range(newton_steps):
        u, g, h = _hessian(potential, z)
        evals, evecs = torch.linalg.eigh(h)
        h_abs = evecs @ torch.diag_embed(evals.abs().clamp(min=1.0)) @ evecs.transpose(-1, -2)
        step = torch.linalg.solve(h_abs, g.unsqueeze(-1)).squeeze(-1)  # (B, D)
        t = torch.ones(z.shape[:-1], dtype=z.dtype, device=z.device)
        with torch.no_grad():
            for _ in range(10):
                z_try = z - t.unsqueeze(-1) * step
                ok = potential(z_try) < u  # (B,)
                if bool(ok.all()):
                    break
                t = torch.where(ok, t, 0.5 * t)
        z = torch.where(ok.unsqueeze(-1), z_try, z)
    _, _, h = _hessian(potential, z)
    cov = torch.linalg.inv(_floor_eigenvalues(h))
    return z, torch.linalg.cholesky(0.5 * (cov + cov.transpose(-1, -2)))


class BatchedHMC(MCMCKernel):
    """HMC with C vectorised chains for each of B independent posteriors over z (D,).

    Args:
        potential: ``U(z)``, (C, B, D) -> (C, B); the B*C targets must be independent.
        init: (C, B, D) starting points.
        inv_mass: (B, D) initial diagonal inverse mass matrix (posterior variance guess).
        trajectory_length: Integration time in mass-whitened units (about 1.5 posterior stds).
        max_leapfrog: Cap on leapfrog steps per transition.
        target_accept: Dual-averaging target of the mean acceptance probability.
        step_jitter: Relative uniform jitter of the step size per transition.
        length_jitter: Relative uniform jitter of the integration time per transition and chain
            (0.5: uniform in [0.5, 1.5] x ``trajectory_length``; breaks resonances).
        generator: Random source for momenta, jitter and accept decisions.
    """

    def __init__(
        self,
        potential: Callable[[Tensor], Tensor],
        init: Tensor,
        inv_mass: Tensor,
        trajectory_length: float = 3.0,
        max_leapfrog: int = 32,
        target_accept: float = 0.8,
        step_jitter: float = 0.2,
        length_jitter: float = 0.5,
        generator: torch.Generator | None = None,
    ):
        self.potential = potential
        self._init = init.detach().clone()
        self.inv_mass = inv_mass.detach().clone()  # (B, D)
        self.trajectory_length = trajectory_length
        self.max_leapfrog = max_leapfrog
        self.target_accept = target_accept
        self.step_jitter = step_jitter
        self.length_jitter = length_jitter
        self.generator = generator
        self.transforms: dict = {}  # z is unconstrained; read by pyro.infer.MCMC
        self.stats: dict[str, list[Tensor]] = {}

    # -- pyro.infer.mcmc.MCMCKernel interface -------------------------------------------------
    @property
    def initial_params(self) -> dict[str, Tensor]:
        """The starting point ``{"z": (C, B, D)}``."""
        return {"z": self._init}

    @initial_params.setter
    def initial_params(self, params: dict[str, Tensor]) -> None:
        self._init = params["z"].detach().clone()

    def setup(self, warmup_steps: int, *args: Any, **kwargs: Any) -> None:
        """Reset counters, plan the adaptation windows and find a first step size."""
        self.warmup_steps = warmup_steps
        self._t = 0
        self.stats = {"accept_prob": [], "diverging": [], "step_size": [], "num_steps": []}
        w = warmup_steps
        # Stan-like windows: fast step-size phase, two mass windows (1:2), final step-size phase.
        start, end = int(0.15 * w), int(0.75 * w)
        mid = start + (end - start) // 3
        self._window_ends = {mid, end} if w >= 20 else set()
        self._window_start = start
        self._window: list[Tensor] = []
        self._u, self._grad = _value_and_grad(self.potential, self._init)
        self.step_size = self._find_step_size(self._init)  # (C, B)
        self._reset_dual_averaging()

    def sample(self, params: dict[str, Tensor]) -> dict[str, Tensor]:
        """One HMC transition of every chain; adapts while ``t < warmup_steps``."""
        z = params["z"]
        if self._u.shape != z.shape[:-1]:  # params changed outside the kernel
            self._u, self._grad = _value_and_grad(self.potential, z)
        warm = self._t < self.warmup_steps
        eps = self.step_size  # (C, B)
        if self.step_jitter > 0:
            jit = torch.rand(eps.shape, generator=self.generator, dtype=z.dtype)
            eps = eps * (1.0 + self.step_jitter * (2.0 * jit - 1.0))
        length = self.trajectory_length
        if self.length_jitter > 0:  # random integration time per chain: no resonances
            r = torch.rand(eps.shape, generator=self.generator, dtype=z.dtype)
            length = length * (1.0 + self.length_jitter * (2.0 * r - 1.0))
        n_steps = torch.ceil(length / eps).clamp(1, self.max_leapfrog)  # (C, B)
        z_new, u_new, g_new, log_ratio = self._trajectory(z, eps, n_steps)
        diverging = ~torch.isfinite(log_ratio) | (log_ratio < -1000.0)  # (C, B)
        log_ratio = torch.where(diverging, torch.full_like(log_ratio, -math.inf), log_ratio)
        accept_prob = log_ratio.clamp(max=0.0).exp()  # (C, B)
        u01 = torch.rand(accept_prob.shape, generator=self.generator, dtype=z.dtype)
        accept = u01 < accept_prob  # (C, B)
        z = torch.where(accept.unsqueeze(-1), z_new, z)
        self._u = torch.where(accept, u_new, self._u)
        self._grad = torch.where(accept.unsqueeze(-1), g_new, self._grad)
        if warm:
            self._adapt(accept_prob, z)
        else:
            for key, val in (
                ("accept_prob", accept_prob),
                ("diverging", diverging),
                ("step_size", self.step_size),
                ("num_steps", n_steps),
            ):
                self.stats[key].append(val.clone())
        self._t += 1
        if self._t == self.warmup_steps:
            self.step_size = self._log_eps_bar.exp()
        return {"z": z}

    def logging(self) -> dict[str, float]:
        """Median step size and mean acceptance of the last transition (for the progress bar)."""
        return {"step size": float(self.step_size.median()), "t": self._t}

    def diagnostics(self) -> dict[str, Any]:
        """Divergences and acceptance rate over the kept samples (all chains, all images)."""
        if not self.stats.get("diverging"):
            return {"divergences": 0, "acceptance rate": float("nan")}
        return {
            "divergences": int(torch.stack(self.stats["diverging"]).sum()),
            "acceptance rate": float(torch.stack(self.stats["accept_prob"]).mean()),
        }

    # -- internals ------------------------------------------------------------------------------
    def _kinetic(self, p: Tensor) -> Tensor:
        return 0.5 * (p * p * self.inv_mass).sum(-1)  # (C, B)

    def _momentum(self, like: Tensor) -> Tensor:
        noise = torch.randn(like.shape, generator=self.generator, dtype=like.dtype)
        return noise / self.inv_mass.sqrt()  # p ~ N(0, M), (C, B, D)

    def _trajectory(
        self, z: Tensor, eps: Tensor, n_steps: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Leapfrog each chain for its own ``n_steps`` (a zero step once done is the identity)."""
        p = self._momentum(z)
        h0 = self._u + self._kinetic(p)  # (C, B)
        g, u = self._grad, self._u
        for k in range(int(n_steps.max())):
            e = (eps * (k < n_steps)).unsqueeze(-1)  # (C, B, 1)
            p = p - 0.5 * e * g
            z = z + e * self.inv_mass * p
            u, g = _value_and_grad(self.potential, z)
            p = p - 0.5 * e * g
        log_ratio = h0 - (u + self._kinetic(p))  # (C, B); nan/inf -> divergence
        return z, u, g, log_ratio

    def _find_step_size(self, z: Tensor, eps0: float = 0.5, iters: int = 12) -> Tensor:
        """Per chain: halve or double a one-step leapfrog until acceptance crosses 0.5."""
        eps = torch.full(z.shape[:-1], eps0, dtype=z.dtype)
        direction = None
        done = torch.zeros_like(eps, dtype=torch.bool)
        for _ in range(iters):
            _, _, _, log_ratio = self._trajectory(z, eps, torch.ones_like(eps))
            good = torch.nan_to_num(log_ratio, nan=-math.inf) > math.log(0.5)
            if direction is None:
                direction = torch.where(good, 2.0, 0.5)
            crossed = torch.where(direction > 1, ~good, good)
            done = done | crossed
            if bool(done.all()):
                break
            eps = torch.where(done, eps, eps * direction)
        # a chain that doubled past 0.5 steps back once
        return torch.where(direction > 1, eps / 2, eps).clamp(1e-4, 10.0)

    def _reset_dual_averaging(self) -> None:
        self._mu = (10.0 * self.step_size).log()
        self._h_bar = torch.zeros_like(self.step_size)
        self._log_eps_bar = self.step_size.log()
        self._m = 0

    def _adapt(self, accept_prob: Tensor, z: Tensor) -> None:
        gamma, t0, kappa = 0.05, 10.0, 0.75
        self._m += 1
        m = self._m
        w = 1.0 / (m + t0)
        self._h_bar = (1 - w) * self._h_bar + w * (self.target_accept - accept_prob)
        log_eps = self._mu - math.sqrt(m) / gamma * self._h_bar
        eta = m**-kappa
        self._log_eps_bar = eta * log_eps + (1 - eta) * self._log_eps_bar
        self.step_size = log_eps.exp()
        if self._t >= self._window_start and self._window_ends:
            self._window.append(z.detach().clone())
        if self._t + 1 in self._window_ends and len(self._window) >= 5:
            draws = torch.cat(self._window, 0)  # (n * C, B, D), pooled over chains
            n = draws.shape[0]
            var = draws.var(0)  # (B, D)
            self.inv_mass = (n / (n + 5.0)) * var + 1e-3 * (5.0 / (n + 5.0))
            self._window = []
            self.step_size = self._find_step_size(z)
            self._reset_dual_averaging()


def run_batched_hmc(
    potential: Callable[[Tensor], Tensor],
    init: Tensor,
    inv_mass: Tensor,
    per_chain: int,
    warmup_steps: int,
    gen: torch.Generator,
    progress: bool,
    **options: Any,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Run :class:`BatchedHMC` under :class:`pyro.infer.MCMC`.

    Args:
        potential: ``U``, (C, B, D) -> (C, B).
        init: (C, B, D) starting points.
        inv_mass: (B, D) initial diagonal inverse mass matrix.
        per_chain: Draws kept per chain after warm-up.
        warmup_steps: Adaptation transitions per chain.
        gen: Random source of the kernel.
        progress: Show Pyro's progress bar.
        **options: Further :class:`BatchedHMC` arguments.

    Returns:
        ``(chains (C, n, B, D), stats)`` with each stat (C, n, B).
    """
    kern = BatchedHMC(potential, init, inv_mass, generator=gen, **options)
    mcmc = MCMC(
        kern, num_samples=per_chain, warmup_steps=warmup_steps, disable_progbar=not progress
    )
    mcmc.run()
    chains = mcmc.get_samples(group_by_chain=True)["z"][0]  # (n, C, B, D)
    chains = chains.permute(1, 0, 2, 3).contiguous()  # (C, n, B, D)
    stats = {k: torch.stack(v, 1).float() for k, v in kern.stats.items()}  # each (C, n, B)
    return chains, stats


def run_nuts(
    potential, init, per_chain, warmup_steps, gen, progress, **options
) -> tuple[Tensor, dict[str, Tensor]]:
    """Pyro NUTS on the joint potential of the batch, the C chains one after the other.

    One step size, tree and diagonal mass matrix over all B x D coordinates.

    Args and returns as :func:`run_batched_hmc` (``init`` (C, B, D)); ``options`` holds
    ``target_accept`` and ``max_tree_depth``.
    """
    import pyro

    draws, stats = [], {"accept_prob": [], "diverging": [], "step_size": []}
    for c in range(init.shape[0]):
        pyro.set_rng_seed(int(torch.randint(0, 2**31, (), generator=gen)))
        kern = NUTS(
            potential_fn=lambda p: potential(p["z"]).sum(),
            adapt_step_size=True,
            adapt_mass_matrix=True,
            full_mass=False,
            target_accept_prob=options["target_accept"],
            max_tree_depth=options["max_tree_depth"],
        )
        mcmc = MCMC(
            kern,
            num_samples=per_chain,
            warmup_steps=warmup_steps,
            initial_params={"z": init[c]},
            disable_progbar=not progress,
        )
        mcmc.run()
        draws.append(mcmc.get_samples()["z"])  # (n, B, D)
        diag = mcmc.diagnostics()
        div = torch.zeros(per_chain)
        idx = diag.get("divergences", {}).get("chain 0", [])
        if len(idx):
            div[torch.as_tensor(idx)] = 1.0
        num_images = init.shape[1]
        stats["diverging"].append(div[:, None].expand(per_chain, num_images))
        acc = float(diag.get("acceptance rate", {}).get("chain 0", float("nan")))
        stats["accept_prob"].append(torch.full((per_chain, num_images), acc))
        stats["step_size"].append(torch.full((per_chain, num_images), float(kern.step_size)))
    chains = torch.stack(draws, 0)  # (C, n, B, D)
    return chains, {k: torch.stack(v, 0) for k, v in stats.items()}
