"""``ppl-ood train vae|predictor`` and ``ppl-ood predict``: bad input and a tiny end-to-end run."""

from __future__ import annotations

import json

import pytest

from ppl_ood.cli import main


@pytest.fixture(scope="module")
def tiny_h5(make_motions):
    return make_motions(40)


def run(argv, capsys):
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


def test_unknown_family_lists_valid_names(tmp_path, capsys, tiny_h5):
    code, err = run(["train", "predictor", "--family", "gp", "--data", tiny_h5, "--out",
                     tmp_path], capsys)  # fmt: skip
    assert code == 2
    assert "--family: unknown name 'gp'" in err and "bbb" in err and "deterministic" in err


def test_unknown_encoder_lists_valid_names(tmp_path, capsys, tiny_h5):
    code, err = run(["predict", "--vae", tmp_path, "--predictor", tmp_path, "--encoder", "vi",
                     "--data", tiny_h5, "--out", tmp_path / "o.json"], capsys)  # fmt: skip
    assert code == 2
    assert "--encoder: unknown name 'vi'" in err and "amortized, ensemble, mcmc, none" in err


def test_predict_needs_vae_unless_encoder_none(tmp_path, capsys, tiny_h5):
    code, err = run(["predict", "--predictor", tmp_path, "--encoder", "amortized", "--data",
                     tiny_h5, "--out", tmp_path / "o.json"], capsys)  # fmt: skip
    assert code == 2 and "--vae: required for --encoder amortized" in err


@pytest.mark.parametrize("cmd", ["vae", "predictor", "predict"])
def test_missing_data_file(tmp_path, capsys, cmd):
    missing = tmp_path / "nope.h5"
    if cmd == "predict":
        argv = ["predict", "--encoder", "none", "--predictor", tmp_path, "--data", missing,
                "--out", tmp_path / "o.json"]  # fmt: skip
    else:
        argv = ["train", cmd, "--data", missing, "--out", tmp_path / "out"]
        if cmd == "predictor":
            argv += ["--family", "deterministic"]
    code, err = run(argv, capsys)
    assert code == 2 and "--data: no such file" in err and "nope.h5" in err


def test_bad_numbers(tmp_path, capsys, tiny_h5):
    code, err = run(["train", "vae", "--data", tiny_h5, "--out", tmp_path, "--epochs", 0], capsys)
    assert code == 2 and "--epochs: must be a positive integer" in err
    code, err = run(["train", "predictor", "--family", "bbb", "--members", 3, "--data", tiny_h5,
                     "--out", tmp_path], capsys)  # fmt: skip
    assert code == 2 and "--members: family 'bbb' has no num_members option" in err


def test_train_and_predict_end_to_end(tmp_path, capsys, tiny_h5):
    vae_dir, fam_dir = tmp_path / "vae", tmp_path / "fam"
    common = ["--data", tiny_h5, "--epochs", 1, "--batch-size", 16, "--no-progress"]
    assert run(["train", "vae", "--out", vae_dir, "--latent-dim", 4, *common], capsys)[0] == 0
    assert (vae_dir / "meta.json").exists()
    code, _ = run(["train", "predictor", "--family", "bootstrap", "--members", 2, "--out",
                   fam_dir, *common], capsys)  # fmt: skip
    assert code == 0
    for encoder in ("amortized", "none", "smc", "mcmc"):
        out = tmp_path / f"pred_{encoder}.json"
        argv = ["predict", "--vae", vae_dir, "--predictor", fam_dir, "--encoder", encoder,
                "--data", tiny_h5, "--samples", 4, "--limit", 3, "--out", out, "--no-progress",
                *(["--mcmc-warmup", 4] if encoder == "mcmc" else []),
                *(["--encoder-option", "mode_steps=5"] if encoder == "smc" else [])]  # fmt: skip
        code, err = run(argv, capsys)
        assert code == 0, err
        d = json.loads(out.read_text())
        assert d["config"]["encoder"] == encoder and d["config"]["motions"] == 3
        assert len(d["motions"]) == 3
        row = d["motions"][0]
        assert 0.25 <= row["ttc_mean"] <= 4.0 and row["ttc_std"] >= 0
        assert len(row["mean_probs"]) == 16
        assert ("mcmc" in d) == (encoder == "mcmc") and ("smc" in d) == (encoder == "smc")
        if encoder == "smc":  # per motion: log p(x*) and the sampler's diagnostics
            assert {"log_evidence", "num_temperatures", "ess_min"} <= set(row["smc"])
    assert (tmp_path / "pred_mcmc.mcmc" / "chunk_000" / "mcmc.nc").exists()
    assert (tmp_path / "pred_smc.smc" / "chunk_000" / "smc.json").exists()
    argv[argv.index("--encoder") + 1] = "none"  # the last argv (mcmc) ends in --mcmc-warmup 4
    code, err = run(argv, capsys)
    assert code == 2 and "--mcmc-warmup: only for --encoder mcmc" in err
