"""Predictors trained on fresh reconstructions each step (``recon_mode = "fresh"``)."""

from __future__ import annotations

import pytest
import torch

from ppl_ood.checkpoint import read_metadata
from ppl_ood.config import UnknownNameError
from ppl_ood.experiment import load_experiment
from ppl_ood.experiment.run import Run
from ppl_ood.inference.svi import TrainConfig, train_family
from ppl_ood.models.families import get_family
from ppl_ood.models.io import load_family, save_vae
from ppl_ood.models.vae import VAE
from ppl_ood.testing import TINY_EXPERIMENT, TINY_NET, TINY_RUN
from ppl_ood.workflow import build_model, fresh_reconstructions, train_from_files


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """The tiny experiment's training files and a (barely trained) VAE checkpoint."""
    root = tmp_path_factory.mktemp("recon")
    cfg = load_experiment(TINY_EXPERIMENT, "quick", TINY_RUN)
    run = Run(cfg, root / "run")
    run.write_config()
    run.data()
    torch.manual_seed(0)
    vae = save_vae(root / "vae", VAE(latent_dim=4, channels=(4, 4, 4)).eval())
    return run.train_files(), vae


def _train(files, vae, out, mode):
    cfg = TrainConfig(epochs=1, batch_size=32, lr=1e-3, patience=1, seed=3)
    model = build_model("deterministic", 3, {"net_config": TINY_NET})
    train_from_files(model, files, out, cfg, recon_vae=vae, recon_mode=mode)
    return read_metadata(out), load_family(out)


def test_fresh_is_reproducible_and_differs_from_frozen(tiny_data, tmp_path):
    files, vae = tiny_data
    meta_a, fam_a = _train(files, vae, tmp_path / "a", "fresh")
    _, fam_b = _train(files, vae, tmp_path / "b", "fresh")
    meta_f, fam_f = _train(files, vae, tmp_path / "f", "frozen")
    assert meta_a["provenance"]["recon_mode"] == "fresh"
    assert "recon_mode" not in meta_f["provenance"]  # frozen checkpoints are as before
    wa, wb, wf = (torch.cat([p.flatten() for p in f.parameters()]) for f in (fam_a, fam_b, fam_f))
    assert torch.equal(wa, wb)  # the fresh draws come from the seeded training stream
    assert not torch.equal(wa, wf)


def test_fresh_reconstructions_replace_only_the_images():
    torch.manual_seed(0)
    vae = VAE(latent_dim=4, channels=(4, 4, 4)).eval()
    x, a, y = torch.rand(5, 3, 36, 64), torch.rand(5, 16), torch.zeros(5, 16)
    t = fresh_reconstructions(vae)
    one, two = t([x, a, y]), t([x, a, y])
    assert one[0].shape == x.shape and one[1] is a and one[2] is y
    assert not torch.equal(one[0], two[0])  # a new draw at every step
    assert float(one[0].min()) >= 0 and float(one[0].max()) <= 1


def test_bad_modes_are_refused(tiny_data, tmp_path):
    files, vae = tiny_data
    with pytest.raises(UnknownNameError, match="recon_mode: unknown name 'daily'"):
        _train(files, vae, tmp_path / "x", "daily")
    with pytest.raises(UnknownNameError, match="recon_mode"):
        load_experiment(TINY_EXPERIMENT, "quick", {**TINY_RUN, "recon_mode": "daily"})
    with pytest.raises(ValueError, match="non-ensemble families only"):
        load_experiment(TINY_EXPERIMENT, "quick", {**TINY_RUN, "recon_mode": "fresh",
                                                    "recon_families": ["bootstrap"]})  # fmt: skip
    fam = get_family("bootstrap", net_config=TINY_NET, num_members=2)
    with pytest.raises(ValueError, match="transform: family 'bootstrap' is an ensemble"):
        train_family(fam, None, None, TrainConfig(epochs=1), transform=lambda b: b)


def test_a_run_made_before_the_setting_still_matches(tiny_data, tmp_path):
    """A stored config without ``recon_mode`` reads as ``frozen``: the run is still its own."""
    from ppl_ood.atomic import read_sealed_json, write_json_atomic

    cfg = load_experiment(TINY_EXPERIMENT, "quick", TINY_RUN)
    run = Run(cfg, tmp_path / "old")
    run.write_config()
    conf, _ = read_sealed_json(run.config_file)
    del conf["experiment"]["recon_mode"]  # as a run of an earlier commit wrote it
    write_json_atomic(run.config_file, conf, seal=True)
    assert run.read_config()["experiment"]["recon_mode"] == "frozen"
    run.write_config()  # the same settings: no refusal
    fresh = load_experiment(TINY_EXPERIMENT, "quick", {**TINY_RUN, "recon_mode": "fresh"})
    with pytest.raises(ValueError, match="differing: \\['recon_mode'\\]"):
        Run(fresh, tmp_path / "old").write_config()
    spec = Run(fresh, tmp_path / "old")._family_spec(0, "deterministic", True)
    assert spec["recon_mode"] == "fresh"
    assert "recon_mode" not in run._family_spec(0, "deterministic", True)


def test_the_vae_table_sets_init_log_scale(tmp_path):
    """[vae] init_log_scale reaches the VAE; a run made before the key existed still matches."""
    from ppl_ood.atomic import read_sealed_json, write_json_atomic

    cfg = load_experiment(TINY_EXPERIMENT, "quick",
                          {**TINY_RUN, "vae": {"epochs": 1, "pixel_scale": "fixed",
                                               "init_log_scale": -2.0}})  # fmt: skip
    assert VAE(**cfg.vae_config()).log_scale.flatten().tolist() == [-2.0] * 3
    with pytest.raises(ValueError, match="below MIN_LOG_SCALE"):
        load_experiment(TINY_EXPERIMENT, "quick", {**TINY_RUN, "vae": {
            "pixel_scale": "fixed", "init_log_scale": -19.0}})  # fmt: skip
    plain = load_experiment(TINY_EXPERIMENT, "quick", TINY_RUN)
    run = Run(plain, tmp_path / "old")
    run.write_config()
    conf, _ = read_sealed_json(run.config_file)
    del conf["experiment"]["vae"]["init_log_scale"]  # as a run of an earlier commit wrote it
    write_json_atomic(run.config_file, conf, seal=True)
    run.write_config()  # the same settings: no refusal
