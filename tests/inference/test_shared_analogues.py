"""Analogues drawn once per batch and read by every family (common random numbers)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ppl_ood.inference.batched import predict_families, predict_motions
from ppl_ood.inference.predictive import draw_analogues, posterior_predictive
from ppl_ood.models.families import get_family
from ppl_ood.models.vae import VAE

TINY_NET = {"channels": (4, 4, 4, 4), "feature_dim": 8, "embed_dim": 4, "hidden_dim": 8,
            "head_dim": 4}  # fmt: skip
S, N = 5, 7


def family(name: str):
    torch.manual_seed(1)
    opts = {"net_config": TINY_NET} | ({"num_members": 2} if name == "bootstrap" else {})
    return get_family(name, **opts).eval()


@pytest.fixture(scope="module")
def vae():
    torch.manual_seed(0)
    return VAE(latent_dim=4, channels=(4, 4, 4)).eval()


@pytest.fixture(scope="module")
def motions():
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (N, 3, 36, 64), generator=g).float() / 255
    return images, torch.rand(N, 16, generator=g) * 2 - 1


@pytest.mark.parametrize("decode", ["sample", "mean"])
def test_a_familys_predictions_do_not_depend_on_the_families_beside_it(vae, motions, decode):
    images, actions = motions
    names = ["deterministic", "bootstrap", "concrete_dropout", "bbb"]
    together, _ = predict_families(
        vae, {n: family(n) for n in names}, images, actions, num_samples=S, seed=3, batch=3,
        decode=decode,
    )  # fmt: skip
    for n in names:
        alone = predict_motions(
            vae, family(n), images, actions, num_samples=S, seed=3, batch=3, decode=decode
        )
        for key in ("ttc_mean", "ttc_std", "mean_probs"):
            np.testing.assert_array_equal(getattr(together[n], key), getattr(alone, key))
    # and a family with uncertainty still spreads (the analogues are not one image)
    assert together["bbb"].ttc_std.max() > 0


def test_shared_analogues_give_what_one_call_gives(vae, motions):
    """posterior_predictive on analogues drawn beforehand = the call that draws its own."""
    images, actions = motions
    fam = family("bbb")
    torch.manual_seed(0)
    w = fam.sample_weight_draws(S)
    own = posterior_predictive(vae, fam, images, actions, num_samples=S, seed=4, weight_draws=w)
    shared = draw_analogues(vae, images, num_samples=S, seed=4)
    given = posterior_predictive(
        vae, fam, images, actions, num_samples=S, seed=4, weight_draws=w, analogues=shared
    )
    assert torch.equal(own.probs, given.probs)
    assert shared.parts[0].x.shape == (S, N, 3, 36, 64)


def test_the_nll_from_the_analogues_is_the_iwae_estimate(vae, motions):
    """The NLL read off the predictors' draws estimates what VAE.nll estimates (same K)."""
    images, _ = motions
    k = 64
    shared = draw_analogues(vae, images, num_samples=k, seed=0, log_weights=True)
    torch.manual_seed(1)
    direct = vae.nll(images, num_samples=k)
    got = shared.nll(k)
    assert got.shape == (N,) and torch.isfinite(got).all()
    # two independent K=64 estimates of one -log p(x*) of ~2e4 nats: within 0.1 %
    assert float(((got - direct).abs() / direct.abs()).max()) < 1e-3
    # K of the S draws: the first K
    assert torch.allclose(
        shared.nll(1), -shared.log_weights[0].double().float(), rtol=1e-6, atol=1e-3
    )
    # the NLL alone (a group whose rows are all done): no family runs
    none, nll = predict_families(vae, {}, images, images.new_zeros(N, 16), num_samples=k,
                                 batch=3, nll_samples=k)  # fmt: skip
    assert none == {} and nll.shape == (N,) and np.isfinite(nll).all()


def test_bad_analogues_are_refused_by_name(vae, motions):
    images, actions = motions
    fam = family("deterministic")
    shared = draw_analogues(vae, images[:3], num_samples=S, seed=0)
    with pytest.raises(ValueError, match="analogues"):
        posterior_predictive(vae, fam, images, actions, num_samples=S, analogues=shared)
    with pytest.raises(ValueError, match="num_samples"):
        shared.nll(2)  # no log-weights drawn
    with_w = draw_analogues(vae, images, num_samples=S, seed=0, log_weights=True)
    with pytest.raises(ValueError, match="num_samples"):
        with_w.nll(S + 1)
    with pytest.raises(ValueError, match="log_weights"):
        draw_analogues(None, images, encoder="none", num_samples=S, log_weights=True)
    with pytest.raises(ValueError, match="families"):
        predict_families(vae, {}, images, actions, num_samples=S)
    with pytest.raises(ValueError, match="nll_samples"):
        predict_families(vae, {"d": fam}, images, actions, num_samples=S, nll_samples=2,
                         precision="bf16")  # fmt: skip
