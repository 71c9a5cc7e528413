"""The ensemble of VAEs: its member site in the joint model, its encoder, and its rows in a run."""

from __future__ import annotations

import math

import pyro.poutine as poutine
import pytest
import torch

from ppl_ood.experiment import load_experiment, reproduce
from ppl_ood.experiment.run import Run
from ppl_ood.experiment.tasks import read_result, stored_request
from ppl_ood.inference.encoders import EnsembleEncoder, get_encoder
from ppl_ood.inference.predictive import draw_analogues, posterior_predictive
from ppl_ood.models.families import get_family
from ppl_ood.models.io import save_vae
from ppl_ood.models.joint import MEMBER_SITE, amortized_guide, joint_model
from ppl_ood.models.vae import VAE, VAEEnsemble
from ppl_ood.testing import TINY_EXPERIMENT, TINY_NET, TINY_RUN, check_encoder


def _vaes(k: int, latent_dim: int = 3) -> list[VAE]:
    torch.manual_seed(0)
    return [VAE(latent_dim=latent_dim, channels=(4, 4, 4)).eval() for _ in range(k)]


def _batch(b: int = 4):
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(b, 3, 36, 64, generator=gen)
    a = torch.rand(b, 16, generator=gen) * 2 - 1
    return x, a


def _encoder(members: list[VAE]) -> EnsembleEncoder:
    enc = EnsembleEncoder()
    enc._loaded = members  # in-memory members (the option names checkpoint folders)
    return enc


def test_each_particle_decodes_with_its_member():
    vaes = _vaes(3)
    x, _ = _batch()
    an = draw_analogues(vaes[0], x, _encoder(vaes[1:]), num_samples=7, seed=3)
    part = an.parts[0]
    assert an.config["members"] == 3
    assert part.member.tolist() == [0, 1, 2, 0, 1, 2, 0]  # stratified: particle s to s mod K
    for k, vae in enumerate(vaes):
        rows = torch.nonzero(part.member == k).squeeze(-1)
        torch.testing.assert_close(part.likelihood.mean[rows], vae.likelihood(part.z[rows]).mean)
        loc, _ = vae.encode(x)
        # z of member k's particles come from member k's encoder: their mean is near its loc
        assert (part.z[rows] - loc).abs().mean() < (part.z[rows] - vaes[(k + 1) % 3].encode(x)[0]
                                                   ).abs().mean() + 1.0  # fmt: skip


def test_ensemble_of_copies_is_the_amortized_encoder():
    """K copies of one VAE: exactly the amortized encoder's draws and predictions."""
    vae = _vaes(1)[0]
    fam = get_family("deterministic", net_config=TINY_NET)
    x, a = _batch()
    one = posterior_predictive(vae, fam, x, a, encoder="amortized", num_samples=6, seed=4)
    ens = posterior_predictive(vae, fam, x, a, encoder=_encoder([vae]), num_samples=6, seed=4)
    torch.testing.assert_close(ens.probs, one.probs)
    assert ens.config["members"] == 2 and "members" not in one.config


def test_joint_model_has_the_member_as_a_latent_site():
    vaes = _vaes(3)
    ens = VAEEnsemble(vaes)
    fam = get_family("deterministic", net_config=TINY_NET)
    x, a = _batch()
    prior = poutine.trace(joint_model).get_trace(ens, fam, x, a, 5)
    site = prior.nodes[MEMBER_SITE]
    assert site["value"].shape == (5, 1) and not site["is_observed"]
    probs = site["fn"].probs if hasattr(site["fn"], "probs") else site["fn"].base_dist.probs
    torch.testing.assert_close(probs.reshape(-1, 3)[0], torch.full((3,), 1 / 3))
    guide = poutine.trace(amortized_guide).get_trace(ens, fam, x, a, 5)
    assert guide.nodes[MEMBER_SITE]["value"].reshape(-1).tolist() == [0, 1, 2, 0, 1]
    model = poutine.trace(poutine.replay(joint_model, trace=guide)).get_trace(ens, fam, x, a, 5)
    model.compute_log_prob()
    lp = model.nodes[MEMBER_SITE]["log_prob"]
    torch.testing.assert_close(lp, torch.full((5, 1), -math.log(3)))


def test_members_must_share_latents_and_likelihood():
    a = VAE(latent_dim=3, channels=(4, 4, 4))
    with pytest.raises(ValueError, match="member 1 has 4 latents"):
        VAEEnsemble([a, VAE(latent_dim=4, channels=(4, 4, 4))])
    with pytest.raises(ValueError, match="member 1 .* 'gaussian'"):
        VAEEnsemble([a, VAE(latent_dim=3, channels=(4, 4, 4), likelihood="gaussian")])
    with pytest.raises(ValueError, match="at least one"):
        VAEEnsemble([])


def test_members_out_of_range_are_refused():
    ens = VAEEnsemble(_vaes(2))
    with pytest.raises(ValueError, match="member: indices 0..2 outside the ensemble's 0..1"):
        ens.likelihood(torch.zeros(3, 3), torch.tensor([0, 1, 2]))


def test_one_seed_is_refused_before_any_stage(tmp_path):
    over = {**TINY_RUN, "encoders": ["none", "ensemble"], "drive_envs": [],
            "families": ["deterministic"], "recon_families": []}  # fmt: skip
    cfg = load_experiment(TINY_EXPERIMENT, "quick", over)
    with pytest.raises(ValueError, match="seeds \\(--seeds\\): .*pass --seeds 2 or more"):
        reproduce(cfg, tmp_path / "run", seeds=1, workers=1, progress=False)
    assert not (tmp_path / "run" / "data").exists()  # nothing was generated


@pytest.mark.parametrize("bad", ["runs/a/vae", 3])
def test_members_option_is_a_list_of_folders(bad):
    with pytest.raises(ValueError, match="members must be a list of VAE checkpoint folders"):
        get_encoder("ensemble", members=bad)
    with pytest.raises(ValueError, match="unknown option"):
        get_encoder("ensemble", member=["a"])


def test_log_weights_refused_for_an_ensemble():
    vaes = _vaes(2)
    x, _ = _batch()
    with pytest.raises(ValueError, match="log_weights: .*other VAEs"):
        draw_analogues(vaes[0], x, _encoder(vaes[1:]), num_samples=3, log_weights=True)


def test_contract_with_a_member_checkpoint(tmp_path):
    """The contract kit on the encoder as an experiment builds it: members from checkpoints."""
    torch.manual_seed(7)
    path = save_vae(tmp_path / "member", VAE(latent_dim=3, channels=(4, 4, 4)))
    out = check_encoder("ensemble", members=[str(path)])
    assert out["needs_vae"] and out["stochastic"]


@pytest.fixture(scope="module")
def two_seeds(tmp_path_factory):
    """A tiny run of two seeds with the ensemble rows."""
    over = {**TINY_RUN, "encoders": ["none", "amortized", "ensemble"], "drive_envs": [],
            "families": ["deterministic", "bbb"], "recon_families": []}  # fmt: skip
    cfg = load_experiment(TINY_EXPERIMENT, "quick", over)
    out = tmp_path_factory.mktemp("ensemble") / "run"
    reproduce(cfg, out, seeds=2, workers=1, progress=False)
    return cfg, out


def test_a_run_of_one_seed_has_no_members(tmp_path, two_seeds):
    cfg, _ = two_seeds
    with pytest.raises(ValueError, match="pass --seeds 2 or more"):
        Run(cfg, tmp_path / "one", seeds=1).encoder_options(0, "ensemble")


def test_a_run_joins_the_vaes_of_its_other_seeds(two_seeds):
    cfg, out = two_seeds
    run = Run(cfg, out, seeds=2)
    assert run.encoder_options(1, "ensemble")["members"] == [str(run.checkpoint(0, "vae"))]
    path = run.prediction(1, cfg.eval_sets[0], run.row_map()["deterministic+vae-ensemble"])
    req = stored_request(path)
    from ppl_ood.checkpoint import checkpoint_sha256

    assert req["encoder_options"]["members"] == [checkpoint_sha256(run.checkpoint(0, "vae"))]
    assert req["vae_sha256"] == checkpoint_sha256(run.checkpoint(1, "vae"))
    r = read_result(path)
    assert r["ttc_std"].shape == r["index"].shape
    # the request is what the stage asks again: a rerun skips every finished file
    before = path.stat().st_mtime_ns
    reproduce(cfg, out, seeds=2, workers=1, progress=False)
    assert path.stat().st_mtime_ns == before



def _script(name: str):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / name
    spec = importlib.util.spec_from_file_location(name[:-3], path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_record_and_its_page_section(two_seeds, tmp_path):
    import json

    from ppl_ood.atomic import read_sealed_json
    from ppl_ood.experiment.vae_ensemble import set_summaries

    cfg, out = two_seeds
    docs = tmp_path / "docs"
    rec_file = docs / "generative" / "records" / "tiny_ensemble.json"
    fig = docs / "generative" / "tiny" / "members.png"
    assert _script("vae_ensemble.py").main(["--run", str(out), "--out", str(rec_file),
                                            "--figure", str(fig)]) == 0  # fmt: skip
    record, problem = read_sealed_json(rec_file)
    assert problem is None and fig.is_file() and record["figure"] == "../tiny/members.png"
    assert [m["seed"] for m in record["members"]] == [0, 1]
    dis = record["disagreement"]
    assert set(dis) == set(cfg.eval_sets) and dis["train"]["ratio"] == pytest.approx(1.0)
    assert all(v["levels"] > 0 for v in dis.values())  # two differently seeded VAEs differ
    cones = record["sets"]["test_cones"]
    assert cones["unfamiliar"]["crashes_2s"] > 0
    e = cones["families"]["bbb"]
    assert e["rows"]["ensemble"]["method"] == "BBB + VAE ensemble"
    assert e["ensemble_minus_vae"]["all"] == pytest.approx(
        e["rows"]["ensemble"]["mean_averted"] - e["rows"]["vae"]["mean_averted"])
    page = docs / "generative.md"
    text = _script("generative_page.py").build_page([], page, ensembles=[rec_file])
    assert "## 3. A generative model with its own uncertainty" in text
    assert "BBB | " in text and "](generative/tiny/members.png)" in text
    # a report without the rows is refused with the command that adds them
    metrics = json.loads((out / "metrics.json").read_text())
    for s in metrics["sets"].values():
        s["table"]["rows"] = [r for r in s["table"]["rows"] if "ensemble" not in r["method"]]
    with pytest.raises(ValueError, match="extend the run with the encoder 'ensemble'"):
        set_summaries(metrics, ["bbb"])
