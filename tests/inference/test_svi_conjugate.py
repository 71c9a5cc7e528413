"""SVI (MAP point mass) and BBB (mean-field Gaussian) against a Bayesian linear regression.

The tiny model is written here, but uses the families' own pieces: the weight site ``"w"``
outside the data plate with :class:`DiagNormalPrior`, the hand-written guides of
``models/families/guides.py``, the lean ``MeanField_ELBO`` and the ``fit_svi`` driver (minibatches
with ``N / B`` scaling, early-stopping bookkeeping).

Closed form (known noise sigma, prior N(0, s0^2 I)): precision ``L = I / s0^2 + X^T X / sigma^2``,
posterior mean ``mu = L^{-1} X^T y / sigma^2``. The MAP equals ``mu``; the optimal mean-field
Gaussian has mean ``mu`` and standard deviations ``1 / sqrt(diag L)``.
Tolerances (fixed seed): |mean - mu| < 0.2 posterior std; std within 15 %.
"""

from __future__ import annotations

import math

import pyro
import pyro.distributions as dist
import pytest
import torch
from torch import nn

from ppl_ood.inference.svi import TrainConfig, fit_svi
from ppl_ood.models.elbo import MeanField_ELBO
from ppl_ood.models.families.base import WEIGHT_SITE
from ppl_ood.models.families.distributions import DiagNormalPrior
from ppl_ood.models.families.guides import MeanFieldNormalGuide, PointMassGuide

N, D, SIGMA, S0 = 100, 3, 0.5, 1.0


def _data():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(N, D, generator=g)
    y = x @ torch.tensor([1.0, -0.5, 0.3]) + SIGMA * torch.randn(N, generator=g)
    prec = torch.eye(D) / S0**2 + x.T @ x / SIGMA**2
    cov = torch.linalg.inv(prec)
    mu = cov @ (x.T @ y) / SIGMA**2
    return x, y, mu, cov, prec


class _BLR(nn.Module):
    def __init__(self, guide: nn.Module) -> None:
        super().__init__()
        self.prior = DiagNormalPrior(torch.full((D,), S0))
        self.q = guide

    def model(self, x, y, num_data=None):
        w = pyro.sample(WEIGHT_SITE, self.prior)
        with pyro.plate("data", num_data, subsample=torch.arange(x.shape[0])):
            pyro.sample("y", dist.Normal(x @ w, SIGMA), obs=y)

    def guide(self, x, y, num_data=None):
        return self.q()


def _neg_elbo(m, x, y):
    """Exact negative ELBO (the validation loss): Gaussian expectations in closed form."""
    loc = m.q.loc.detach()
    s = m.q.scale() if hasattr(m.q, "scale") else torch.zeros(D)
    r = y - x @ loc
    ell = (-0.5 * r**2 / SIGMA**2 - math.log(SIGMA * math.sqrt(2 * math.pi))).sum()
    ell = ell - ((x**2) @ (s**2)).sum() / (2 * SIGMA**2)
    if hasattr(m.q, "scale"):
        kl = (torch.log(S0 / s) + (s**2 + loc**2) / (2 * S0**2) - 0.5).sum()
    else:
        kl = -m.prior.log_prob(loc)
    return float(kl - ell)


@pytest.mark.parametrize("kind", ["map", "bbb"])
def test_svi_matches_closed_form_posterior(kind):
    x, y, mu, cov, prec = _data()
    if kind == "bbb":
        guide = MeanFieldNormalGuide(torch.zeros(D), init_scale=0.1, pyro_name="blr")
    else:
        guide = PointMassGuide(torch.zeros(D), pyro_name="blr")
    m = _BLR(guide)
    cfg = TrainConfig(epochs=150, batch_size=25, lr=0.02, patience=None, progress=False)
    rec = fit_svi(
        m, m.model, m.guide, MeanField_ELBO(), (x, y), lambda: _neg_elbo(m, x, y), cfg, kind="blr"
    )
    assert rec.epochs_run == 150 and len(rec.val_losses) == 150
    post_std = cov.diag().sqrt()
    err = (m.q.loc.detach() - mu) / post_std
    assert err.abs().max() < 0.2, err
    if kind == "bbb":
        ratio = m.q.scale() / prec.diag().rsqrt()
        assert (ratio - 1).abs().max() < 0.15, ratio
