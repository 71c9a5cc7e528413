"""Every registered family and encoder posterior passes the contract kit (ppl_ood.testing).

Parametrised over the registries: a part is tested by being registered .
"""

from __future__ import annotations

import pytest

from ppl_ood.registry import ENCODERS, FAMILIES
from ppl_ood.testing import LinearGaussianDecoder, check_encoder, check_family

#: Options that keep the checks small (and BBB's draws visibly apart).
FAMILY_OPTIONS = {"bootstrap": {"num_members": 2}, "bbb": {"init_scale": 0.05}}
ENCODER_OPTIONS = {"mcmc": {"warmup_steps": 20, "num_chains": 2, "mode_steps": 20}}
#: Encoders that draw their own z, checked against the linear-Gaussian closed form (slow: in CI
#: the HMC kernel meets the same closed form in tests/inference/test_mcmc_conjugate.py).
CLOSED_FORM = {"mcmc": {"warmup_steps": 100, "num_chains": 2, "mode_steps": 50}}


@pytest.mark.parametrize("name", FAMILIES.names())
def test_family_contract(name):
    out = check_family(name, **FAMILY_OPTIONS.get(name, {}))
    assert out["name"] == name


@pytest.mark.parametrize("name", ENCODERS.names())
def test_encoder_contract(name):
    out = check_encoder(name, **ENCODER_OPTIONS.get(name, {}))
    assert out["name"] == name


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CLOSED_FORM))
def test_encoder_contract_closed_form(name):
    out = check_encoder(name, closed_form=True, closed_form_samples=400, **CLOSED_FORM[name])
    assert out["mean_error"] < 0.15 and out["std_error"] < 0.15


def test_the_kit_fails_a_broken_family():
    from ppl_ood.models.families import ConcreteDropoutFamily
    from ppl_ood.registry import register_family

    class ClaimsPoint(ConcreteDropoutFamily):
        """Claims to be a point estimate, but its dropout masks make every draw differ."""

        stochastic = False

    register_family("claims_point_for_test", ClaimsPoint)
    try:
        with pytest.raises(AssertionError, match="says not stochastic, but its draws differ"):
            check_family("claims_point_for_test")
    finally:
        FAMILIES.unregister("claims_point_for_test")


def test_closed_form_decoder_is_right():
    import torch

    dec = LinearGaussianDecoder(latent=2, obs=3, noise=0.5)
    x = torch.randn(4, 3)
    mean, cov = dec.posterior(x)
    # brute force on a grid: the posterior mean of z_0 for image 0
    g = torch.linspace(-6, 6, 401)
    z = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)  # (G, 2)
    logp = dec.likelihood(z).log_prob(x[0]) - 0.5 * (z**2).sum(-1)
    w = torch.softmax(logp, 0)
    assert torch.allclose((w[:, None] * z).sum(0), mean[0], atol=1e-3)
    assert torch.allclose(((w[:, None] * (z - mean[0]) ** 2).sum(0)), cov.diagonal(), atol=1e-3)
