"""The joint graph has the documented sites and shapes, and works with pyro.infer.Predictive."""

from __future__ import annotations

import pyro
import pyro.poutine as poutine
import pytest
import torch
from pyro.poutine.util import prune_subsample_sites

from ppl_ood.inference.predictive import SinglePassPredictive
from ppl_ood.models.families import get_family
from ppl_ood.models.joint import MEMBER_SITE, SITES, DecodeMode, amortized_guide, joint_model
from ppl_ood.models.vae import VAE

TINY_NET = {"channels": (4, 4, 4, 4), "feature_dim": 8, "embed_dim": 4, "hidden_dim": 8,
            "head_dim": 4}  # fmt: skip
S, B, D = 3, 2, 4


@pytest.fixture
def parts():
    vae = VAE(latent_dim=D, channels=(4, 4, 4))
    fam = get_family("deterministic", net_config=TINY_NET)
    images = torch.rand(B, 3, 36, 64)
    actions = torch.rand(B, 16) * 2 - 1
    return vae, fam, images, actions


def test_joint_trace_has_documented_sites(parts):
    vae, fam, images, actions = parts
    tr = prune_subsample_sites(poutine.trace(joint_model).get_trace(vae, fam, images, actions, S))
    names = [n for n, s in tr.nodes.items() if s["type"] == "sample"]
    assert names == ["w", "z", "x_star", "x", "probs", "y"]
    assert set(names) == set(SITES) - {MEMBER_SITE}  # "member": only for an ensemble of VAEs
    p = fam.num_weights
    assert tr.nodes["w"]["value"].shape == (S, 1, p)
    assert tr.nodes["z"]["value"].shape == (S, B, D)
    assert tr.nodes["x_star"]["is_observed"]
    assert tr.nodes["x"]["value"].shape == (S, B, 3, 36, 64)
    assert tr.nodes["probs"]["value"].shape == (S, B, 16)
    assert tr.nodes["y"]["value"].shape == (S, B, 16)
    tr.compute_log_prob()  # plates and event dims are consistent


def test_joint_without_vae_reads_x_star(parts):
    _, fam, images, actions = parts
    tr = prune_subsample_sites(poutine.trace(joint_model).get_trace(None, fam, images, actions, S))
    names = [n for n, s in tr.nodes.items() if s["type"] == "sample"]
    assert names == ["w", "probs", "y"]
    direct = torch.sigmoid(fam.logits(tr.nodes["w"]["value"][0, 0], images, actions))
    assert torch.allclose(tr.nodes["probs"]["value"][0], direct, atol=1e-6)


def test_stock_predictive_with_posterior_samples_matches_single_pass(parts):
    vae, fam, images, actions = parts
    post = {
        "z": torch.randn(1, S, B, D),
        "w": fam.sample_weight_draws(S).unsqueeze(1)[None],  # (1, S, 1, P)
    }
    args = (vae, fam, images, actions, S, None, DecodeMode.MEAN)  # x deterministic given z
    stock = pyro.infer.Predictive(joint_model, posterior_samples=post, return_sites=["probs"])
    ours = SinglePassPredictive(joint_model, posterior_samples=post, return_sites=["probs"])
    a, b = stock(*args)["probs"], ours(*args)["probs"]
    assert a.shape == b.shape == (1, S, B, 16)
    assert torch.allclose(a, b, atol=1e-6)


def test_stock_predictive_with_guide(parts):
    vae, fam, images, actions = parts
    pred = pyro.infer.Predictive(
        joint_model, guide=amortized_guide, num_samples=1, return_sites=["z", "x", "probs"]
    )
    out = pred(vae, fam, images, actions, S)
    assert out["z"].shape == (1, S, B, D)
    assert out["x"].shape == (1, S, B, 3, 36, 64)
    assert out["probs"].shape == (1, S, B, 16)
    assert ((out["x"] >= 0) & (out["x"] <= 1)).all()


@pytest.mark.parametrize("family", ["deterministic", "bootstrap", "bbb"])
def test_paired_logits_pairs_each_weight_with_its_images(family):
    from ppl_ood.models.joint import paired_logits

    opts = {"net_config": TINY_NET} | ({"num_members": 2} if family == "bootstrap" else {})
    fam = get_family(family, **opts)
    w = fam.sample_weight_draws(5)  # (S, P)
    x = torch.rand(5, B, 3, 36, 64)
    actions = torch.rand(B, 16) * 2 - 1
    got = paired_logits(fam, w, x, actions)  # (S, B, 16)
    want = torch.stack([fam.logits(w[s], x[s], actions) for s in range(5)])
    assert got.shape == (5, B, 16)
    assert torch.allclose(got, want, atol=1e-5)
