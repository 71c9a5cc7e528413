"""Bad input gives an error that names the argument (one shared validator)."""

from __future__ import annotations

import pytest
import torch

from ppl_ood.config import UnknownNameError
from ppl_ood.models.families import FAMILIES, get_family
from ppl_ood.models.predictor import CollisionPredictor
from ppl_ood.models.vae import VAE


def _ok(b=2):
    return torch.rand(b, 3, 36, 64), torch.rand(b, 16) * 2 - 1


BAD_IMAGES = [
    (torch.rand(2, 36, 64, 3), r"images: expected shape \(B, 3, 36, 64\)"),
    (torch.rand(2, 3, 32, 64), r"images: expected shape"),
    (torch.randint(0, 255, (2, 3, 36, 64), dtype=torch.uint8), r"images: .*dtype torch.uint8"),
    (torch.full((2, 3, 36, 64), float("nan")), r"images: contains NaN"),
    (torch.rand(2, 3, 36, 64) * 255, r"images: values must lie in \[0, 1\]"),
    (None, r"images: expected a torch.Tensor"),
]

BAD_ACTIONS = [
    (torch.rand(2, 15), r"actions: expected shape \(B, 16\)"),
    (torch.rand(2, 16) * 3, r"actions: steering must be normalised to \[-1, 1\]"),
    (torch.full((2, 16), float("nan")), r"actions: contains NaN"),
    (torch.zeros(3, 16), r"actions: batch size 3 does not match"),
    (torch.zeros(2, 16, dtype=torch.int64), r"actions: .*dtype torch.int64"),
]


@pytest.mark.parametrize("name", FAMILIES.names())
@pytest.mark.parametrize("images,match", BAD_IMAGES)
def test_bad_images_for_families(name, images, match):
    fam = get_family(name, **({"num_members": 2} if name == "bootstrap" else {}))
    _, a = _ok()
    with pytest.raises(ValueError, match=match):
        fam.predict_probs(images, a, num_samples=2)


@pytest.mark.parametrize("actions,match", BAD_ACTIONS)
def test_bad_actions(actions, match):
    fam = get_family("deterministic")
    x, _ = _ok()
    with pytest.raises(ValueError, match=match):
        fam.predict_probs(x, actions, num_samples=2)


@pytest.mark.parametrize("images,match", BAD_IMAGES[:5])
def test_bad_images_for_vae_nll(images, match):
    with pytest.raises(ValueError, match=match.replace("images", "x")):
        VAE().nll(images, num_samples=2)


def test_bad_labels_and_vae_arguments():
    from ppl_ood.models.validate import validate_batch

    x, a = _ok()
    with pytest.raises(ValueError, match="collided: labels must be 0 or 1"):
        validate_batch(x, a, torch.full((2, 16), 0.5))
    with pytest.raises(ValueError, match=r"collided: expected shape \(B, 16\)"):
        validate_batch(x, a, torch.zeros(2, 8))
    with pytest.raises(ValueError, match="collided: batch size 3 does not match"):
        validate_batch(x, a, torch.zeros(3, 16))
    with pytest.raises(UnknownNameError,
                       match=r"pixel_scale: unknown name 'row'.*channel, fixed, pixel"):
        VAE(pixel_scale="row")
    with pytest.raises(ValueError, match="latent_dim: must be a positive integer"):
        VAE(latent_dim=0)
    with pytest.raises(ValueError, match="channels: expected three positive filter counts"):
        VAE(channels=(8, 8))


def test_bad_num_samples():
    x, a = _ok()
    with pytest.raises(ValueError, match="num_samples: must be a positive integer"):
        get_family("bbb").predict_probs(x, a, num_samples=0)


def test_unknown_family_lists_valid_names():
    with pytest.raises(UnknownNameError, match=r"family: unknown name 'gp'.*bbb, bootstrap"):
        get_family("gp")


def test_unknown_likelihood_lists_valid_names():
    with pytest.raises(UnknownNameError, match=r"likelihood: unknown name .*discretized_logistic"):
        VAE(likelihood="poisson")
    assert VAE(likelihood="gaussian").likelihood_name == "gaussian"


def test_bad_family_options():
    with pytest.raises(ValueError, match="num_members: must be a positive integer"):
        get_family("bootstrap", num_members=0)
    with pytest.raises(ValueError, match="init_rate: must lie in"):
        get_family("concrete_dropout", init_rate=1.5)
    with pytest.raises(UnknownNameError, match="prior: unknown name"):
        get_family("bbb", prior="laplace")
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['no_such_option'\]"):
        get_family("deterministic", no_such_option=1)


def test_predictor_rejects_too_small_images():
    with pytest.raises(ValueError, match="image_shape"):
        CollisionPredictor(image_shape=(3, 2, 2))
