"""NUTS/HMC encoder posterior against the closed form of a linear-Gaussian decoder.

z ~ N(0, I_D), x* = W z + b + N(0, s^2 I_X): the posterior is Gaussian with
cov = (I + W^T W / s^2)^{-1} and mean = cov W^T (x* - b) / s^2.
"""

from __future__ import annotations

import json

import pytest
import torch
from torch.distributions import Independent, Normal

from ppl_ood.inference.mcmc import MCMCKernelName, MCMCResult, mcmc_encoder_posterior


class LinearGaussianDecoder:
    """p(x|z) = N(W z + b, s^2 I); batch shape z.shape[:-1], event shape (X,)."""

    def __init__(self, latent: int = 3, obs: int = 8, noise: float = 0.7, seed: int = 1):
        g = torch.Generator().manual_seed(seed)
        self.W = torch.randn(obs, latent, generator=g)  # (X, D)
        self.b = torch.randn(obs, generator=g)  # (X,)
        self.noise = noise

    def likelihood(self, z):
        return Independent(Normal(z @ self.W.T + self.b, self.noise), 1)

    def posterior(self, x):
        """Closed-form posterior mean (B, D) and covariance (D, D)."""
        prec = torch.eye(self.W.shape[1]) + self.W.T @ self.W / self.noise**2
        cov = torch.linalg.inv(prec)
        mean = (x - self.b) @ self.W @ cov / self.noise**2  # cov symmetric
        return mean, cov


@pytest.fixture
def problem():
    dec = LinearGaussianDecoder()
    g = torch.Generator().manual_seed(2)
    z_true = torch.randn(6, 3, generator=g)
    x = dec.likelihood(z_true).sample()  # (6, 8)
    mean, cov = dec.posterior(x)
    return dec, x, mean, cov


@pytest.mark.parametrize(
    "kernel,num_samples,num_images",
    [(MCMCKernelName.HMC, 2000, 6), (MCMCKernelName.NUTS, 600, 2)],
)
def test_mcmc_matches_analytic_posterior(problem, kernel, num_samples, num_images):
    dec, x, mean, cov = problem
    x, mean = x[:num_images], mean[:num_images]
    # start away from the mode with a wrong (overconfident) scale guess, like a real encoder
    res = mcmc_encoder_posterior(
        dec, x, num_samples=num_samples, warmup_steps=200, num_chains=2, kernel=kernel,
        init_loc=mean + 0.5, init_scale=torch.full_like(mean, 0.1), seed=0,
    )  # fmt: skip
    assert isinstance(res, MCMCResult)
    assert res.samples.shape == (num_images, num_samples, 3)
    std = cov.diagonal().sqrt()  # (D,)
    emp_mean = res.samples.mean(1)  # (B, D)
    emp_std = res.samples.std(1)  # (B, D)
    # tolerances: mean within 0.15 posterior std (MC error ~ 1/sqrt(ESS) ~ 0.03-0.06);
    # std within 12 % relative.
    assert ((emp_mean - mean).abs() / std).max() < 0.15
    assert ((emp_std / std) - 1).abs().max() < 0.12
    assert res.r_hat_max < 1.05
    assert int(res.divergences.sum()) == 0
    assert res.r_hat.shape == res.ess.shape == res.divergences.shape == (num_images,)


def test_mcmc_record_saves_json_and_netcdf(problem, tmp_path):
    dec, x, mean, cov = problem
    res = mcmc_encoder_posterior(
        dec, x[:2], num_samples=20, warmup_steps=20, num_chains=2, init_loc=mean[:2], seed=0,
        out_dir=tmp_path,
    )  # fmt: skip
    d = json.loads((tmp_path / "mcmc.json").read_text())
    assert d["num_images"] == 2 and "r_hat_max" in d and len(d["per_image"]["r_hat"]) == 2
    assert (tmp_path / "mcmc.nc").exists()
    assert res.idata.posterior["z"].shape == (2, 10, 2, 3)  # chain, draw, image, latent


def test_mcmc_thinning_keeps_num_samples_and_diagnoses_all_draws(problem):
    dec, x, mean, _ = problem
    res = mcmc_encoder_posterior(
        dec, x[:2], num_samples=20, warmup_steps=20, num_chains=4, draws_per_chain=15,
        init_loc=mean[:2], seed=0,
    )  # fmt: skip
    assert res.samples.shape == (2, 20, 3)  # (B, N, D): 5 evenly spaced draws of each chain
    assert res.chains.shape == (4, 15, 2, 3)  # (C, n, B, D): all draws, used by R-hat and ESS
    assert res.idata.posterior["z"].shape == (4, 15, 2, 3)
    assert torch.equal(res.samples[:, 0], res.chains[0, 0]) and res.config["draws_per_chain"] == 15
    assert torch.equal(res.samples[:, -1], res.chains[-1, -1])  # thinning reaches the last draw


def test_mcmc_public_names_importable_from_mcmc():
    from ppl_ood.inference import hmc, mcmc

    for name in ("BatchedHMC", "find_mode", "laplace_whitening", "Preconditioner"):
        assert hasattr(mcmc, name)
    assert mcmc.BatchedHMC is hmc.BatchedHMC


def test_mcmc_bad_arguments(problem):
    dec, x, mean, _ = problem
    with pytest.raises(ValueError, match="kernel: unknown name 'gibbs'"):
        mcmc_encoder_posterior(dec, x, kernel="gibbs", init_loc=mean)
    with pytest.raises(ValueError, match="latent_dim"):
        mcmc_encoder_posterior(dec.likelihood, x)
    with pytest.raises(ValueError, match="init_loc"):
        mcmc_encoder_posterior(dec, x, init_loc=mean[:2])
    with pytest.raises(ValueError, match="draws_per_chain=0: must be >= 1"):
        mcmc_encoder_posterior(dec, x, init_loc=mean, draws_per_chain=0)


def test_laplace_multi_start_finds_the_lower_of_two_modes():
    from ppl_ood.inference.mcmc import laplace_whitening

    def potential(z):  # (..., B, 1) -> (..., B): double well, lower mode near z = -1
        return (5.0 * (z * z - 1.0) ** 2 + 0.5 * z).sum(-1)

    z0 = torch.ones(3, 1)  # every image starts in the upper well
    gen = torch.Generator().manual_seed(0)
    one, _ = laplace_whitening(potential, z0, mode_steps=200, num_starts=1)
    best, chol = laplace_whitening(
        potential, z0, mode_steps=200, num_starts=16, start_scale=2.0, generator=gen
    )
    assert (one > 0.5).all() and (best < -0.5).all()  # a single start stays in its well
    assert chol.shape == (3, 1, 1)
