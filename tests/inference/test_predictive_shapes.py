"""Shapes, dtypes and errors of the posterior predictive, for every family and encoder."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ppl_ood.inference.encoders import get_encoder
from ppl_ood.inference.predictive import PredictiveResult, images_from_uint8, posterior_predictive
from ppl_ood.models.families import FAMILIES, get_family
from ppl_ood.models.vae import VAE
from ppl_ood.registry import ENCODERS

TINY_NET = {"channels": (4, 4, 4, 4), "feature_dim": 8, "embed_dim": 4, "hidden_dim": 8,
            "head_dim": 4}  # fmt: skip
S, B, D = 6, 3, 4
#: Small options of the encoders that have some (the MCMC kernel at a few steps).
ENCODER_OPTIONS = {
    "mcmc": {"warmup_steps": 4, "num_chains": 2, "max_leapfrog": 4, "mode_steps": 10},
}


def tiny_family(name):
    opts = {"net_config": TINY_NET}
    if name == "bootstrap":
        opts["num_members"] = 3
    return get_family(name, **opts)


@pytest.fixture(scope="module")
def vae():
    torch.manual_seed(0)
    return VAE(latent_dim=D, channels=(4, 4, 4))


@pytest.fixture
def batch():
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (B, 3, 36, 64), generator=g).float() / 255
    actions = torch.rand(B, 16, generator=g) * 2 - 1
    return images, actions


@pytest.mark.parametrize("family", FAMILIES.names())
@pytest.mark.parametrize("encoder", ENCODERS.names())
def test_predictive_shapes(vae, batch, family, encoder):
    images, actions = batch
    fam = tiny_family(family)
    opts = ENCODER_OPTIONS.get(encoder, {})
    needs_vae = get_encoder(encoder, **opts).needs_vae
    res = posterior_predictive(
        vae if needs_vae else None, fam, images, actions,
        encoder=encoder, num_samples=S, encoder_options=opts, seed=1,
    )  # fmt: skip
    assert isinstance(res, PredictiveResult)
    assert res.probs.shape == (S, B, 16) and res.probs.dtype == torch.float32
    assert ((res.probs >= 0) & (res.probs <= 1)).all()
    assert res.ttc.shape == (S, B) and res.ttc.dtype == torch.float32
    assert res.ttc_mean.shape == res.ttc_std.shape == (B,)
    assert res.mean_probs.shape == (B, 16)
    assert ((res.ttc >= 0.25) & (res.ttc <= 4.0)).all() and (res.ttc_std >= 0).all()
    d = json.loads(json.dumps(res.to_dict()))
    assert d["config"]["encoder"] == encoder and len(d["ttc_mean"]) == B
    assert (res.mcmc is not None) == (encoder in ("mcmc", "smc"))  # their own records
    if encoder == "mcmc":
        assert res.mcmc.samples.shape == (B, S, D)
        assert set(res.diagnostics) == {"r_hat", "ess", "divergences"}


def test_same_seed_same_answer(vae, batch):
    images, actions = batch
    fam = tiny_family("deterministic")
    a = posterior_predictive(vae, fam, images, actions, num_samples=S, seed=3)
    b = posterior_predictive(vae, fam, images, actions, num_samples=S, seed=3)
    assert torch.equal(a.probs, b.probs)


def test_chunking_does_not_change_shapes(vae, batch):
    images, actions = batch
    fam = tiny_family("deterministic")
    res = posterior_predictive(vae, fam, images, actions, num_samples=S, chunk=S)  # 1 per pass
    assert res.probs.shape == (S, B, 16)


def test_predictive_bad_input(vae, batch):
    images, actions = batch
    fam = tiny_family("deterministic")
    with pytest.raises(ValueError, match="encoder: unknown name 'laplace'"):
        posterior_predictive(vae, fam, images, actions, encoder="laplace")
    with pytest.raises(ValueError, match="vae: encoder='amortized' needs a VAE"):
        posterior_predictive(None, fam, images, actions)
    with pytest.raises(ValueError, match="images"):
        posterior_predictive(vae, fam, images.permute(0, 2, 3, 1), actions)
    with pytest.raises(ValueError, match="actions"):
        posterior_predictive(vae, fam, images, actions[:, :15])
    with pytest.raises(ValueError, match="num_samples"):
        posterior_predictive(vae, fam, images, actions, num_samples=0)
    with pytest.raises(ValueError, match="ttc: unknown name"):
        posterior_predictive(vae, fam, images, actions, ttc="mode")


def test_images_from_uint8():
    raw = np.random.default_rng(0).integers(0, 256, (2, 36, 64, 3), dtype=np.uint8)
    x = images_from_uint8(raw)
    assert x.shape == (2, 3, 36, 64) and x.dtype == torch.float32
    assert x[1, 2, 5, 7].item() == pytest.approx(raw[1, 5, 7, 2] / 255)
    with pytest.raises(ValueError, match="images: expected uint8"):
        images_from_uint8(x)
