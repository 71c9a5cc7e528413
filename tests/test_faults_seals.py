"""Every file a run reads back is sealed and checked (issue 24, item 3).

Prediction and NLL files, drive results, ``config.json``, SMC caches and ``summary.json`` of
``ppl-ood drive`` were read back unchecked: an edit by hand changed a table, a seed list or a
log p(x*), and ``drive`` reported old numbers after its checkpoint was replaced. Each test here
failed on the code before the seals (said per test).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import warnings

import h5py
import numpy as np
import pytest
import torch
from faults import run, tree_sha

from ppl_ood.atomic import write_json_atomic, write_text_atomic
from ppl_ood.experiment import load_experiment, reproduce
from ppl_ood.experiment.evaluate import evaluate_run
from ppl_ood.experiment.layout import RunConfigError
from ppl_ood.experiment.run import Run
from ppl_ood.experiment.tasks import (
    ResultFileError,
    StaleResultWarning,
    read_result,
    write_result,
)
from ppl_ood.testing import TINY_EXPERIMENT, TINY_RUN

#: The smallest run with every kind of file: one family, with and without the VAE, the NLL
#: and one drive (about 15 s on one core).
SMALL = {**TINY_RUN, "families": ["deterministic"], "encoders": ["none", "amortized"],
         "recon_families": [], "drive_envs": ["test_cones"], "drive_steps": 3}  # fmt: skip


def _mode() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def _strict(text: str):
    """Parse JSON refusing NaN and Infinity (what a strict reader does)."""

    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sealed_run")
    cfg = load_experiment(TINY_EXPERIMENT, "quick", SMALL)
    report = reproduce(cfg, out, workers=1, progress=False)
    return cfg, out, report


def _h5_mtimes(root):
    return {p: p.stat().st_mtime_ns for p in root.rglob("*.h5")}


# ----------------------------------------------------------------------------- result files
def test_an_edited_prediction_is_refused_by_the_report_and_recomputed_by_a_rerun(small_run):
    """A prediction file edited by hand was used by the rerun's table (Deterministic 40.0 ->
    100.0). Now the report refuses it naming the file, and a rerun says so and recomputes it."""
    cfg, out, report = small_run
    path = Run(cfg, out).prediction(0, "test_cones", "deterministic")
    orig = read_result(path)
    with h5py.File(path, "r+") as f:
        f["ttc_mean"][...] = 4.0  # "the car is always safe"
    with pytest.raises(ResultFileError, match="does not match its content_sha256") as err:
        reproduce(cfg, out, workers=1, progress=False, report_only=True)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    r = Run(cfg, out, workers=1, progress=False)
    with pytest.warns(StaleResultWarning, match=re.escape(str(path)) + ".*recomputing it"):
        r.predict(0)  # the stage a rerun of `reproduce` runs
    new = read_result(path)
    for key in ("ttc_mean", "ttc_std", "mean_probs", "index"):
        np.testing.assert_array_equal(new[key], orig[key])
    table = evaluate_run(r)["test_cones"]["table"]
    assert json.loads(json.dumps(table)) == report["sets"]["test_cones"]["table"]


@pytest.mark.parametrize("damage", ["truncated", "unsealed", "extra_rows"])
def test_a_damaged_prediction_is_not_done_for_the_stage(small_run, damage):
    """`ttc_mean` truncated to 5 of 24 values still gave a table, exit 0; a file without a seal
    (written before seals existed) was trusted. Now the stage recomputes it, and nothing else."""
    cfg, out, _ = small_run
    r = Run(cfg, out, workers=1, progress=False)
    path = r.prediction(0, "test_rearranged", "deterministic+vae")  # 24 motions
    orig = read_result(path)
    with h5py.File(path, "r+") as f:
        if damage == "truncated":
            short = f["ttc_mean"][:5]
            del f["ttc_mean"]
            f["ttc_mean"] = short
        elif damage == "unsealed":
            del f.attrs["content_sha256"]
        else:  # a dataset grown by a row
            grown = np.concatenate([f["ttc_std"][()], [0.5]])
            del f["ttc_std"]
            f["ttc_std"] = grown
    with pytest.raises(ResultFileError, match=re.escape(str(path))):
        read_result(path)
    before = _h5_mtimes(out)
    with pytest.warns(StaleResultWarning, match=re.escape(str(path))):
        r.predict(0)
    after = _h5_mtimes(out)
    assert {p for p in after if after[p] != before.get(p)} == {path}
    np.testing.assert_array_equal(read_result(path)["ttc_mean"], orig["ttc_mean"])


def test_a_result_whose_datasets_disagree_with_index_is_refused_even_when_sealed(tmp_path):
    """The length check stands beside the seal: rows that do not match ``index`` are refused
    (before, `read_result` returned them and the curves were computed on mismatched rows)."""
    path = tmp_path / "r.h5"
    write_result(path, {"index": np.arange(4), "ttc_mean": np.ones(3)}, {"seed": 0}, 1.0)
    with pytest.raises(ResultFileError, match=r"\['ttc_mean'\] do not hold one row per motion"):
        read_result(path)
    write_result(path, {"index": np.arange(4), "ttc_mean": np.ones(4)}, {"seed": 0}, 1.0)
    assert read_result(path)["seconds"] == 1.0


# ----------------------------------------------------------------------------- config.json
def test_an_edited_config_json_is_refused_naming_the_file_and_the_fix(small_run):
    """`seeds` edited to [0, 1, 2] made the report say "Seeds: [0, 1, 2]" from seed 0 alone
    (and the by_cause section vanished). Now config.json is sealed: the edit is refused, and
    the fix the message names (remove it and rerun) keeps every finished file."""
    cfg, out, _ = small_run
    conf = out / "config.json"
    doc = json.loads(conf.read_text())
    assert doc["content_sha256"]
    doc["seeds"] = [0, 1, 2]
    conf.write_text(json.dumps(doc))
    with pytest.raises(RunConfigError, match="remove it and rerun") as err:
        reproduce(cfg, out, workers=1, progress=False, report_only=True)
    assert str(conf) in str(err.value) and "does not match" in str(err.value)
    conf.unlink()  # the fix the message names, then the stages of a rerun of `reproduce`
    before = _h5_mtimes(out)
    r = Run(cfg, out, workers=1, progress=False)
    r.write_config()
    r.train(0)
    r.predict(0)
    assert _h5_mtimes(out) == before and r.all_seeds() == [0]
    assert json.loads(conf.read_text())["seeds"] == [0]
    assert "by_cause" in evaluate_run(r)["test_cones"]


def test_the_report_claims_no_seed_whose_predictions_it_did_not_read(small_run):
    """An unsealed config.json (written before the seal) claiming seeds [0, 1, 2] gave a report
    of seed 0 titled "Seeds: [0, 1, 2]"; now the report cross-checks the prediction files."""
    cfg, out, _ = small_run
    conf = out / "config.json"
    keep = conf.read_bytes()
    doc = json.loads(keep)
    del doc["content_sha256"]
    doc["seeds"] = [0, 1, 2]
    conf.write_text(json.dumps(doc))
    try:
        with pytest.raises(ValueError, match=r"lists seed\(s\) \[1, 2\] as finished") as err:
            reproduce(cfg, out, workers=1, progress=False, report_only=True)
        assert str(conf) in str(err.value)
    finally:
        conf.write_bytes(keep)


def test_a_prediction_of_another_seed_is_refused(small_run, tmp_path):
    """A file copied from another seed's folder was read as this seed's predictions."""
    cfg, out, _ = small_run
    r = Run(cfg, out)
    path = r.prediction(0, "test_rearranged", "deterministic")
    keep = path.read_bytes()
    arrays = read_result(path)
    seconds = arrays.pop("seconds")
    from ppl_ood.experiment.tasks import stored_request

    write_result(path, arrays, stored_request(path) | {"seed": 7}, seconds)
    try:
        with pytest.raises(ValueError, match="holds predictions of seed 7"):
            reproduce(cfg, out, workers=1, progress=False, report_only=True)
    finally:
        path.write_bytes(keep)


# ----------------------------------------------------------------------------- SMC cache
def test_an_edited_timings_json_is_not_used(tmp_path):
    """timings.json was read unsealed: an edit put any wall time into the report."""
    from ppl_ood.experiment.layout import RunLayout

    run = RunLayout(tmp_path, "textures", ("train_a",))
    run.record_time("train", 10.0)
    run.record_time("train", 5.0)
    assert run.timings() == {"train": 15.0}
    path = tmp_path / "timings.json"
    path.write_text(path.read_text().replace("15.0", "1e9"))
    with pytest.warns(UserWarning, match="timings.json: does not match its content_sha256"):
        assert run.timings() == {}
    with pytest.warns(UserWarning):
        run.record_time("report", 2.0)  # counted again from this run, sealed again
    assert run.timings() == {"report": 2.0}


@pytest.fixture(scope="module")
def smc_setup():
    from ppl_ood.models.vae import VAE

    torch.manual_seed(0)
    vae = VAE(latent_dim=4, channels=(4, 8, 8)).eval()
    return vae, torch.rand(3, 3, 36, 64)


@pytest.mark.parametrize("damage", ["log_evidence", "nan_z", "short_z", "unsealed"])
def test_a_bad_smc_cache_is_recomputed_and_replaced(smc_setup, tmp_path, damage):
    """An SMC cache's `log_evidence` edited to 12345 was copied into the output as log p(x*);
    NaN or wrong-size z gave a traceback. Now the cache is sealed and its tensors checked; a
    bad one is recomputed and replaced, with a warning naming it."""
    from safetensors.torch import load_file, save_file

    from ppl_ood.config import arrays_sha256
    from ppl_ood.inference.encoders import BadCacheWarning, get_encoder

    vae, images = smc_setup
    opts = {"cache_dir": tmp_path, "mode_steps": 5, "num_particles": 8}
    first = get_encoder("smc", **opts).draw(vae, images, 4, seed=0)
    (cached,) = tmp_path.glob("smc-*.safetensors")
    assert cached.stat().st_mode & 0o777 == _mode()
    from safetensors import safe_open

    with safe_open(str(cached), framework="pt") as f:
        seal = f.metadata()  # the file's own seal, kept by an edit by hand
    t = load_file(str(cached))
    if damage == "log_evidence":  # edited by hand: the seal no longer matches
        t["log_evidence"] = torch.full_like(t["log_evidence"], 12345.0)
    elif damage == "nan_z":  # resealed: the finiteness check refuses it
        t["z"][0, 0, 0] = float("nan")
    elif damage == "short_z":  # resealed: the shape check refuses it
        t["z"] = t["z"][:, :2].contiguous()
    if damage in ("nan_z", "short_z"):
        seal = {"content_sha256": arrays_sha256({}, {k: v.numpy() for k, v in t.items()})}
    save_file(t, str(cached), metadata=None if damage == "unsealed" else seal)
    with pytest.warns(BadCacheWarning, match=f"{cached.name}.*recomputing"):
        again = get_encoder("smc", **opts).draw(vae, images, 4, seed=0)
    assert torch.equal(again.z, first.z)
    assert torch.equal(again.diagnostics["log_evidence"], first.diagnostics["log_evidence"])
    fixed = load_file(str(cached))  # replaced: read back without a warning
    assert torch.equal(fixed["z"], first.z.cpu())
    with warnings.catch_warnings():
        warnings.simplefilter("error", BadCacheWarning)
        assert torch.equal(get_encoder("smc", **opts).draw(vae, images, 4, seed=0).z, first.z)


# ----------------------------------------------------------------------------- drives
def _drive(made, predictor, out, *extra):
    return ["drive", "--scenario", "textures", "--env", "train_a", "--vae", made["vae"],
            "--predictor", predictor, "--encoder", "none", "--steps", "3", "--candidates", "2",
            "--samples", "2", "--every", "2", "--no-progress", "--out", out, *extra]  # fmt: skip


def test_a_replaced_checkpoint_drives_again(made, capsys, tmp_path):
    """After the checkpoint was replaced by another model, `drive` skipped both drives and
    reported old numbers (its settings held paths). Now they name the checkpoints by hash."""
    ck, out = tmp_path / "det", tmp_path / "d"
    shutil.copytree(made["det"], ck)
    assert run(_drive(made, ck, out), capsys)[0] == 0
    gif = out / "train_a_none.gif"
    first = json.loads((out / "summary.json").read_text())["drives"][0]
    stamp = gif.stat().st_mtime_ns
    assert run(_drive(made, ck, out), capsys)[0] == 0 and gif.stat().st_mtime_ns == stamp
    other = tmp_path / "det2"
    assert run(["train", "predictor", "--family", "deterministic", "--data", made["data"],
                "--epochs", "1", "--batch-size", "16", "--seed", "1", "--no-progress",
                "--out", other], capsys)[0] == 0  # fmt: skip
    shutil.rmtree(ck)
    shutil.copytree(other, ck)  # the same path, another model
    assert run(_drive(made, ck, out), capsys)[0] == 0
    assert gif.stat().st_mtime_ns != stamp
    now = json.loads((out / "summary.json").read_text())["drives"][0]
    assert now["settings"]["predictor_sha256"] != first["settings"]["predictor_sha256"]


def test_summary_json_is_strict_sealed_and_an_edit_is_not_trusted(made, capsys, tmp_path):
    """`summary.json` held bare `NaN` (not JSON: a drive of no metre), and an edited one gave a
    `KeyError` traceback. Now it is strict JSON and sealed; an edited one is driven again."""
    out = tmp_path / "d"
    always_stop = ["--threshold", "100"]  # every decision asks for help: 0 m driven
    assert run(_drive(made, made["det"], out, *always_stop), capsys)[0] == 0
    doc = _strict((out / "summary.json").read_text())
    assert doc["drives"][0]["distance_m"] == 0 and doc["drives"][0]["crashes_per_100m"] is None
    del doc["drives"][0]["env"]  # keep its (now wrong) seal
    (out / "summary.json").write_text(json.dumps(doc))
    code, err = run(_drive(made, made["det"], out, *always_stop), capsys)
    assert code == 0 and "summary.json: does not match its content_sha256" in err
    assert "driving every environment again" in err
    again = _strict((out / "summary.json").read_text())
    assert again["drives"][0]["env"] == "train_a" and again["content_sha256"]


def test_drive_out_may_not_be_a_checkpoint_folder(made, capsys):
    """`drive --out` could be its own predictor folder (the animations and summary written
    among the checkpoint's files). Now an --out that is, lies in or holds one is refused."""
    before = tree_sha(made["det"]), tree_sha(made["vae"])
    for out, what in ((made["det"], "is the input --predictor"),
                      (made["vae"] / "drives", "lies inside the input --vae"),
                      (made["root"], "contains the input --predictor")):  # fmt: skip
        code, err = run(_drive(made, made["det"], out), capsys)
        assert code == 2 and f"--out: {out} {what}" in err, err
    assert (tree_sha(made["det"]), tree_sha(made["vae"])) == before
    assert not (made["vae"] / "drives").exists()


# ----------------------------------------------------------------------------- the writer
def test_json_is_strict_and_files_get_the_mode_open_gives(made, tmp_path):
    """Checkpoints were written mode 0600 (mkstemp's), data files 0644; JSON could hold NaN.
    Now every atomically written file gets 0666 less the umask, and JSON is strict."""
    path = write_json_atomic(tmp_path / "x.json", {"a": float("nan"), "b": [float("inf"), 1.5]})
    assert _strict(path.read_text()) == {"a": None, "b": ["inf", 1.5]}
    assert path.stat().st_mode & 0o777 == _mode()
    assert write_text_atomic(tmp_path / "t.txt", "x").stat().st_mode & 0o777 == _mode()
    for f in ("model.safetensors", "meta.json"):
        assert (made["det"] / f).stat().st_mode & 0o777 == _mode(), f


def test_a_request_without_a_vae_ignores_decode(tmp_path):
    """Rows without a VAE decode nothing: their requests drop ``decode``, and files written
    before they did (with ``decode`` in the request) are still the run's own."""
    from ppl_ood.experiment.tasks import result_done, write_result

    arrays = {"index": np.arange(3), "ttc_mean": np.zeros(3)}
    old = {"vae_sha256": None, "decode": "sample", "seed": 0}
    write_result(tmp_path / "none.h5", arrays, old, 1.0)
    assert result_done(tmp_path / "none.h5", {"vae_sha256": None, "seed": 0})
    assert result_done(tmp_path / "none.h5", {"vae_sha256": None, "decode": "mean", "seed": 0})
    assert not result_done(tmp_path / "none.h5", {"vae_sha256": None, "seed": 1})
    with_vae = {"vae_sha256": "ab", "decode": "sample", "seed": 0}
    write_result(tmp_path / "vae.h5", arrays, with_vae, 1.0)
    assert not result_done(tmp_path / "vae.h5", {**with_vae, "decode": "mean"})  # it decodes
    assert result_done(tmp_path / "vae.h5", with_vae)
