"""The experiment runner end to end on a tiny obstacles run: files, tables, figures, resume."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ppl_ood.cli import main as cli_main
from ppl_ood.evaluation.curves import Curve
from ppl_ood.evaluation.rules import evaluate_at, sweep
from ppl_ood.experiment import ExperimentConfig, list_experiments, load_experiment, reproduce
from ppl_ood.experiment.run import Run
from ppl_ood.experiment.tasks import read_result
from ppl_ood.testing import TINY_EXPERIMENT, TINY_RUN

TINY = TINY_RUN  # the tiny run of the contract kit


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    cfg = load_experiment(TINY_EXPERIMENT, "quick", TINY)
    # A predictor trained beforehand by `ppl-ood train` with the same settings is this run's
    # checkpoint (the README says so): train one, then check that reproduce keeps it.
    run = Run(cfg, out)
    run.write_config()
    run.data()
    ck = run.checkpoint(0, "deterministic")
    args = [
        "train",
        "predictor",
        "--family",
        "deterministic",
        "--data",
        *run.train_files(),
        "--epochs",
        "1",
        "--seed",
        "0",
        "--out",
        str(ck),
        "--no-progress",
    ]
    assert cli_main(args) == 0
    cli_made = (ck / "model.safetensors").stat().st_mtime_ns
    report = reproduce(cfg, out, workers=1, progress=False)
    assert (ck / "model.safetensors").stat().st_mtime_ns == cli_made
    return cfg, out, report


def _mtimes(root):
    return {
        p: p.stat().st_mtime_ns
        for p in root.rglob("*")
        if p.is_file() and "figures" not in p.parts and p.suffix in (".h5", ".safetensors")
    }


def test_builtin_experiments_and_presets_load():
    assert set(list_experiments()) >= {"textures", "obstacles", "building"}
    for name in list_experiments():
        for preset in ("quick", "paper"):
            cfg = load_experiment(name, preset)
            assert isinstance(cfg, ExperimentConfig) and cfg.preset == preset
    paper = load_experiment("textures", "paper")
    assert paper.motions == 30000 and paper.samples == 100  # the paper's scale [V-A]
    assert set(paper.families) == {"deterministic", "bootstrap", "concrete_dropout", "bbb"}


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"motionz": 3}, "unknown key 'motionz'"),
        ({"motions": "many"}, "'motions' must be an integer"),
        ({"families": ["deterministic", "gp"]}, "family"),
        ({"drive_envs": ["moon"]}, "moon"),
        ({"ttc": "soon"}, "ttc"),
        ({"samples": 1}, "samples"),
        ({"precision": "fp16"}, r"precision: unknown name 'fp16'; valid names are: auto, bf16, "
                                   "fp32"),
        ({"recon_families": ["bbb"], "families": ["deterministic"]}, "recon_families"),
    ],
)
def test_bad_settings_name_the_key(overrides, message):
    with pytest.raises(ValueError, match=message):
        load_experiment("textures", "quick", overrides)


def test_precision_reaches_the_task_specs_only_when_bf16(tmp_path):
    """fp32 specs carry no key, so run folders made before the option still match."""
    for precision in ("fp32", "bf16"):
        cfg = load_experiment(TINY_EXPERIMENT, "quick", {**TINY, "precision": precision})
        run = Run(cfg, tmp_path / precision)
        spec = run._train_spec(0, "vae", 1)
        assert spec.get("precision") == (None if precision == "fp32" else "bf16")


def test_unknown_experiment_and_preset_list_the_valid_ones(tmp_path):
    with pytest.raises(ValueError, match="textures"):
        load_experiment("texturez", "quick")
    with pytest.raises(ValueError, match="paper"):
        load_experiment("textures", "huge")
    bad = tmp_path / "mine.toml"
    bad.write_text("[experiment]\nname = 'x'\n[typo]\n")
    with pytest.raises(ValueError, match="unknown table"):
        load_experiment(bad, "quick")
    bad.write_text("[experiment]\nextends = 'texturez'\n")
    with pytest.raises(ValueError, match="extends.*'texturez'.*building, building_dense"):
        load_experiment(bad, "quick")


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_a_non_finite_setting_is_refused_when_the_file_is_loaded(tmp_path, value):
    """`lr = nan` in a TOML was refused only after the data stage (issue 24)."""
    mine = tmp_path / "mine.toml"
    mine.write_text(f"[experiment]\nextends = 'textures'\n[common]\nlr = {value}\n")
    with pytest.raises(ValueError, match=r"\[common\]: key 'lr' must be a finite number"):
        load_experiment(mine, "quick")


def test_extends_merges_over_a_builtin_experiment(tmp_path):
    mine = tmp_path / "mine.toml"
    mine.write_text("[experiment]\nextends = 'textures_dense'\nname = 'mine'\n"
                    "[presets.quick]\nsamples = 7\n[vae]\nlatent_dim = 16\n")  # fmt: skip
    cfg, base = load_experiment(mine, "quick"), load_experiment("textures", "quick")
    assert (cfg.name, cfg.scenario, cfg.samples, cfg.vae["latent_dim"]) == (
        "mine", "textures_dense", 7, 16)  # fmt: skip
    assert (cfg.motions, cfg.families, cfg.test_envs) == (base.motions, base.families,
                                                          base.test_envs)  # fmt: skip


def test_run_folder_has_config_metrics_tables_and_every_figure(tiny_run):
    cfg, out, report = tiny_run
    conf = json.loads((out / "config.json").read_text())
    assert conf["experiment"]["motions"] == TINY["motions"] and conf["seeds"] == [0]
    assert conf["versions"]["torch"]
    assert json.loads((out / "metrics.json").read_text())["sets"].keys() == report["sets"].keys()
    assert set(report["sets"]) == {"test_rearranged", "test_cones", "test_cones_sparse", "train"}
    for name in (
        "curves_test_cones",
        "curves_test_rearranged",
        "curves_train",
        "nll_histogram",
        "reconstructions",
        "latent_map",
        "drives",
        "rule_scatter",
        "ttc_histograms",
        "curve_fan_familiar",
        "curve_fan_unfamiliar",
        "curves_footnote_test_cones",  # the paper footnote's reading, per set
        "learning_curves",  # every checkpoint's training, its kept epoch marked
    ):
        assert (out / "figures" / f"{name}.png").stat().st_size > 1000, name
    assert "curves_footnote_test_cones_unfamiliar" not in report["figures"]  # per set only
    table = (out / "table.md").read_text()
    for method in (
        "Deterministic",
        "BBB + VAE",
        "Bootstrap + VAE",
        "Concrete dropout + VAE",
        "Deterministic (recon-trained) + VAE",
        "NLL",
        "Deterministic + NLL",
    ):
        assert f"| {method} |" in table, method
    # how each model's training ended, read from its checkpoint: 1 epoch of a cap of 1
    training = report["training"]
    assert set(training) == {
        f"seed_0/{m}" for m in ("vae", *cfg.families, "deterministic-recon")
    }
    for rec in training.values():
        assert rec["epochs_run"] == rec["epochs"] == 1 and rec["best_epoch"] == 1
        assert rec["stopped_early"] is False and rec["seconds"] > 0
    assert "seed_0/vae 1/1 (best 1)" in table
    csv_rows = (out / "metrics.csv").read_text().splitlines()
    assert csv_rows[0].startswith("set,method,seed,averted@50%")
    assert len(csv_rows) == 1 + 4 * 11  # 4 sets x 11 methods x 1 seed


def test_tables_are_computed_from_the_stored_predictions(tiny_run):
    cfg, out, report = tiny_run
    run = Run(cfg, out)
    r = read_result(run.prediction(0, "test_cones", "bbb+vae"))
    assert r["ttc_mean"].shape == r["ttc_std"].shape == (TINY["test_motions"],)
    assert np.all(r["ttc_std"] >= 0) and np.all((r["ttc_mean"] > 0) & (r["ttc_mean"] <= 4))
    curve = sweep("uncertainty", r["collided"], ttc_mean=r["ttc_mean"], ttc_std=r["ttc_std"])
    stored = Curve.from_dict(report["sets"]["test_cones"]["curves"]["bbb+vae"][0])
    np.testing.assert_allclose(stored.averted, curve.averted)
    row = next(
        x for x in report["sets"]["test_cones"]["table"]["rows"] if x["method"] == "BBB + VAE"
    )
    np.testing.assert_allclose(row["averted"], 100 * curve.averted_at())


def test_deterministic_plus_nll_thresholds_come_from_the_training_environment(tiny_run):
    cfg, out, report = tiny_run
    run = Run(cfg, out)
    tr = {k: read_result(run.prediction(0, "train", k)) for k in ("deterministic", "nll")}
    betas = sweep(
        "deterministic+nll",
        tr["deterministic"]["collided"],
        ttc_mean=tr["deterministic"]["ttc_mean"],
        nll=tr["nll"]["nll"],
    ).betas
    # and the two trivial rules (never / always intervene), so every test curve spans 0-1
    betas = np.vstack([betas, [[-np.inf, np.inf], [np.inf, np.inf]]])
    te = {k: read_result(run.prediction(0, "test_cones", k)) for k in ("deterministic", "nll")}
    want = evaluate_at(
        "deterministic+nll",
        betas,
        te["deterministic"]["collided"],
        ties="mean",
        ttc_mean=te["deterministic"]["ttc_mean"],
        nll=te["nll"]["nll"],
    )
    got = Curve.from_dict(report["sets"]["test_cones"]["curves"]["deterministic+nll"][0])
    np.testing.assert_allclose(got.autonomy, want.autonomy)
    np.testing.assert_allclose(got.averted, want.averted)


def test_mcmc_row_reports_diagnostics_on_its_subset(tiny_run):
    _, _, report = tiny_run
    sub = report["sets"]["test_cones"]["subsets"]["deterministic+vae-mcmc"]
    m = sub["seed_0"]
    assert sub["label"] == "Deterministic + VAE (MCMC)"
    assert m["motions"] == 1 and m["seconds_per_image"] > 0 and m["r_hat_max"] >= 1.0
    assert m["amortized_same_motions"]["n_motions"] == 1


def test_rerun_skips_every_finished_stage(tiny_run):
    cfg, out, _ = tiny_run
    before = _mtimes(out)
    reproduce(cfg, out, workers=1, progress=False)
    assert _mtimes(out) == before


def test_report_only_runs_no_stage_even_where_a_stage_would_redo_work(tiny_run, tmp_path):
    """--report-only rewrites the report from the files: a lost prediction stays lost (a plain
    rerun would predict it again), and a folder of no run is refused."""
    cfg, out, report = tiny_run
    run = Run(cfg, out)
    path = run.prediction(0, "test_rearranged", "bbb+vae")
    keep = path.read_bytes()
    path.unlink()
    try:
        before = _mtimes(out)
        again = reproduce(cfg, out, workers=1, progress=False, report_only=True)
        assert _mtimes(out) == before and not path.exists()  # no data, model or prediction
        rows = again["sets"]["test_rearranged"]["table"]["rows"]
        assert "BBB + VAE" not in {r["method"] for r in rows}
    finally:
        path.write_bytes(keep)
        reproduce(cfg, out, workers=1, progress=False, report_only=True)  # as it was
    with pytest.raises(ValueError, match="report-only"):
        reproduce(cfg, tmp_path / "empty", workers=1, progress=False, report_only=True)


def test_a_lost_prediction_is_redone_alone_and_identically(tiny_run):
    cfg, out, _ = tiny_run
    run = Run(cfg, out)
    path = run.prediction(0, "test_rearranged", "bootstrap+vae")
    old = read_result(path)
    path.unlink()
    before = _mtimes(out)
    reproduce(cfg, out, workers=1, progress=False)
    after = _mtimes(out)
    assert {p for p in after if after[p] != before.get(p)} == {path}
    new = read_result(path)
    for key in ("ttc_mean", "ttc_std", "mean_probs", "index"):
        np.testing.assert_array_equal(new[key], old[key])


def test_a_folder_of_other_settings_is_refused(tiny_run, tmp_path):
    cfg, out, _ = tiny_run
    other = load_experiment(TINY_EXPERIMENT, "quick", {**TINY, "samples": 4})
    with pytest.raises(ValueError, match="samples"):
        reproduce(other, out, workers=1, progress=False)


def test_cli_lists_experiments_and_rejects_unknown_names(tmp_path):
    cli = [sys.executable, "-m", "ppl_ood.cli", "reproduce"]
    p = subprocess.run([*cli, "--list"], capture_output=True, text=True)
    assert p.returncode == 0 and "textures" in p.stdout and "building" in p.stdout
    p = subprocess.run([*cli, "texturez", "--out", str(tmp_path)], capture_output=True, text=True)
    assert p.returncode == 2 and "textures" in p.stderr
    p = subprocess.run(
        [*cli, "textures", "--preset", "huge", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 2 and "quick" in p.stderr


def test_a_test_environment_that_is_also_trained_on_is_refused(tmp_path):
    src = load_experiment("textures", "quick").source
    text = open(src).read().replace("test_envs = [\"test\", ", "test_envs = [\"train_a\", ")
    mine = tmp_path / "leaky.toml"
    mine.write_text(text)
    with pytest.raises(ValueError, match="test_envs must be other environments"):
        load_experiment(mine, "quick")


def test_tables_by_cause_restrict_the_crashes_not_the_autonomy(tiny_run):
    cfg, out, report = tiny_run
    d = report["sets"]["test_cones"]
    assert set(d["by_cause"]) == {"unfamiliar", "other"} and d["unfamiliar_objects"]
    run = Run(cfg, out)
    r = read_result(run.prediction(0, "test_cones", "bbb+vae"))
    crashed = r["collided"][:, 7].astype(bool)
    cone = np.isin(r["hit_index"], d["unfamiliar_objects"])
    assert d["by_cause"]["unfamiliar"]["crashes_2s"] == int((crashed & cone).sum())
    assert d["by_cause"]["other"]["crashes_2s"] == int((crashed & ~cone).sum())
    if (crashed & cone).any():
        want = sweep("uncertainty", crashed & cone, ttc_mean=r["ttc_mean"], ttc_std=r["ttc_std"])
        got = Curve.from_dict(d["by_cause"]["unfamiliar"]["curves"]["bbb+vae"][0])
        np.testing.assert_allclose(got.averted, want.averted)
        np.testing.assert_allclose(got.autonomy, want.autonomy)  # over all motions
    assert "by_cause" not in report["sets"]["test_rearranged"]  # nothing unfamiliar there


def test_reproduce_finds_a_user_scenario_with_scenarios_dir(tmp_path, monkeypatch, capsys):
    from test_cli_data import README_TOML  # the docs' garage scenario

    from ppl_ood.sim.scenarios import ENV_VAR

    monkeypatch.delenv(ENV_VAR, raising=False)
    scen = tmp_path / "scen"
    scen.mkdir()
    (scen / "garage.toml").write_text(README_TOML)
    src = open(load_experiment("building", "quick").source).read()
    mine = tmp_path / "garage_exp.toml"
    mine.write_text(src.replace('scenario = "building"', 'scenario = "garage"'))
    with pytest.raises(ValueError, match="garage"):
        load_experiment(mine, "quick")  # not found without the folder
    cfg = load_experiment(mine, "quick", scenarios_dirs=[scen])
    assert cfg.scenario == "garage" and cfg.scenarios_dirs == (str(scen.resolve()),)
    # the option on the command line: an unknown preset fails after the scenario was found
    argv = ["reproduce", str(mine), "--preset", "huge", "--scenarios-dir", str(scen),
            "--out", str(tmp_path / "run")]  # fmt: skip
    assert cli_main(argv) == 2 and "unknown name 'huge'" in capsys.readouterr().err
    nope = ["reproduce", str(mine), "--preset", "quick", "--scenarios-dir", str(tmp_path / "nope"),
            "--out", str(tmp_path / "run")]  # fmt: skip
    assert cli_main(nope) == 2
    assert "--scenarios-dir" in capsys.readouterr().err


def test_a_finished_run_is_extended_by_smc_rows_sharing_one_sampler_run(
    tiny_run, tmp_path, monkeypatch
):
    """Adding an encoder to a finished run computes only its rows; the families share draws."""
    import shutil

    import ppl_ood.experiment.evaluate as evaluate

    cfg, out, _ = tiny_run
    folder = tmp_path / "run"
    shutil.copytree(out, folder)
    before = _mtimes(folder)
    smc = {"families": ["deterministic", "bbb"], "motions": 6, "mode_steps": 3,
           "num_particles": 4}  # fmt: skip
    extended = load_experiment(
        TINY_EXPERIMENT, "quick", {**TINY, "encoders": {**TINY["encoders"], "smc": smc}}
    )
    monkeypatch.setattr(evaluate, "MIN_SUBSET_TABLE", 5)  # a table even for 6 motions
    report = reproduce(extended, folder, workers=1, progress=False)
    after = _mtimes(folder)
    assert all(after[p] == t for p, t in before.items())  # nothing recomputed
    run = Run(extended, folder)
    new = {p for p in after if p not in before}
    rows = [r for r in run.subset_rows() if r.encoder == "smc"]
    assert {r.key for r in rows} == {"deterministic+vae-smc", "bbb+vae-smc"}
    preds = {run.prediction(0, s, r) for s in extended.eval_sets for r in rows}
    cache = set((folder / "seed_0" / "encoder_cache" / "smc").glob("*.safetensors"))
    assert preds | cache == new
    assert len(cache) == len(extended.eval_sets)  # one SMC run per set, read by both families
    det = read_result(run.prediction(0, "test_cones", rows[0]))
    bbb = read_result(run.prediction(0, "test_cones", rows[1]))
    assert len(det["index"]) == 6 and np.array_equal(det["log_evidence"], bbb["log_evidence"])
    (st,) = report["sets"]["test_cones"]["subset_tables"]
    assert st["motions"] == 6 and st["encoders"] == ["smc"]
    assert {"deterministic+vae", "deterministic+vae-smc", "bbb+vae-smc"} <= set(st["curves"])
    # the NLL rule on SMC's own -log p(x*), beside the IWAE NLL
    assert {"nll", "nll-smc"} <= set(st["curves"]) and "auroc_2s" in st["scores"]["nll-smc"][0]
    line = report["sets"]["test_cones"]["subsets"]["bbb+vae-smc"]["seed_0"]
    assert line["nll_median"] > 0 and "iwae_nll_median" in line
    table = (folder / "table.md").read_text()
    assert "the first 6 motions, with SMC" in table and "BBB + VAE (SMC)" in table


def test_the_device_check_compares_the_in_distribution_scores(tiny_run):
    """scripts/check_device.py's verdict: equal runs agree, a moved score beyond tolerance not."""
    import copy
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "check_device.py"
    spec = importlib.util.spec_from_file_location("check_device", path)
    check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check)
    _, _, report = tiny_run
    same = check.compare_runs(report, report)
    assert same["ok"] and same["max_diff"] == 0 and same["rows"]
    moved = copy.deepcopy(report)
    row = next(iter(moved["sets"]["train"]["scores"]))
    moved["sets"]["train"]["scores"][row][0]["auroc_2s"] += 2 * check.TOLERANCE
    assert not check.compare_runs(report, moved)["ok"]


def test_early_stopping_replayed_on_a_curve_says_what_a_smaller_patience_keeps(tiny_run):
    from ppl_ood.experiment.report import kept_epoch, patience_keeps_epoch

    curve = [5.0, 4.0, 4.5, 4.6, 3.0, 3.1, 3.2, 3.3]
    assert kept_epoch(curve, 2) == (2, 4)  # two epochs without a new best after epoch 2
    assert kept_epoch(curve, 3) == (5, 8)  # waits past the plateau, finds epoch 5
    assert kept_epoch(curve, 1) == (2, 3)
    ensemble = {"members": [{"val_losses": curve, "best_epoch": 4},
                            {"val_losses": [3.0, 2.0, 2.5], "best_epoch": 1}]}  # fmt: skip
    assert patience_keeps_epoch(ensemble, 3) == {"1": False, "2": False, "3": True}
    _, out, report = tiny_run
    rec = report["training"]["seed_0/vae"]
    assert rec["epochs_after_best"] == rec["epochs_run"] - rec["best_epoch"]
    assert "what early stopping threw away" in (out / "table.md").read_text()


# ------------------------------------------------------------- numerics pinned (issue 24, item 9)
#: The tiny run's scores as recorded, with the machine that recorded them. Rewrite it with
#: ``PPL_OOD_RECORD_TINY=1 pytest tests/test_experiment.py -k pinned`` after a change that is
#: meant to move the numerics, and say why in the commit message.
TINY_RECORD = Path(__file__).parent / "reference" / "tiny_scores.json"

#: The scores pinned, per set, row and seed (the counts must be equal exactly).
PINNED = ("auroc_2s", "aupr_2s", "brier_mean", "ece_mean", "ttc_std_mean")
COUNTS = ("n_motions", "n_crashes_2s")

#: Absolute tolerances. On the recording machine's numerics (``numerics_key``: CPU, torch's
#: kernels, oneDNN, threads) results are byte-identical run to run, so the scores must agree to
#: float precision. Elsewhere training sums in another order; the spread of the tiny run's scores
#: measured between this machine's AVX-512 and AVX2 code paths (docs/operations.md,
#: "Reproducibility") is well inside these bounds, which are loose on purpose: they catch a
#: change of numerics in kind (a broken loss, constant predictions), not one ulp.
SAME_MACHINE_ATOL = 1e-9
OTHER_MACHINE_ATOL = {"auroc_2s": 0.15, "aupr_2s": 0.15, "brier_mean": 0.05, "ece_mean": 0.1,
                      "ttc_std_mean": 0.05}  # fmt: skip


def _pinned_scores(out) -> dict:
    metrics = json.loads((out / "metrics.json").read_text())
    return {
        f"{set_name}/{row}/{i}": {k: entry[k] for k in (*PINNED, *COUNTS) if k in entry}
        for set_name, block in sorted(metrics["sets"].items())
        for row, per_seed in sorted(block["scores"].items())
        for i, entry in enumerate(per_seed)
    }


def test_the_tiny_runs_scores_are_pinned(tiny_run):
    """A change in numerics cannot pass unnoticed: the tiny run's scores against the record."""
    import os

    from ppl_ood.inference.precision import machine_record, numerics_key

    _, out, _ = tiny_run
    scores = _pinned_scores(out)
    if os.environ.get("PPL_OOD_RECORD_TINY"):
        record = {"machine": machine_record(), "scores": scores}
        TINY_RECORD.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
        pytest.skip(f"recorded {TINY_RECORD}")
    record = json.loads(TINY_RECORD.read_text())
    assert set(scores) == set(record["scores"]), "the run's sets or rows changed"
    same = numerics_key(record["machine"]) == numerics_key()
    where = f"{'same' if same else 'other'} numerics as the record's {record['machine']['cpu']}"
    worst = {}
    for key, got in scores.items():
        want = record["scores"][key]
        assert set(got) == set(want), f"{key}: scores {sorted(got)} against {sorted(want)}"
        for k in COUNTS:
            assert got.get(k) == want.get(k), f"{key} {k}: {got.get(k)} against {want.get(k)}"
        for k in set(PINNED) & set(got):
            tol = SAME_MACHINE_ATOL if same else OTHER_MACHINE_ATOL[k]
            diff = abs(got[k] - want[k])
            worst[k] = max(worst.get(k, 0.0), diff)
            assert diff <= tol, (
                f"{key} {k}: {got[k]:.6f} against the record's {want[k]:.6f} (tolerance {tol}, "
                f"{where})"
            )
    print("largest differences from the record:", json.dumps(worst))
