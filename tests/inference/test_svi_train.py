"""train_family / train_vae smoke tests: early stopping, checkpoints, resume, parallel members."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest
import torch

from ppl_ood.checkpoint import META_FILE
from ppl_ood.inference.svi import TrainConfig, TrainRecord, fit_svi, train_family, train_vae
from ppl_ood.models.families import FAMILIES, get_family
from ppl_ood.models.io import load_family, load_vae
from ppl_ood.models.vae import VAE

SMALL_NET = {"channels": [8, 8, 8, 8], "feature_dim": 32, "hidden_dim": 16, "head_dim": 8}


def _motions(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (n, 3, 36, 64), generator=g).float() / 255
    actions = torch.rand(n, 16, generator=g) * 2 - 1
    crash = torch.randint(0, 17, (n, 1), generator=g)
    collided = (torch.arange(16) >= crash).float()  # cumulative labels
    return SimpleNamespace(images=images, actions=actions, collided=collided)


def _split():
    m = _motions(64)
    take = lambda s: SimpleNamespace(**{k: v[s] for k, v in vars(m).items()})  # noqa: E731
    return take(slice(0, 48)), take(slice(48, 64))


def _family(name, **kw):
    opts = {"num_members": 2} if name == "bootstrap" else {}
    return get_family(name, net_config=SMALL_NET, **opts, **kw)


@pytest.mark.parametrize("name", FAMILIES.names())
def test_train_family_smoke_and_checkpoint(tmp_path, name):
    train, val = _split()
    fam = _family(name)
    cfg = TrainConfig(epochs=2, batch_size=16, progress=False)
    rec = train_family(fam, train, val, cfg, out_dir=tmp_path)
    assert isinstance(rec, TrainRecord) and rec.epochs_run == 2
    assert len(rec.losses) == len(rec.val_losses) == 2 and rec.num_train == 48
    json.dumps(rec.to_dict())
    back = load_family(tmp_path)
    torch.manual_seed(0)
    p0 = fam.predict_probs(val.images, val.actions, 3)
    torch.manual_seed(0)
    assert torch.equal(p0, back.predict_probs(val.images, val.actions, 3))
    meta = json.loads((tmp_path / META_FILE).read_text())
    assert meta["record"]["epochs_run"] == 2 and meta["train_config"]["batch_size"] == 16
    if name == "bootstrap":
        assert len(rec.members) == 2
        assert (tmp_path / "members" / "member_001" / META_FILE).is_file()


def test_train_vae_smoke_and_resume_is_exact(tmp_path):
    train, val = _split()
    cfg = TrainConfig(epochs=2, batch_size=16, progress=False)
    torch.manual_seed(0)
    full = VAE(channels=(8, 8, 8))
    rec_full = train_vae(full, train, val, cfg, out_dir=tmp_path / "full")
    torch.manual_seed(0)
    part = VAE(channels=(8, 8, 8))
    train_vae(
        part,
        train,
        val,
        TrainConfig(epochs=1, batch_size=16, progress=False),
        out_dir=tmp_path / "part",
    )
    torch.manual_seed(123)  # the resumed run must not depend on the caller's RNG
    again = VAE(channels=(8, 8, 8))
    rec = train_vae(again, train, val, cfg, out_dir=tmp_path / "part", resume=True)
    assert rec.resumed_from == 1 and rec.epochs_run == 2
    assert rec.losses == rec_full.losses and rec.val_losses == rec_full.val_losses
    for (k, a), (_, b) in zip(full.state_dict().items(), again.state_dict().items()):
        assert torch.equal(a, b), k
    assert rec.val_nll is not None and rec.val_nll == rec_full.val_nll  # IWAE NLL of val
    assert rec.val_nll <= rec.best_val_loss + 1.0  # K = 16 is at least as tight as the ELBO
    loaded = load_vae(tmp_path / "part")
    assert torch.equal(loaded.decode_mean(torch.zeros(1, 32)), full.decode_mean(torch.zeros(1, 32)))


def test_family_resume_is_exact(tmp_path):
    train, val = _split()
    full = _family("bbb")
    rec_full = train_family(full, train, val, TrainConfig(epochs=3, batch_size=16, progress=False))
    part = _family("bbb")
    train_family(
        part, train, val, TrainConfig(epochs=2, batch_size=16, progress=False), out_dir=tmp_path
    )
    again = _family("bbb")
    rec = train_family(
        again,
        train,
        val,
        TrainConfig(epochs=3, batch_size=16, progress=False),
        out_dir=tmp_path,
        resume=True,
    )
    assert rec.resumed_from == 2 and rec.losses == rec_full.losses
    assert torch.equal(again.loc, full.loc) and torch.equal(again.rho, full.rho)


def test_early_stopping_restores_best_weights():
    fam = _family("deterministic")
    train, _ = _split()
    arrays = (train.images, train.actions, train.collided)
    snapshots = []
    vals = iter([1.0, 0.5, 0.7, 0.8, 0.9, 0.95])

    def val_fn():
        snapshots.append(fam.loc.detach().clone())
        return next(vals)

    cfg = TrainConfig(epochs=6, batch_size=16, patience=2, progress=False)
    rec = fit_svi(fam, fam.model, fam.guide, fam.elbo(), arrays, val_fn, cfg, kind="x")
    assert rec.stopped_early and rec.epochs_run == 4 and rec.best_epoch == 1
    assert rec.best_val_loss == 0.5
    assert torch.equal(fam.loc.detach(), snapshots[1])


def test_bad_training_input():
    train, val = _split()
    with pytest.raises(ValueError, match="val: expected a Motions-like object"):
        train_family(_family("deterministic"), train, object(), TrainConfig(progress=False))
    bad = SimpleNamespace(images=train.images, actions=train.actions * 5, collided=train.collided)
    with pytest.raises(ValueError, match="actions: steering must be normalised"):
        train_family(_family("deterministic"), bad, val, TrainConfig(progress=False))
    with pytest.raises(ValueError, match="batch_size: must be a positive integer"):
        TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="unknown keys"):
        TrainConfig.from_dict({"epochs": 1, "epoch": 2})
    with pytest.raises(ValueError, match="nll_samples: must be a positive integer"):
        TrainConfig(nll_samples=0)
    with pytest.raises(ValueError, match="seed: must be an integer"):
        TrainConfig(seed=1.5)
    with pytest.raises(ValueError, match="patience: must be a positive integer or None"):
        TrainConfig(patience=True)
    with pytest.raises(ValueError, match="val: the validation set is empty"):
        empty = SimpleNamespace(**{k: v[:0] for k, v in vars(val).items()})
        train_vae(VAE(channels=(4, 4, 4)), train, empty, TrainConfig(progress=False))
    with pytest.raises(ValueError, match="workers: must be a positive integer"):
        train_family(_family("bootstrap"), train, val, TrainConfig(progress=False), workers=0)


def test_resume_folder_of_another_model_is_refused(tmp_path):
    train, val = _split()
    cfg = TrainConfig(epochs=1, batch_size=16, progress=False)
    train_family(_family("deterministic"), train, val, cfg, out_dir=tmp_path)
    with pytest.raises(ValueError, match="resume: .* is not a resume checkpoint of a 'family:bbb'"):
        train_family(_family("bbb"), train, val, cfg, out_dir=tmp_path, resume=True)


def test_training_api_is_importable_from_svi():
    import ppl_ood.inference.svi as svi

    for name in svi.__all__:
        assert hasattr(svi, name), name
    from ppl_ood.inference.fit import fit_svi as direct

    assert svi.fit_svi is direct


def test_bootstrap_members_identical_whatever_the_workers(tmp_path):
    train, val = _split()
    cfg = TrainConfig(epochs=1, batch_size=16, progress=False)
    one, two = _family("bootstrap"), _family("bootstrap")
    train_family(one, train, val, cfg, workers=1)
    train_family(two, train, val, cfg, workers=2)
    assert torch.equal(one.locs, two.locs)
