"""The VAE comparison: its choice rule, its NLL scale, and a tiny run that resumes."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
import torch

from ppl_ood.experiment.compare_vae import (
    choose_setting,
    compare_vaes,
    comparison_table,
    nll_bits_per_dim,
)
from ppl_ood.models.vae import VAE


def _result(sample, mean, bits):
    val = {"auroc_raw": 0.8, "auroc_sample": sample, "auroc_mean": mean}
    return {"val": val, "val_bits_per_dim": bits, "epochs_run": 3, "best_epoch": 2,
            "stopped_early": True, "num_val": 10}  # fmt: skip


def test_choice_takes_the_best_fidelity_then_the_lower_nll():
    res = {"a": _result(0.70, 0.60, 5.0), "b": _result(0.60, 0.705, 4.0)}
    res["c"] = _result(0.5, 0.5, 1.0)
    c = choose_setting(res)
    assert c["setting"] == "b" and c["decode"] == "mean"  # within 0.01 of the best: lower NLL
    res["b"] = _result(0.60, 0.68, 4.0)  # now further than 0.01 behind
    assert choose_setting(res) == {**c, "setting": "a", "decode": "sample"}
    res["a"] = {"failed": "NaN"}  # a diverged setting is never chosen, and shows in the table
    assert choose_setting(res)["setting"] == "b"
    table = comparison_table({"settings": res, "choice": choose_setting(res)})
    assert "| a | diverged: NaN |" in table and "**b**" in table


def test_nll_is_bits_per_dim_of_the_8bit_image():
    torch.manual_seed(0)
    x = torch.randint(0, 256, (4, 3, 36, 64)).float() / 255
    dims = 3 * 36 * 64
    vae = VAE(latent_dim=4, channels=(4, 4, 4))
    torch.manual_seed(1)
    direct = float(vae.nll(x, num_samples=4).mean()) / (dims * math.log(2))
    assert nll_bits_per_dim(vae, x, 4, seed=1) == pytest.approx(direct, rel=1e-6)
    dens = VAE(latent_dim=4, channels=(4, 4, 4), likelihood="gaussian")
    bits = nll_bits_per_dim(dens, x, 4, seed=1)
    # a density is shifted by log2(255) per dimension onto the 8-bit scale
    assert bits > math.log2(255) + float(dens.nll(x, 4).mean()) / (dims * math.log(2)) - 1.0


def test_tiny_comparison_writes_its_report_and_resumes(tmp_path):
    cli = [sys.executable, "-m", "ppl_ood.cli"]
    data = tmp_path / "data"
    for env in ("train", "test_cones"):
        gen = ["generate", "--scenario", "obstacles_dense", "--env", env, "--motions", "40",
               "--out", str(data), "--no-progress"]  # fmt: skip
        subprocess.run([*cli, *gen], check=True, capture_output=True)
    train = [str(data / "obstacles_dense" / "train.h5")]
    judge = tmp_path / "judge"
    subprocess.run([*cli, "train", "predictor", "--family", "deterministic", "--data", *train,
                    "--epochs", "1", "--out", str(judge), "--no-progress"], check=True,
                   capture_output=True)  # fmt: skip
    settings = {"dl": {"likelihood": "discretized_logistic"}, "cb": {"likelihood":
                "continuous_bernoulli"}}  # fmt: skip
    kw = dict(test_files=[str(data / "obstacles_dense" / "test_cones.h5")], focus_kind="cone",
              settings=settings, epochs=1, workers=1, progress=False, nll_samples=2, samples=2,
              extra_options={"channels": [4, 4, 4], "latent_dim": 4})  # fmt: skip
    out = tmp_path / "cmp"
    report = compare_vaes(train, judge, out, **kw)
    assert report["choice"]["setting"] in settings
    for name in ("comparison.json", "comparison.md", "reconstructions.png", "convergence.png"):
        assert (out / name).is_file()
    r = report["settings"]["cb"]
    assert set(r) >= {"val", "test", "test (cone crashes)", "val_bits_per_dim", "epochs_run"}
    assert 0.0 <= r["val"]["auroc_sample"] <= 1.0
    stored = json.loads((out / "comparison.json").read_text())
    assert stored["choice"] == report["choice"]
    mtime = (out / "dl" / "vae" / "model.safetensors").stat().st_mtime_ns
    again = compare_vaes(train, judge, out, **kw)  # finished settings are kept, not redone
    assert (out / "dl" / "vae" / "model.safetensors").stat().st_mtime_ns == mtime
    assert again["settings"] == report["settings"]
