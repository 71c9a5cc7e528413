"""Family-specific behaviour: ensembles as empirical posteriors, dropout, bbb, objectives."""

from __future__ import annotations

import math

import pyro
import pytest
import torch
import torch.nn.functional as F

from ppl_ood.models.elbo import MeanField_ELBO
from ppl_ood.models.families import FAMILIES, PROBS_SITE, WEIGHT_SITE, get_family


def _batch(b=4):
    return torch.rand(b, 3, 36, 64), torch.rand(b, 16) * 2 - 1, (torch.rand(b, 16) < 0.3).float()


def test_registry_covers_every_builtin_name():
    assert {"deterministic", "bootstrap", "concrete_dropout", "bbb"} <= set(FAMILIES.names())
    for name, cls in FAMILIES.items():
        assert cls.family_name == name
        assert cls.__doc__  # documented


def test_bootstrap_members_are_an_empirical_posterior():
    fam = get_family("bootstrap", num_members=3)
    with torch.no_grad():  # make the members clearly different
        fam.locs.add_(0.05 * torch.randn_like(fam.locs))
    x, a, _ = _batch()
    samples = {WEIGHT_SITE: fam.locs.detach().clone()}  # stacked member weights (K, P)
    pred = pyro.infer.Predictive(fam.model, posterior_samples=samples, return_sites=[PROBS_SITE])
    got = pred(x, a)[PROBS_SITE].reshape(3, 4, 16)
    for k in range(3):
        member = torch.sigmoid(fam.member(k).logits(fam.member(k).loc.detach(), x, a))
        assert torch.equal(got[k], member)  # exactly, not approximately
    cycled = fam.predict_probs(x, a, num_samples=7)
    for s in range(7):
        torch.testing.assert_close(cycled[s], got[s % 3], rtol=1e-5, atol=1e-6)


def test_bootstrap_resamples_are_seeded_and_distinct():
    fam = get_family("bootstrap", num_members=2, seed=3)
    again = get_family("bootstrap", num_members=2, seed=3)
    assert (fam.resample_indices(0, 50) == again.resample_indices(0, 50)).all()
    assert (fam.resample_indices(0, 50) != fam.resample_indices(1, 50)).any()
    assert not torch.equal(fam.locs[0], fam.locs[1])  # distinct initialisations
    plain = get_family("bootstrap", num_members=2, resample=False)
    assert (plain.resample_indices(1, 5) == range(5)).all()


def test_deterministic_loss_is_the_map_objective():
    fam = get_family("deterministic")
    x, a, y = _batch()
    n = 1000
    with pyro.validation_enabled(False):
        loss = pyro.infer.Trace_ELBO().loss(fam.model, fam.guide, x, a, y, num_data=n)
    w = fam.loc.detach()
    bce = F.binary_cross_entropy_with_logits(fam.logits(w, x, a), y, reduction="sum") * n / 4
    std = fam.prior_std
    neg_prior = (0.5 * (w / std) ** 2 + torch.log(std) + 0.5 * math.log(2 * math.pi)).sum()
    assert loss == pytest.approx(float(bce + neg_prior), rel=1e-5)


@pytest.mark.parametrize("prior", ["gaussian", "scale_mixture"])
def test_lean_mean_field_elbo_equals_pyro_trace_mean_field(prior):
    fam = get_family("bbb", prior=prior, init_scale=0.01)
    x, a, y = _batch()
    grads = []
    for elbo in (pyro.infer.TraceMeanField_ELBO(), MeanField_ELBO()):
        pyro.set_rng_seed(5)
        with pyro.validation_enabled(False):
            loss = elbo.differentiable_loss(fam.model, fam.guide, x, a, y, num_data=100)
        grads.append((loss.detach(), *torch.autograd.grad(loss, [fam.loc, fam.rho])))
    for g0, g1 in zip(*grads):
        torch.testing.assert_close(g0, g1)


def test_bbb_analytic_kl_has_low_variance():
    # with the analytic KL, the loss varies only through the likelihood term
    fam = get_family("bbb", init_scale=1e-3)
    x, a, y = _batch()
    with pyro.validation_enabled(False):
        losses = torch.tensor(
            [MeanField_ELBO().loss(fam.model, fam.guide, x, a, y, num_data=100) for _ in range(5)]
        )
    assert losses.std() / losses.mean().abs() < 1e-3


def test_concrete_dropout_rates_and_masks():
    fam = get_family("concrete_dropout", init_rate=0.2)
    torch.testing.assert_close(fam.rates(), torch.full((4,), 0.2))
    w = fam.sample_weight_draws(200)  # (S, P)
    # about 20 % of the fc layer's input columns are dropped in every sample
    off, size = fam._col_slices[0]
    width = fam.widths[0]
    cols = w[:, off : off + size].reshape(200, -1, width)[:, 0, :]  # (S, in) first row
    dropped = (cols == 0).float().mean()
    assert 0.15 < float(dropped) < 0.25
    x, a, y = _batch()
    # the rates receive gradients through the relaxed masks and the regulariser
    loss = pyro.infer.Trace_ELBO().differentiable_loss(fam.model, fam.guide, x, a, y, num_data=50)
    (g,) = torch.autograd.grad(loss, [fam.rate_logit])
    assert torch.isfinite(g).all() and (g != 0).all()
    with pytest.raises(NotImplementedError, match="no density"):
        from ppl_ood.models.families.concrete_dropout import MCDropoutWeights

        MCDropoutWeights(fam).log_prob(w[0])


def test_concrete_dropout_mask_path_equals_weight_path():
    fam = get_family("concrete_dropout", init_rate=0.3)
    x, a, _ = _batch()
    torch.manual_seed(3)
    fast = fam.predict_probs(x, a, num_samples=6)  # vmap over masks
    torch.manual_seed(3)
    w = fam.sample_weight_draws(6)  # the same masks as weight samples
    torch.testing.assert_close(fast, torch.sigmoid(fam.batched_logits(w, x, a)))


def test_stochastic_families_vary_and_deterministic_does_not():
    x, a, _ = _batch()
    for name in FAMILIES:
        opts = {"num_members": 2} if name == "bootstrap" else {}
        if name == "bbb":
            opts = {"init_scale": 0.05}
        p = get_family(name, **opts).predict_probs(x, a, num_samples=6)
        spread = float(p.std(0).max())
        if name == "deterministic":
            assert spread == 0.0
        else:
            assert spread > 0.0


@pytest.mark.parametrize(
    "name, options",
    [("deterministic", {}), ("bootstrap", {"num_members": 2}), ("concrete_dropout", {}),
     ("bbb", {}), ("bbb", {"prior": "scale_mixture"})],
)  # fmt: skip
def test_every_tensor_follows_the_family_when_it_moves(name, options):
    """``.to()`` moves the weight prior and every draw too (here a dtype; a device alike)."""
    from ppl_ood.models.families import get_family
    from ppl_ood.testing import TINY_NET

    fam = get_family(name, net_config=TINY_NET, **options).to(torch.float64)
    assert fam.weight_prior().sample().dtype == torch.float64
    assert fam.sample_weight_draws(3).dtype == torch.float64
    images, actions = torch.zeros(2, 3, 36, 64, dtype=torch.float64), torch.zeros(2, 16)
    probs = fam.predict_probs(images, actions.double(), num_samples=3)
    assert probs.dtype == torch.float64 and probs.shape[-2:] == (2, 16)
