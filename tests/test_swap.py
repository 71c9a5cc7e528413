"""The swap study: one run's VAE with another run's predictors, through the experiment's stages."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from ppl_ood.experiment import load_experiment, reproduce
from ppl_ood.experiment.layout import RunLayout
from ppl_ood.experiment.swap import check_pairable, read_study, swap_markdown, swap_study
from ppl_ood.experiment.tasks import read_result
from ppl_ood.testing import TINY_EXPERIMENT, TINY_RUN

ROWS = ("deterministic", "deterministic+vae", "bbb+vae")


def _tiny(out, epochs: int, data_from=None):
    over = {**TINY_RUN, "encoders": ["none", "amortized"], "drive_envs": [],
            "families": ["deterministic", "bbb"], "recon_families": [], "predictor_epochs": epochs,
            "vae": {"epochs": epochs}}  # fmt: skip
    cfg = load_experiment(TINY_EXPERIMENT, "quick", over)
    if data_from is not None:  # the same motions: the runs differ in training length only
        shutil.copytree(data_from / "data", out / "data")
    reproduce(cfg, out, workers=1, progress=False)
    return cfg


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("swap")
    short, long_ = root / "short", root / "long"
    cfg = _tiny(short, 1)
    _tiny(long_, 2, data_from=short)
    s = swap_study({"short": short, "long": long_}, root / "study", workers=1, progress=False)
    return cfg, short, long_, root / "study", s


def _pred(root, cfg, eval_set, row):
    lay = RunLayout(root, cfg.scenario, cfg.train_envs)
    return read_result(lay.prediction(0, eval_set, row))


def test_the_diagonal_pairings_reproduce_their_runs(study):
    cfg, short, long_, folder, _ = study
    for label, src in (("short", short), ("long", long_)):
        pair = folder / f"vae-{label}+predictors-{label}"
        for eval_set in cfg.eval_sets:
            for row in ROWS:
                got, want = _pred(pair, cfg, eval_set, row), _pred(src, cfg, eval_set, row)
                np.testing.assert_array_equal(got["ttc_mean"], want["ttc_mean"])
                np.testing.assert_array_equal(got["mean_probs"], want["mean_probs"])


def test_a_crossed_pairing_reads_one_runs_vae_and_the_others_predictors(study):
    cfg, short, long_, folder, _ = study
    pair = folder / "vae-short+predictors-long"
    for eval_set in cfg.eval_sets:
        alone = _pred(pair, cfg, eval_set, "deterministic")  # no VAE: the long run's predictor
        np.testing.assert_array_equal(alone["ttc_mean"], _pred(long_, cfg, eval_set, "deterministic")["ttc_mean"])  # noqa: E501
    with_vae = [_pred(pair, cfg, s, "deterministic+vae")["mean_probs"] for s in cfg.eval_sets]
    for src in (short, long_):
        other = [_pred(src, cfg, s, "deterministic+vae")["mean_probs"] for s in cfg.eval_sets]
        assert not all(np.array_equal(a, b) for a, b in zip(with_vae, other, strict=True))


def test_the_study_record_is_sealed_and_its_tables_name_every_set(study, tmp_path):
    cfg, _, _, folder, s = study
    assert read_study(folder) == s
    assert set(s["pairs"]) == {f"vae-{v}+predictors-{p}" for v in ("short", "long")
                               for p in ("short", "long")}  # fmt: skip
    assert s["epochs"]["long"]["vae"]["cap"] == 2 and s["epochs"]["short"]["vae"]["cap"] == 1
    text = "\n".join(swap_markdown(s))
    for eval_set in cfg.eval_sets:
        assert f"#### {eval_set}" in text
    path = tmp_path / "swap.json"
    path.write_text((folder / "swap.json").read_text().replace('"seed": 0', '"seed": 1'))
    with pytest.raises(ValueError, match="swap.json"):
        read_study(tmp_path)


def test_runs_of_other_settings_or_other_motions_are_refused(study, tmp_path):
    cfg, short, long_, _, _ = study
    other = tmp_path / "other"
    shutil.copytree(long_, other, ignore=shutil.ignore_patterns("seed_0"))
    lay = RunLayout(other, cfg.scenario, cfg.train_envs)
    conf = lay.read_config()
    conf["experiment"]["samples"] += 1
    conf["seeds"] = [0]
    lay.write_config_file(conf)
    with pytest.raises(ValueError, match="differ in .*samples"):
        check_pairable(short, other, 0)
    with pytest.raises(ValueError, match="no finished seed 3"):
        check_pairable(short, long_, 3)
    conf["experiment"]["samples"] -= 1
    lay.write_config_file(conf)
    with h5py.File(lay.data_file(cfg.test_envs[0]), "r+") as f:
        f["actions"][0, 0] = 0.5 - f["actions"][0, 0]
    with pytest.raises(ValueError, match=f"motions of '{cfg.test_envs[0]}' differ"):
        check_pairable(short, other, 0)


def test_the_page_is_written_from_the_study_folders(study, tmp_path):
    cfg, _, _, folder, s = study
    path = Path(__file__).resolve().parents[1] / "scripts" / "generative_page.py"
    spec = importlib.util.spec_from_file_location("generative_page", path)
    page_mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(page_mod)
    out = tmp_path / "docs" / "generative.md"
    page = page_mod.build_page([folder], out)
    assert out.read_text() == page and f"commit {s['commit'][:7]}" in page
    for eval_set in cfg.eval_sets:
        assert f"- `{eval_set}`: VAE short -> long" in page
    for label in ("short", "long"):
        assert (out.parent / "generative" / cfg.name / f"reconstructions_vae_{label}.png").is_file()
