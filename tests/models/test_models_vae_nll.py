"""The VAE's importance-sampled NLL: tightens with K and is exact on a linear-Gaussian toy."""

from __future__ import annotations

import math

import pyro.distributions as dist
import torch

from ppl_ood.models.vae import VAE, importance_nll


def test_nll_tightens_as_k_grows_and_bounds_the_elbo():
    torch.manual_seed(0)
    vae = VAE()
    x = torch.round(torch.rand(4, 3, 36, 64) * 255) / 255
    torch.manual_seed(1)
    k1 = torch.stack([vae.nll(x, num_samples=1) for _ in range(20)]).mean(0)  # negative ELBO
    torch.manual_seed(2)
    k64 = vae.nll(x, num_samples=64)
    assert (k64 <= k1).all()  # the K-sample bound is at least as tight as the ELBO
    # in nats per 8-bit image: above 0 and finite
    assert (k64 > 0).all() and torch.isfinite(k64).all()


def _toy(d=4, latent=2, sigma=0.3):
    g = torch.Generator().manual_seed(0)
    w = torch.randn(d, latent, generator=g)
    b = torch.randn(d, generator=g)
    cov = w @ w.T + sigma**2 * torch.eye(d)  # p(x) = N(b, W W^T + sigma^2 I)
    post_prec = torch.eye(latent) + w.T @ w / sigma**2
    post_cov = torch.linalg.inv(post_prec)

    def likelihood(z):  # (K, B, L) -> batch (K, B), event (d,)
        return dist.Normal(z @ w.T + b, sigma).to_event(1)

    def exact_encoder(x, inflate=1.0):
        loc = (x - b) @ w / sigma**2 @ post_cov  # (B, L) posterior mean
        scale = post_cov.diag().sqrt().expand_as(loc) * inflate
        return loc, scale

    def log_px(x):
        return dist.MultivariateNormal(b, cov).log_prob(x)

    return likelihood, exact_encoder, log_px, d


def test_nll_matches_analytic_linear_gaussian():
    likelihood, encoder, log_px, d = _toy()
    x = torch.randn(5, d) * 1.5
    truth = -log_px(x)
    # diagonal proposal at the posterior mean (the toy's posterior is correlated, so it is not
    # exact): the estimate converges to -log p(x) as K grows; stated tolerance 0.02 nats
    torch.manual_seed(0)
    close = importance_nll(encoder, likelihood, x, num_samples=20000)
    torch.testing.assert_close(close, truth, atol=0.02, rtol=0)
    # a poor (2x too wide) proposal: the negative ELBO (K = 1, averaged) is a clear upper bound
    # and the bound tightens monotonically with K towards the truth (tolerance 0.05 nats)
    wide = lambda v: encoder(v, inflate=2.0)  # noqa: E731
    torch.manual_seed(1)
    reps = x.repeat(300, 1)  # 300 independent estimates per point, averaged
    mean_est = {
        k: importance_nll(wide, likelihood, reps, num_samples=k).view(300, 5).mean(0)
        for k in (1, 10, 100)
    }
    est = {20000: importance_nll(wide, likelihood, x, num_samples=20000)}
    assert (mean_est[1] > truth + 0.5).all()  # the negative ELBO (K = 1) is a clear upper bound
    assert (mean_est[1] > mean_est[10]).all() and (mean_est[10] > mean_est[100]).all()
    assert (mean_est[100] > truth - 0.02).all()
    torch.testing.assert_close(est[20000], truth, atol=0.05, rtol=0)
    assert math.isfinite(float(est[20000].sum()))
