"""Shapes, dtypes and ranges of every documented output (VAE, predictor, families)."""

from __future__ import annotations

import pyro
import pytest
import torch

from ppl_ood.models.families import FAMILIES, PROBS_SITE, WEIGHT_SITE, get_family
from ppl_ood.models.predictor import CollisionPredictor
from ppl_ood.models.vae import VAE, PixelScale
from ppl_ood.models.validate import HORIZON, IMAGE_CHW
from ppl_ood.registry import LIKELIHOODS

B = 3


def _batch(b=B):
    images = torch.randint(0, 256, (b, *IMAGE_CHW)).float() / 255
    actions = torch.rand(b, HORIZON) * 2 - 1
    return images, actions


def _family(name):
    return get_family(name, **({"num_members": 2} if name == "bootstrap" else {}))


def test_constants_match_simulator():
    car = pytest.importorskip("ppl_ood.sim.car")
    h, w, c = car.IMAGE_SHAPE
    assert IMAGE_CHW == (c, h, w)
    assert HORIZON == car.HORIZON


@pytest.mark.parametrize("pixel_scale", list(PixelScale))
@pytest.mark.parametrize("likelihood", LIKELIHOODS.names())
def test_vae_shapes(likelihood, pixel_scale):
    vae = VAE(likelihood=likelihood, pixel_scale=pixel_scale)
    x, _ = _batch()
    loc, scale = vae.encode(x)
    assert loc.shape == scale.shape == (B, 32) and (scale > 0).all()
    z = torch.randn(2, B, 32)
    lik = vae.likelihood(z)
    assert lik.batch_shape == (2, B) and lik.event_shape == IMAGE_CHW
    for out in (vae.decode_mean(z), vae.sample_x(z)):
        assert out.shape == (2, B, *IMAGE_CHW) and out.dtype == torch.float32
        assert out.min() >= 0 and out.max() <= 1
    nll = vae.nll(x, num_samples=4)
    assert nll.shape == (B,) and nll.dtype == torch.float32 and torch.isfinite(nll).all()


def test_vae_per_pixel_scale_varies_and_is_floored():
    from ppl_ood.models.vae import MIN_LOG_SCALE

    vae = VAE(pixel_scale="pixel", channels=(4, 4, 4))
    assert vae.decoder.deconv3.out_channels == 6  # location and log-scale per channel
    with torch.no_grad():
        vae.decoder.deconv3.bias[3:] = -100.0  # drive every raw log-scale far below the floor
    lik = vae.likelihood(torch.randn(2, 32)).base_dist
    assert lik.log_scale.shape == (2, *IMAGE_CHW)
    assert torch.equal(lik.log_scale, torch.full_like(lik.log_scale, MIN_LOG_SCALE))
    assert VAE(channels=(4, 4, 4), pixel_scale="channel").decoder.deconv3.out_channels == 3


def test_vae_fixed_scale_is_a_constant_buffer():
    import math

    from ppl_ood.inference.svi import TrainConfig, train_vae
    from ppl_ood.models.vae import MIN_LOG_SCALE

    vae = VAE(likelihood="gaussian", pixel_scale="fixed", channels=(4, 4, 4), init_log_scale=-2.0)
    assert "log_scale" in dict(vae.named_buffers())
    assert "log_scale" not in dict(vae.named_parameters())
    assert vae.decoder.deconv3.out_channels == 3  # no per-pixel scale channels
    lik = vae.likelihood(torch.randn(2, 32)).base_dist
    assert torch.allclose(lik.scale, torch.full_like(lik.scale, math.exp(-2.0)))
    x, _ = _batch(8)
    before = {k: v.clone() for k, v in vae.state_dict().items()}
    train_vae(vae, type("M", (), {"images": x})(), type("M", (), {"images": x[:2]})(),
              TrainConfig(epochs=2, batch_size=4, lr=0.05, progress=False, nll_samples=2))
    assert torch.equal(vae.log_scale, before["log_scale"])  # the fixed scale did not train
    assert not torch.equal(vae.decoder.fc.weight, before["decoder.fc.weight"])  # the rest did
    assert not any("log_scale" in n for n in pyro.get_param_store().keys())
    with pytest.raises(ValueError, match="init_log_scale: a fixed pixel scale must be at least"):
        VAE(pixel_scale="fixed", init_log_scale=MIN_LOG_SCALE - 1.0)
    VAE(pixel_scale="channel", init_log_scale=MIN_LOG_SCALE - 1.0)  # a learned one may start low


def test_vae_pyro_sites():
    vae = VAE()
    x, _ = _batch()
    guide = pyro.poutine.trace(vae.guide).get_trace(x, num_data=100)
    model = pyro.poutine.trace(pyro.poutine.replay(vae.model, guide)).get_trace(x, num_data=100)
    assert guide.nodes["z"]["value"].shape == (B, 32)
    assert model.nodes["x"]["is_observed"]
    assert model.nodes["x"]["scale"] == pytest.approx(100 / B)  # minibatch scaling N / B


def test_discretized_logistic_is_a_pmf():
    from ppl_ood.models.vae import DiscretizedLogistic

    levels = torch.arange(256.0) / 255
    for loc, ls in ((0.3, -3.0), (0.0, -5.0), (1.0, -1.0), (0.5, -9.0)):
        d = DiscretizedLogistic(torch.full((256,), loc), torch.full((256,), ls))
        assert torch.logsumexp(d.log_prob(levels), 0).exp() == pytest.approx(1.0, abs=1e-4)


def test_predictor_logits_and_spatial_sizes():
    net = CollisionPredictor()
    assert net.conv_output_hw(IMAGE_CHW[1:]) == (1, 2)
    x, a = _batch()
    logits = net(x, a)
    assert logits.shape == (B, HORIZON) and logits.dtype == torch.float32


def test_predictor_vmaps_over_weight_samples():
    fam = get_family("bbb", init_scale=0.05)
    x, a = _batch()
    w = fam.sample_weight_draws(4)  # (S, P)
    batched = fam.batched_logits(w, x, a)
    looped = torch.stack([fam.logits(wi, x, a) for wi in w])
    assert batched.shape == (4, B, HORIZON)
    torch.testing.assert_close(batched, looped, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", FAMILIES.names())
def test_predict_probs_shape_and_range(name):
    fam = _family(name)
    x, a = _batch()
    p = fam.predict_probs(x, a, num_samples=5)
    assert p.shape == (5, B, HORIZON) and p.dtype == torch.float32
    assert (p >= 0).all() and (p <= 1).all()
    samples = fam.posterior_samples(5)
    assert samples[WEIGHT_SITE].shape == (5, fam.num_weights)


@pytest.mark.parametrize("name", FAMILIES.names())
def test_model_guide_sites(name):
    fam = _family(name)
    x, a = _batch()
    y = torch.zeros(B, HORIZON)
    guide = pyro.poutine.trace(fam.guide).get_trace(x, a, y, num_data=50)
    model = pyro.poutine.trace(pyro.poutine.replay(fam.model, guide)).get_trace(x, a, y, 50)
    assert model.nodes["y"]["is_observed"]
    assert model.nodes["y"]["scale"] == pytest.approx(50 / B)
    if WEIGHT_SITE in model.nodes:  # weights sit outside the data plate: counted once
        assert model.nodes[WEIGHT_SITE]["scale"] == 1.0
        assert not model.nodes[WEIGHT_SITE]["cond_indep_stack"]


@pytest.mark.parametrize("name", FAMILIES.names())
def test_predictive_with_posterior_samples_matches_predict_probs(name):
    fam = _family(name)
    x, a = _batch()
    samples = fam.posterior_samples(4)
    pred = pyro.infer.Predictive(fam.model, posterior_samples=samples, return_sites=[PROBS_SITE])
    got = pred(x, a)[PROBS_SITE]  # (S, B, 16)
    want = torch.sigmoid(fam.batched_logits(samples[WEIGHT_SITE], x, a))
    torch.testing.assert_close(got.reshape(4, B, HORIZON), want, rtol=1e-4, atol=1e-5)
