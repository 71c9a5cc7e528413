"""Resume only what it is, inputs that share motions, and the CLI's weak findings (issue 24).

Every test here failed on the code before its fix: ``--resume`` that turned a predictor's resume
state into a VAE, replaced a finished checkpoint of other settings or continued a run without
its request (or with it edited); two files of one environment and seed trained together;
tracebacks (a bad ``rng.torch``, ``--lr 1e30``, a deeply nested ``meta.json``); ``--device
cuda:abc`` passing the name check; ``generate --resume`` shrinking a finished file; ``predict
--out newdir/`` writing a file ``newdir``; ``--env a --env b`` keeping ``b``.
"""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from faults import _predict, run, tree_sha

from ppl_ood.checkpoint import CheckpointError, load_checkpoint, read_metadata, save_checkpoint
from ppl_ood.cli import build_parser, main


def _train_det(made, out, *extra):
    return ["train", "predictor", "--family", "deterministic", "--data", made["data"],
            "--batch-size", "16", "--no-progress", "--out", out, *extra]  # fmt: skip


def _interrupted(made, tmp_path, name="det"):
    """A copy of the 1-epoch predictor as if killed after its first epoch (no meta.json)."""
    ck = tmp_path / name
    shutil.copytree(made["det"], ck)
    (ck / "meta.json").unlink()
    (ck / "model.safetensors").unlink()
    return ck


def _parse_error(argv, capsys):
    """(exit status, stderr) of a command line that argparse refuses."""
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in argv])
    return exc.value.code, capsys.readouterr().err


# --------------------------------------------------------------------- item 4: resume
def test_a_resume_state_is_never_an_out(made, capsys, tmp_path):
    """`train vae --resume --out ck/det/resume` turned a predictor's resume state into a VAE."""
    det = tmp_path / "det"
    shutil.copytree(made["det"], det)
    before = tree_sha(det)
    for extra in (["--resume"], ["--overwrite"], []):
        code, err = run(["train", "vae", "--data", made["data"], "--epochs", "1", "--out",
                         det / "resume", *extra], capsys)  # fmt: skip
        assert code == 2 and "is the resume state of the training run in" in err
        assert "Traceback" not in err
    ck = _interrupted(made, tmp_path, "run")  # its resume/ beside a request, no meta.json yet
    code, err = run(_train_det(made, ck / "resume", "--epochs", "1", "--resume"), capsys)
    assert code == 2 and "is the resume state" in err
    code, err = run(_train_det(made, det / "inner", "--epochs", "1"), capsys)
    assert code == 2 and "lies inside the checkpoint" in err
    assert tree_sha(det) == before and not (det / "inner").exists()


def test_resume_continues_only_a_run_of_the_same_kind_and_family(made, capsys, tmp_path):
    """A predictor's resume state was taken up by `train vae --resume --force-resume`.

    (It failed only inside the training, after this run's request had replaced the other's.)
    """
    ck = _interrupted(made, tmp_path)
    before = tree_sha(ck)
    code, err = run(["train", "vae", "--data", made["data"], "--epochs", "2", "--batch-size",
                     "16", "--no-progress", "--resume", "--force-resume", "--out", ck], capsys)
    assert code == 2 and "resume state of a 'family:deterministic' run, not of a 'vae'" in err
    code, err = run(["train", "predictor", "--family", "bbb", "--data", made["data"], "--epochs",
                     "2", "--batch-size", "16", "--no-progress", "--resume", "--force-resume",
                     "--out", ck], capsys)  # fmt: skip
    assert code == 2 and "not of a 'family:bbb' run" in err
    assert tree_sha(ck) == before  # the request of the run there is not rewritten either


def test_resume_never_replaces_a_finished_checkpoint_of_other_settings(made, capsys, tmp_path):
    """A finished checkpoint without resume/ was retrained by `--resume --lr 0.01`, silently."""
    ck = tmp_path / "det"
    shutil.copytree(made["det"], ck)
    shutil.rmtree(ck / "resume")
    before = tree_sha(ck)
    for force in ([], ["--force-resume"]):  # nothing to continue: forcing does not replace it
        code, err = run(_train_det(made, ck, "--epochs", "1", "--resume", "--lr", "0.01", *force),
                        capsys)  # fmt: skip
        assert code == 2 and "train_config.lr: was 0.001, now 0.01" in err
        assert "pass --overwrite (instead of --resume) to replace it" in err
    code, err = run(_train_det(made, ck, "--epochs", "1", "--resume", "--overwrite"), capsys)
    assert code == 2 and "--overwrite and --resume: pass one" in err
    assert tree_sha(ck) == before
    assert run(_train_det(made, ck, "--epochs", "1", "--lr", "0.01", "--overwrite"), capsys)[0] == 0
    assert read_metadata(ck)["train_config"]["lr"] == 0.01


def test_resume_without_its_request_file_is_refused(made, capsys, tmp_path):
    """Without train_request.json, `--resume --lr 0.01` continued an lr 0.001 run."""
    ck = _interrupted(made, tmp_path)
    (ck / "train_request.json").unlink()
    before = tree_sha(ck)
    code, err = run(_train_det(made, ck, "--epochs", "2", "--resume", "--lr", "0.01"), capsys)
    assert code == 2 and "no train_request.json" in err and "cannot be checked" in err
    assert "pass --overwrite (instead of --resume) to train it again from the start" in err
    assert tree_sha(ck) == before
    finished = tmp_path / "finished"  # the same for a finished checkpoint
    shutil.copytree(made["det"], finished)
    (finished / "train_request.json").unlink()
    code, err = run(_train_det(made, finished, "--epochs", "1", "--resume"), capsys)
    assert code == 2 and "holds a finished checkpoint but no train_request.json" in err
    # --overwrite starts again, and drops the old run's resume state first
    assert run(_train_det(made, ck, "--epochs", "1", "--lr", "0.01", "--overwrite"), capsys)[0] == 0
    request = json.loads((ck / "train_request.json").read_text())
    assert request["train_config"]["lr"] == 0.01
    assert read_metadata(ck / "resume")["train_config"]["lr"] == 0.01


def test_an_edited_request_file_is_refused_like_a_missing_one(made, capsys, tmp_path):
    """train_request.json was read unsealed: edited to say lr 0.01, it let an lr 0.001 run go on."""
    ck = _interrupted(made, tmp_path)
    side = ck / "train_request.json"
    request = json.loads(side.read_text())
    request["train_config"]["lr"] = 0.01  # the seal left as it was
    side.write_text(json.dumps(request))
    before = tree_sha(ck)
    code, err = run(_train_det(made, ck, "--epochs", "2", "--resume", "--lr", "0.01"), capsys)
    assert code == 2 and "does not match its content_sha256" in err and str(side) in err
    assert tree_sha(ck) == before


def test_a_damaged_rng_state_in_a_resume_state_is_refused(made, capsys, tmp_path):
    """A bad `rng.torch` in a resume state gave a traceback (RuntimeError in set_rng_state)."""
    ck = _interrupted(made, tmp_path)
    tensors, meta = load_checkpoint(ck / "resume")
    for bad in (torch.zeros(10, dtype=torch.uint8), torch.zeros(5056)):  # resealed each time
        tensors["rng.torch"] = bad
        save_checkpoint(ck / "resume", tensors, {k: meta[k] for k in (
            "kind", "target_kind", "record", "train_config", "bad_epochs", "finished")})
        before = tree_sha(ck)
        code, err = run(_train_det(made, ck, "--epochs", "1", "--resume"), capsys)
        assert code == 2 and "Traceback" not in err
        assert f"the resume state {ck / 'resume'} is damaged" in err and "--overwrite" in err
        assert tree_sha(ck) == before


# --------------------------------------------------------------------- item 5: overlap
def test_files_that_share_motions_are_refused(made, capsys, tmp_path):
    """Two files of one environment and seed (12 and 40 motions) trained together."""
    from ppl_ood.data.generate import generate_env
    from ppl_ood.data.storage import read_motions
    from ppl_ood.sim.scenarios import get_env

    short = tmp_path / "short.h5"
    generate_env(get_env("textures", "train_a"), 12, 0, short, progress=False)
    assert (read_motions(short).actions == read_motions(made["data"]).actions[:12]).all()
    code, err = run(["train", "vae", "--data", made["data"], short, "--epochs", "1",
                     "--out", tmp_path / "v"], capsys)  # fmt: skip
    assert code == 2 and "share motions" in err and "textures/train_a" in err
    assert str(short) in err and not (tmp_path / "v").exists()


def test_which_files_share_motions():
    """The rule of the overlap check: one scenario, environment, seed and spawn-key stream."""
    from ppl_ood.data.identity import shares_motions

    whole = {"scenario": "s", "env_name": "e", "seed": 0, "spawn_key": "[7]", "n_shards": 2}
    assert shares_motions(whole, {**whole, "n_shards": 5})  # 2 or 5 shards: shard 0 in both
    assert not shares_motions(whole, {**whole, "seed": 1})
    assert not shares_motions(whole, {**whole, "env_name": "f"})
    assert not shares_motions(whole, {**whole, "spawn_key": "[8]"})
    shard = {"scenario": "s", "env_name": "e", "seed": 0, "spawn_key": [7, 1]}
    assert shares_motions(whole, shard) and shares_motions(shard, whole)
    assert not shares_motions(whole, {**shard, "spawn_key": [7, 2]})  # not one of its shards
    assert not shares_motions(shard, {**shard, "spawn_key": [7, 0]})
    assert not shares_motions({"seed": 0}, {"seed": 0})  # no provenance: not compared


# --------------------------------------------------------------------- weak findings
@pytest.mark.parametrize("lr", ["1e30", "nan", "inf", "0", "-0.1", "abc"])
def test_lr_is_a_finite_number_in_its_range(made, capsys, tmp_path, lr):
    """`--lr 1e30` gave a FloatingPointError traceback after the data were read."""
    code, err = _parse_error(_train_det(made, tmp_path / "x", "--lr", lr), capsys)
    assert code == 2 and f"argument --lr: must be a finite number in (0, 1], got '{lr}'" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "x").exists()
    code, err = _parse_error(_train_det(made, tmp_path / "x", "--val-fraction", "1"), capsys)
    assert code == 2 and "argument --val-fraction: must be a finite number in (0, 1)" in err


def test_a_diverged_training_is_a_one_line_error(made, capsys, tmp_path, monkeypatch):
    """A training whose loss became NaN ended in a FloatingPointError traceback."""
    import ppl_ood.workflow as workflow

    def diverge(*args, **kwargs):
        raise FloatingPointError("train x: the training loss became nan in epoch 0; lower lr")

    monkeypatch.setattr(workflow, "train_from_files", diverge)
    code, err = run(_train_det(made, tmp_path / "x", "--epochs", "1"), capsys)
    assert code == 2 and err.startswith("ppl-ood train: error: train x: the training loss")


def test_a_deeply_nested_meta_json_is_refused_as_damaged(made, capsys, tmp_path):
    """A deeply nested meta.json raised RecursionError (a traceback) when read."""
    ck = tmp_path / "det"
    shutil.copytree(made["det"], ck)
    (ck / "meta.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(CheckpointError, match="nested too deeply"):
        read_metadata(ck)
    code, err = run(_predict({**made, "det": ck}, tmp_path / "p.json"), capsys)
    assert code == 2 and "nested too deeply" in err and "Traceback" not in err
    deep: dict = {"format_version": 1}  # parses, but deeper than any checkpoint's metadata
    node = deep
    for _ in range(200):
        node["x"] = {}
        node = node["x"]
    (ck / "meta.json").write_text(json.dumps(deep))
    with pytest.raises(CheckpointError, match="nested more than 64 levels"):
        read_metadata(ck)
    code, err = run(_train_det(made, ck, "--epochs", "1", "--overwrite"), capsys)
    assert code == 2 and "holds other files" in err  # the guard's look at it does not crash


@pytest.mark.parametrize("name", ["cuda:abc", "cuda:-1", "cuda:", "cuda:0x", "cuda:1.5"])
def test_a_device_name_is_checked_whole_before_any_work(made, capsys, tmp_path, name):
    """`--device cuda:abc` passed the name check (startswith cuda:) and started Ray."""
    from ppl_ood.inference.device import check_device_name
    from ppl_ood.inference.records import TrainConfig

    with pytest.raises(ValueError, match="--device: must be one of"):
        check_device_name(name)
    with pytest.raises(ValueError, match="device: must be cpu, cuda, cuda:K or auto"):
        TrainConfig(device=name)
    code, err = run(_train_det(made, tmp_path / "x", "--device", name, "--backend", "ray"),
                    capsys)  # fmt: skip
    assert code == 2 and "--device: must be one of" in err and not (tmp_path / "x").exists()
    assert check_device_name("cuda:1") == "cuda:1"


def test_generate_resume_never_shrinks_a_finished_file(capsys, tmp_path):
    """`generate --resume` with a smaller `--motions` shrank a finished file."""
    def gen(n, *extra):
        return ["generate", "--scenario", "textures", "--env", "train_a", "--motions", n,
                "--shard-size", "3", "--no-progress", "--out", tmp_path / "d", *extra]  # fmt: skip

    assert run(gen(6), capsys)[0] == 0
    final = tmp_path / "d" / "textures" / "train_a.h5"
    before = tree_sha(tmp_path / "d")
    code, err = run(gen(4, "--resume"), capsys)
    assert code == 2 and f"--motions: {final} is a finished file of 6 motions" in err
    assert "would shrink it to 4" in err and tree_sha(tmp_path / "d") == before
    assert run(gen(6, "--resume"), capsys)[0] == 0 and tree_sha(tmp_path / "d") == before


def test_predict_out_must_name_a_file(made, capsys, tmp_path):
    """`predict --out newdir/` wrote a file named `newdir`."""
    code, err = _parse_error(_predict(made, f"{tmp_path / 'newdir'}/"), capsys)
    assert code == 2 and "argument --out:" in err and "names a folder" in err
    assert "give a file name" in err and not (tmp_path / "newdir").exists()
    (tmp_path / "folder").mkdir()
    code, err = run(_predict(made, tmp_path / "folder"), capsys)
    assert code == 2 and "is a folder; predict writes one file: give a file name" in err
    assert list((tmp_path / "folder").iterdir()) == []


@pytest.mark.parametrize(
    "argv, option",
    [
        (["generate", "--env", "a", "--env", "b", "--motions", "3", "--out", "x"], "--env"),
        (["generate", "--motions", "3", "--motions", "4", "--out", "x"], "--motions"),
        (["generate", "--motions", "3", "--out", "x", "--resume", "--resume"], "--resume"),
        (["train", "vae", "--data", "a.h5", "--data", "b.h5", "--out", "x"], "--data"),
        (["predict", "--predictor", "p", "--data", "a.h5", "--out", "x.json", "--seed", "1",
          "--seed", "2"], "--seed"),  # fmt: skip
        (["show", "a.h5", "--out", "a.png", "--rows", "2", "--rows", "3"], "--rows"),
        (["reproduce", "textures", "--seeds", "1", "--seeds", "2"], "--seeds"),
        (["drive", "--scenario", "a", "--scenario", "b", "--env", "e", "--vae", "v",
          "--predictor", "p", "--out", "o"], "--scenario"),  # fmt: skip
    ],
)
def test_a_single_valued_option_given_twice_is_refused(capsys, tmp_path, argv, option):
    """`generate --env a --env b` silently kept only `b` (every single-valued option did)."""
    code, err = _parse_error(argv, capsys)
    assert code == 2 and f"argument {option}: given more than once" in err
    assert len(err.strip().splitlines()) == 1


def test_repeatable_options_still_repeat():
    """The options meant to repeat (append) accumulate as before."""
    parse = build_parser().parse_args
    args = parse(["train", "vae", "--data", "a.h5", "b.h5", "--out", "x", "--option", "a=1",
                  "--option", "b=2", "--plugin", "m1", "--plugin", "m2"])  # fmt: skip
    assert args.option == ["a=1", "b=2"] and [str(d) for d in args.data] == ["a.h5", "b.h5"]
    args = parse(["drive", "--scenario", "s", "--env", "a", "--env", "b", "--vae", "v",
                  "--predictor", "p", "--out", "o", "--encoder", "none", "--encoder", "amortized"])
    assert args.env == ["a", "b"] and args.encoder == ["none", "amortized"]
    args = parse(["scenarios", "--scenarios-dir", "a", "--scenarios-dir", "b"])
    assert [str(d) for d in args.scenarios_dir] == ["a", "b"]

