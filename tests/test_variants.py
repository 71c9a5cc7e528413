"""The VAE-variants study: one run's predictors, other VAEs, through the experiment's stages."""

from __future__ import annotations

import copy
import importlib.util
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from ppl_ood.checkpoint import checkpoint_sha256, read_metadata
from ppl_ood.experiment import load_experiment, reproduce
from ppl_ood.experiment.layout import RunLayout
from ppl_ood.experiment.tasks import read_result
from ppl_ood.experiment.variants import (
    choose_variant,
    read_study,
    variant_run,
    variant_study,
    variants_markdown,
)
from ppl_ood.models.io import load_vae
from ppl_ood.testing import TINY_EXPERIMENT, TINY_RUN

FAMILIES = ("deterministic", "bbb")
NAMES = ("default", "gaussian-fixed", "decode-mean")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("variants")
    over = {**TINY_RUN, "encoders": ["none", "amortized"], "drive_envs": [],
            "families": list(FAMILIES), "recon_families": [], "vae": {"epochs": 1}}  # fmt: skip
    cfg = load_experiment(TINY_EXPERIMENT, "quick", over)
    base = root / "base"
    reproduce(cfg, base, workers=1, progress=False)
    s = variant_study(base, root / "study", list(NAMES), workers=1, progress=False)
    return cfg, base, root / "study", s


def _lay(root, cfg):
    return RunLayout(root, cfg.scenario, cfg.train_envs)


def test_a_variant_keeps_the_base_predictors_and_trains_only_its_vae(study):
    cfg, base, folder, s = study
    b, v = _lay(base, cfg), _lay(folder / "gaussian-fixed", cfg)
    for fam in FAMILIES:  # the predictors are the base run's, untouched by the train stage
        assert checkpoint_sha256(v.checkpoint(0, fam)) == checkpoint_sha256(b.checkpoint(0, fam))
        assert read_metadata(v.checkpoint(0, fam)) == read_metadata(b.checkpoint(0, fam))
        for eval_set in cfg.eval_sets:  # and so are their predictions without the VAE
            got = read_result(v.prediction(0, eval_set, fam))["ttc_mean"]
            np.testing.assert_array_equal(got, read_result(b.prediction(0, eval_set, fam))["ttc_mean"])  # noqa: E501
    rec = s["variants"]["gaussian-fixed"]["vae"]
    assert rec["reused_from"] is None and rec["epochs_run"] == 1
    assert rec["sha256"] != checkpoint_sha256(b.checkpoint(0, "vae"))
    vae = load_vae(v.checkpoint(0, "vae"))  # trained: its fixed log-scale is still the start
    assert vae.likelihood_name == "gaussian" and vae.pixel_scale.value == "fixed"
    assert torch.equal(vae.log_scale, torch.full((3, 1, 1), vae.init_log_scale))
    assert "log_scale" not in dict(vae.named_parameters())


def test_the_default_and_decode_mean_reuse_a_trained_vae(study):
    cfg, base, folder, s = study
    b = _lay(base, cfg)
    v = s["variants"]
    assert v["default"]["vae"]["sha256"] == checkpoint_sha256(b.checkpoint(0, "vae"))
    assert v["decode-mean"]["vae"]["sha256"] == v["default"]["vae"]["sha256"]
    assert v["default"]["vae"]["reused_from"] == str(base)
    assert v["decode-mean"]["vae"]["reused_from"] is not None
    d = _lay(folder / "default", cfg)
    for eval_set in cfg.eval_sets:  # the base run's own VAE: its + VAE rows are the base run's
        got = read_result(d.prediction(0, eval_set, "bbb+vae"))["mean_probs"]
        np.testing.assert_array_equal(got, read_result(b.prediction(0, eval_set, "bbb+vae"))["mean_probs"])  # noqa: E501
    mean = _lay(folder / "decode-mean", cfg)
    a = read_result(mean.prediction(0, "train", "bbb+vae"))["mean_probs"]
    assert not np.array_equal(a, read_result(d.prediction(0, "train", "bbb+vae"))["mean_probs"])
    for name in NAMES:
        assert (folder / name / "figures" / "variant_reconstructions.png").is_file()
    assert (folder / "reconstructions.png").is_file()


def test_the_study_is_sealed_and_resumes(study, tmp_path):
    cfg, base, folder, s = study
    stored = read_study(folder)
    assert stored == s and stored["order"] == list(NAMES)
    assert choose_variant(stored) == s["choice"]
    assert set(s["variants"]["default"]["sets"]) == set(cfg.eval_sets)
    sel = s["variants"]["gaussian-fixed"]["selection"]
    assert set(sel) >= {"val_bits_per_dim", "auroc_raw", "auroc_decoded", "num_val"}
    assert s["variants"]["decode-mean"]["selection"]["auroc_decoded"] == pytest.approx(
        s["variants"]["default"]["selection"]["auroc_mean"])
    text = "\n".join(variants_markdown(s))
    assert f"**{s['choice']['variant']}**" in text and "#### train" in text
    (tmp_path / "variants.json").write_text(
        (folder / "variants.json").read_text().replace('"seed": 0', '"seed": 1'))
    with pytest.raises(ValueError, match="variants.json does not match"):
        read_study(tmp_path)
    before = (folder / "default" / "metrics.json").stat().st_mtime_ns
    again = variant_run(base, {}, folder / "default", workers=1, progress=False)
    assert again["vae_from"] == str(base)
    assert (folder / "default" / "metrics.json").stat().st_mtime_ns > before  # report redone


def test_refusals(study, tmp_path):
    cfg, base, folder, _ = study
    for opts, match in (({"foo": 1}, r"unknown \[vae\] option"),
                        ({"predictor_epochs": 2}, r"not \[vae\] options"),
                        ({"kl_weight": -1.0}, "kl_weight")):  # fmt: skip
        with pytest.raises(ValueError, match=match):
            variant_run(base, opts, tmp_path / "v", workers=1, progress=False)
    with pytest.raises(ValueError, match="variants: unknown"):
        variant_study(base, tmp_path / "s", ["kl-3"], workers=1, progress=False)
    unfinished = tmp_path / "unfinished"
    shutil.copytree(base, unfinished, ignore=shutil.ignore_patterns("seed_0"))
    lay = _lay(unfinished, cfg)
    conf = lay.read_config()
    conf["seeds"] = []
    lay.write_config_file(conf)
    with pytest.raises(ValueError, match="base_run: .* has no finished seed 0"):
        variant_run(unfinished, {}, tmp_path / "v", workers=1, progress=False)
    with pytest.raises(ValueError, match="base_run: .*no config.json"):
        variant_run(tmp_path / "nothing", {}, tmp_path / "v", workers=1, progress=False)


def test_the_choice_reads_no_test_set_number(study):
    _, _, _, s = study
    other = copy.deepcopy(s)
    for r in other["variants"].values():
        for eval_set in r["sets"].values():  # every number of every set, train included
            for fam in eval_set.values():
                fam["with_vae"]["mean_averted"] = -1e3
                fam["with_vae"]["auroc_2s"] = 0.0
                fam["gain"] = {"beta_nonneg": None, "all": -1e3}
                fam["ttc_std_ratio"] = 1e3
    assert choose_variant(other) == s["choice"]
    ranked = copy.deepcopy(s)
    for name, r in ranked["variants"].items():
        r["selection"]["auroc_decoded"] = 0.9 if name == "gaussian-fixed" else 0.5
    assert choose_variant(ranked)["variant"] == "gaussian-fixed"
    for r in ranked["variants"].values():  # all tied within 0.01: the lower NLL wins
        r["selection"]["auroc_decoded"] = 0.9
    ranked["variants"]["decode-mean"]["selection"]["val_bits_per_dim"] = -1.0
    assert choose_variant(ranked)["variant"] == "decode-mean"
    # a variant that changes only how the predictors train has the base run's VAE: never chosen
    recon = copy.deepcopy(ranked["variants"]["decode-mean"])
    recon["options"] = {"recon_mode": "fresh"}
    recon["selection"]["val_bits_per_dim"] = -2.0
    ranked["variants"]["recon-fresh"] = recon
    ranked["order"] = [*ranked["order"], "recon-fresh"]
    assert choose_variant(ranked)["variant"] == "decode-mean"


def test_the_page_has_the_variants_section(study, tmp_path):
    cfg, _, folder, s = study
    path = Path(__file__).resolve().parents[1] / "scripts" / "generative_page.py"
    spec = importlib.util.spec_from_file_location("generative_page", path)
    page_mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(page_mod)
    out = tmp_path / "docs" / "generative.md"
    page = page_mod.build_page([], out, variants=[folder])
    assert "## 2. Which generative model?" in page and f"**{s['choice']['variant']}**" in page
    assert (out.parent / "generative" / cfg.name / "variants" / "reconstructions.png").is_file()
