"""The SMC encoder posterior: exact answers where they are known, and its registry entry.

Tolerances are stated with each test; every run is seeded, so a failure is deterministic.
"""

from __future__ import annotations

import math

import pyro.distributions as dist
import pytest
import torch

from ppl_ood.inference.encoders import get_encoder
from ppl_ood.inference.mcmc import mcmc_encoder_posterior
from ppl_ood.inference.smc import smc_encoder_posterior, smc_r_hat, systematic_resample

D, P, B, SIGMA = 4, 20, 3, 0.5


@pytest.fixture(scope="module")
def linear_gaussian():
    """x = W z + noise, z ~ N(0, I): the posterior and the evidence in closed form."""
    g = torch.Generator().manual_seed(0)
    w = torch.randn(P, D, generator=g)
    x = torch.randn(B, P, generator=g)

    def likelihood(z):  # (..., B, D) -> batch (..., B), event (P,)
        return dist.Normal(z @ w.T, SIGMA).to_event(1)

    cov = torch.linalg.inv(torch.eye(D) + w.T @ w / SIGMA**2)
    mean = (cov @ w.T @ x.T / SIGMA**2).T  # (B, D)
    marginal = dist.MultivariateNormal(torch.zeros(P), w @ w.T + SIGMA**2 * torch.eye(P))
    return likelihood, x, mean, cov, marginal.log_prob(x)


@pytest.mark.parametrize(
    "reference,extra",
    [
        ("laplace", {"init_loc": torch.zeros(B, D)}),
        ("prior", {"latent_dim": D}),
        # a poor q: offset by about 4 posterior sds and 3x too narrow
        ("encoder", {"init_loc": None, "init_scale": torch.full((B, D), 0.04)}),
    ],
)
def test_linear_gaussian_posterior_and_evidence(linear_gaussian, reference, extra):
    likelihood, x, mean, cov, log_evidence = linear_gaussian
    if reference == "encoder":
        extra = dict(extra, init_loc=mean + 0.5)
    res = smc_encoder_posterior(
        likelihood, x, num_samples=2000, reference=reference, seed=1, **extra
    )
    sd = cov.diagonal().sqrt()  # 0.09-0.14
    # Monte Carlo error of a mean of 2000 correlated draws: well under 0.1 posterior sds
    assert ((res.samples.mean(1) - mean).abs() / sd).max() < 0.15
    assert ((res.samples.std(1) / sd) - 1).abs().max() < 0.1
    emp = torch.stack([torch.cov(res.samples[b].T) for b in range(B)])
    assert (emp - cov).abs().max() < 0.15 * cov.diagonal().max()
    # log Z is unbiased in Z; with 2000 particles and ESS 0.5 per step its standard error is
    # about 0.1 nat (measured errors 0.01-0.19 over the three references)
    assert (res.log_evidence - log_evidence).abs().max() < 0.3
    assert (res.num_temperatures >= 1).all() and (res.ess_min > 0).all()
    assert ((res.accept_rate > 0.3) & (res.accept_rate < 0.95)).all()


def _two_modes(x: float = 2.0, sigma: float = 0.3):
    """y = |z_0| + noise (D = 2, 5 observations): modes at z_0 = +-x of equal mass."""
    obs = torch.full((1, 5), x)

    def likelihood(z):
        loc = z[..., :1].abs().expand(*z.shape[:-1], 5)
        return dist.Normal(loc, sigma).to_event(1)

    grid = torch.linspace(-6, 6, 24001)
    dz = float(grid[1] - grid[0])
    log_pz = dist.Normal(0.0, 1.0).log_prob(grid)
    log_lik = dist.Normal(grid.abs()[:, None], sigma).log_prob(obs[0]).sum(-1)
    log_evidence = torch.logsumexp(log_pz + log_lik, 0) + math.log(dz)  # z_1 integrates to 1
    return likelihood, obs, float(log_evidence)


def test_two_modes_both_found_where_one_chain_stays():
    likelihood, obs, log_evidence = _two_modes()
    res = smc_encoder_posterior(
        likelihood, obs, num_samples=2000, reference="prior", latent_dim=2, seed=0
    )
    share = float((res.samples[0, :, 0] > 0).float().mean())
    # equal masses: 0.5; the tempering keeps both modes within a few percent
    assert abs(share - 0.5) < 0.1
    assert abs(float(res.log_evidence[0]) - log_evidence) < 0.15
    assert abs(float(res.samples[0, :, 0].abs().mean()) - 2.0) < 0.1
    # one HMC chain started in a mode never crosses to the other (the failure SMC avoids)
    hmc = mcmc_encoder_posterior(
        likelihood, obs, num_samples=400, num_chains=1, warmup_steps=100,
        init_loc=torch.tensor([[2.0, 0.0]]), preconditioner="diag", seed=0,
    )  # fmt: skip
    assert float((hmc.samples[0, :, 0] > 0).float().mean()) in (0.0, 1.0)


def test_matches_a_long_nuts_run_on_a_small_decoder():
    """A small nonlinear decoder: SMC's moments within 0.15 posterior sds of 4 NUTS chains'."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 8))
    for p in net.parameters():
        p.requires_grad_(False)
    x = net(torch.tensor([[0.7, -0.4]])) + 0.2 * torch.randn(1, 8)

    def likelihood(z):
        return dist.Normal(net(z), 0.2).to_event(1)

    smc = smc_encoder_posterior(likelihood, x, num_samples=2000, init_loc=torch.zeros(1, 2), seed=0)
    nuts = mcmc_encoder_posterior(
        likelihood, x, num_samples=2000, num_chains=4, warmup_steps=300, kernel="nuts",
        init_loc=torch.zeros(1, 2), seed=0,
    )  # fmt: skip
    assert nuts.r_hat_max < 1.05
    sd = nuts.samples[0].std(0)
    assert ((smc.samples[0].mean(0) - nuts.samples[0].mean(0)).abs() / sd).max() < 0.15
    assert ((smc.samples[0].std(0) / sd) - 1).abs().max() < 0.15


def test_r_hat_separates_agreeing_and_disagreeing_runs():
    g = torch.Generator().manual_seed(0)
    same = torch.randn(4, 5, 200, 3, generator=g)
    assert smc_r_hat(same).max() < 1.05
    apart = same.clone()
    apart[0] += 3.0  # one run in another place
    assert (smc_r_hat(apart) > 1.2).all()
    with pytest.raises(ValueError, match="at least 2"):
        smc_r_hat(same[:1])


def test_systematic_resampling_keeps_the_weights():
    log_w = torch.log(torch.tensor([[0.1], [0.2], [0.3], [0.4]]).expand(4, 1000).contiguous())
    idx = systematic_resample(log_w.repeat(250, 1), torch.Generator().manual_seed(0))
    counts = torch.stack([(idx == k).float().mean(0) for k in range(1000)], 0)
    assert idx.shape == (1000, 1000)
    # systematic resampling: each particle's count is floor or ceil of N * w
    assert counts.max() <= 0.4 / 250 + 1 / 1000 + 1e-9


def test_options_are_checked():
    with pytest.raises(ValueError, match="ess_target"):
        smc_encoder_posterior(lambda z: None, torch.zeros(1, 3), ess_target=1.5, latent_dim=2)
    with pytest.raises(ValueError, match="num_particles"):
        smc_encoder_posterior(
            lambda z: None, torch.zeros(1, 3), num_samples=10, num_particles=5, latent_dim=2
        )
    with pytest.raises(ValueError, match="init_loc"):
        smc_encoder_posterior(lambda z: None, torch.zeros(1, 3))
    with pytest.raises(ValueError, match="reference"):
        smc_encoder_posterior(lambda z: None, torch.zeros(1, 3), reference="nope")
    with pytest.raises(ValueError, match="unknown option"):
        get_encoder("smc", bogus=1)
    with pytest.raises(ValueError, match="num_samples"):
        get_encoder("smc", num_samples=3)


def test_encoder_cache_is_reused_and_a_bad_file_replaced(tmp_path, monkeypatch):
    from ppl_ood.models.vae import VAE

    torch.manual_seed(0)
    vae = VAE(latent_dim=4, channels=(4, 8, 8)).eval()
    images = torch.rand(3, 3, 36, 64)
    enc = get_encoder("smc", cache_dir=tmp_path, mode_steps=5, num_particles=8)
    first = enc.draw(vae, images, 4, seed=0)
    (cached,) = tmp_path.glob("smc-*.safetensors")
    assert first.z.shape == (4, 3, 4) and set(first.diagnostics) >= {"log_evidence", "ess_min"}

    import ppl_ood.inference.smc as smc_module

    def refuse(*a, **k):
        raise AssertionError("the cached draws should have been read")

    reader = get_encoder("smc", cache_dir=tmp_path, mode_steps=5, num_particles=8)
    monkeypatch.setattr(smc_module, "smc_encoder_posterior", refuse)
    again = reader.draw(vae, images, 4, seed=0)
    assert torch.equal(again.z, first.z)
    monkeypatch.undo()
    cached.write_bytes(b"not a safetensors file")
    redone = get_encoder("smc", cache_dir=tmp_path, mode_steps=5, num_particles=8).draw(
        vae, images, 4, seed=0
    )
    assert torch.equal(redone.z, first.z)  # recomputed (same seed) and the file replaced
    assert cached.read_bytes() != b"not a safetensors file"
    # another seed is another entry
    get_encoder("smc", cache_dir=tmp_path, mode_steps=5, num_particles=8).draw(vae, images, 4, 1)
    assert len(list(tmp_path.glob("smc-*.safetensors"))) == 2
