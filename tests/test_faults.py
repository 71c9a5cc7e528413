"""Nothing lost, nothing mixed: the bad outcomes found by probing the CLI, kept from coming back.

Every test here failed on the code before the guards: outputs that replaced inputs or another
kind's checkpoint, resumes that mixed two runs, a file given twice, labels that are not
cumulative.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest
from faults import _predict, run, sha, tree_sha

from ppl_ood.data.storage import DataFileError, read_motions


def test_predict_never_replaces_its_data_or_its_checkpoint(made, capsys):
    before = sha(made["data"]), tree_sha(made["det"])
    code, err = run(_predict(made, made["data"]), capsys)
    assert code == 2 and "--out" in err and "is the input --data" in err
    code, err = run(_predict(made, made["det"] / "meta.json"), capsys)
    assert code == 2 and "lies inside the input --predictor" in err
    assert (sha(made["data"]), tree_sha(made["det"])) == before


def test_predict_replaces_its_own_output_only_with_overwrite(made, capsys, tmp_path):
    out = tmp_path / "p.json"
    assert run(_predict(made, out), capsys)[0] == 0
    first = sha(out)
    code, err = run(_predict(made, out), capsys)
    assert code == 2 and "--overwrite" in err and sha(out) == first
    assert run(_predict(made, out, "--overwrite"), capsys)[0] == 0
    other = tmp_path / "notes.json"
    other.write_text('{"mine": 1}')
    code, err = run(_predict(made, other, "--overwrite"), capsys)
    assert code == 2 and "not a prediction file" in err and other.read_text() == '{"mine": 1}'


def test_a_checkpoint_file_given_as_a_folder_says_so(made, capsys, tmp_path):
    argv = _predict(made, tmp_path / "p.json")
    argv[argv.index(made["det"])] = made["det"] / "model.safetensors"
    code, err = run(argv, capsys)
    assert code == 2 and "is a file; pass the checkpoint *folder*" in err


def test_training_never_replaces_another_kind(made, capsys):
    before = tree_sha(made["det"])
    code, err = run(["train", "vae", "--data", made["data"], "--epochs", "1", "--out",
                     made["det"]], capsys)  # fmt: skip
    assert code == 2 and "holds a predictor checkpoint, not a vae checkpoint" in err
    code, err = run(["train", "predictor", "--family", "bbb", "--data", made["data"], "--out",
                     made["root"]], capsys)  # fmt: skip
    assert code == 2 and "contains the input --data" in err
    some = made["root"] / "some.h5"  # an existing file that is not an input: refused up front
    some.write_bytes(b"keep me")
    code, err = run(["train", "vae", "--data", made["data"], "--out", some], capsys)
    assert code == 2 and "is a file; training writes a checkpoint *folder*" in err
    assert some.read_bytes() == b"keep me"
    some.unlink()
    assert tree_sha(made["det"]) == before


def test_training_replaces_its_own_kind_only_with_overwrite(made, capsys, tmp_path):
    ck = tmp_path / "det"
    shutil.copytree(made["det"], ck)
    argv = ["train", "predictor", "--family", "deterministic", "--data", made["data"],
            "--epochs", "1", "--batch-size", "16", "--no-progress", "--out", ck]  # fmt: skip
    code, err = run(argv, capsys)
    assert code == 2 and "--overwrite to replace it" in err
    assert run([*argv, "--overwrite"], capsys)[0] == 0


def test_resume_refuses_a_run_of_other_settings(made, capsys, tmp_path):
    ck = tmp_path / "det"
    argv = ["train", "predictor", "--family", "deterministic", "--data", made["data"],
            "--batch-size", "16", "--no-progress", "--out", ck]  # fmt: skip
    assert run([*argv, "--epochs", "1"], capsys)[0] == 0
    (ck / "meta.json").unlink()  # as if interrupted after its first epoch
    code, err = run([*argv, "--epochs", "2", "--resume", "--lr", "0.01"], capsys)
    assert code == 2 and "train_config.lr: was 0.001, now 0.01" in err
    assert run([*argv, "--epochs", "2", "--resume", "--lr", "0.01", "--force-resume"],
               capsys)[0] == 0  # fmt: skip


def test_the_same_file_twice_is_refused(made, capsys, tmp_path):
    copy = tmp_path / "copy.h5"
    shutil.copy(made["data"], copy)
    for second in (made["data"].parent / "." / made["data"].name, copy):
        code, err = run(["train", "predictor", "--family", "deterministic", "--data", made["data"],
                         second, "--epochs", "1", "--out", tmp_path / "x"], capsys)  # fmt: skip
        assert code == 2 and "are the same file" in err


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda y, a: y.__setitem__((3, slice(None)), [0, 0, 0, 1] + [0] * 12),
         "row 3 .* back to 0"),
        (lambda y, a: y.__setitem__((5, 0), 7), "row 5 .* other than 0 and 1"),
        (lambda y, a: a.__setitem__((2, 4), np.nan), "row 2 .* actions"),
        (lambda y, a: a.__setitem__((1, 0), 1.5), "row 1 .* outside \\[-1, 1\\]"),
    ],
)
def test_bad_values_are_refused_naming_the_file_and_row(made, tmp_path, edit, message):
    bad = tmp_path / "bad.h5"
    shutil.copy(made["data"], bad)
    with h5py.File(bad, "r+") as f:
        y, a = f["collided"][:], f["actions"][:]
        edit(y, a)
        f["collided"][:] = y
        f["actions"][:] = a
    with pytest.raises(DataFileError, match=f"bad.h5: {message}"):
        read_motions(bad)


def test_workers_die_with_a_killed_parent(tmp_path):
    """A killed run leaves no worker behind to write into its folder (Linux)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    if not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux-only")
    script = tmp_path / "parent.py"
    script.write_text(
        "import os, time\n"
        "from ppl_ood.parallel import run_tasks\n"
        "def task(i):\n"
        "    open(f'{i}.pid', 'w').write(str(os.getpid()))\n"
        "    time.sleep(60)\n"
        "if __name__ == '__main__':\n"
        "    run_tasks(task, [(0,), (1,)], workers=2, progress=False)\n"
    )
    parent = subprocess.Popen([sys.executable, str(script)], cwd=tmp_path)
    pid_files = [tmp_path / "0.pid", tmp_path / "1.pid"]
    deadline = time.time() + 60
    while not all(p.is_file() and p.read_text() for p in pid_files) and time.time() < deadline:
        time.sleep(0.2)
    workers = [int(p.read_text()) for p in pid_files]
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.time() + 10
    alive = workers
    while alive and time.time() < deadline:
        time.sleep(0.2)
        alive = [w for w in workers if os.path.exists(f"/proc/{w}") and
                 "Z" not in open(f"/proc/{w}/stat").read().split()[2]]  # fmt: skip
    assert not alive, f"workers {alive} outlived their killed parent"


def _edited_copy(made, tmp_path, edit):
    import json

    from ppl_ood.checkpoint import write_metadata

    ck = tmp_path / "ck"
    shutil.copytree(made["det"], ck)
    meta = json.loads((ck / "meta.json").read_text())
    edit(meta)
    write_metadata(ck, meta)  # an edit on purpose, sealed again: the loader's own checks apply
    return ck


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: m["family_meta"]["config"]["net"].__setitem__("hidden_dim", 10**7),
         r"hidden_dim: must be an integer in \[1, 8192\]"),
        (lambda m: m["family_meta"]["config"]["net"].__setitem__("hidden_dim", -3),
         "hidden_dim: must be an integer"),
        (lambda m: m.pop("family_meta"), "has no 'family_meta' table"),
        (lambda m: m.__setitem__("tensor_file", "../../elsewhere.safetensors"),
         "not a file name inside the checkpoint folder"),
    ],
)
def test_a_hand_edited_checkpoint_is_refused_before_any_allocation(made, tmp_path, edit, message):
    from ppl_ood.checkpoint import CheckpointError
    from ppl_ood.models.io import load_family

    ck = _edited_copy(made, tmp_path, edit)
    with pytest.raises(CheckpointError, match=message):
        load_family(ck)


@pytest.mark.parametrize("seed", ["-1", str(2**64)])
def test_bad_seeds_name_the_option(made, capsys, tmp_path, seed):
    code, err = run(["train", "predictor", "--family", "deterministic", "--data", made["data"],
                     "--seed", seed, "--out", tmp_path / "x"], capsys)  # fmt: skip
    assert code == 2 and "--seed: must be an integer in [0, 2**63)" in err
    code, err = run(["generate", "--scenario", "textures", "--env", "train_a", "--motions", "2",
                     "--seed", seed, "--out", tmp_path / "d"], capsys)  # fmt: skip
    assert code == 2 and "--seed" in err
    assert not list(tmp_path.rglob("*.tmp"))


def test_a_file_without_motions_is_refused_plainly(made, capsys, tmp_path):
    from ppl_ood.data.storage import read_motions, write_motions

    src = read_motions(made["data"])
    empty = tmp_path / "empty.h5"
    from ppl_ood.data.storage import DATASETS

    arrays = {k: getattr(src, k)[:0] for k in DATASETS}
    write_motions(empty, arrays, {})
    code, err = run(["train", "vae", "--data", empty, "--out", tmp_path / "v"], capsys)
    assert code == 2 and "empty.h5 holds no motions" in err
    code, err = run(["show", empty, "--out", tmp_path / "e.png"], capsys)
    assert code == 2 and "holds no motions" in err and not (tmp_path / "e.png").exists()


@pytest.mark.parametrize(
    "extra, message",
    [
        ("spawn = [[20, 20, 22, 22]]", "reaches outside the walls"),
        ('objects = [{ kind = "cone", pose = [30, 4] }]', "lies outside the walls"),
    ],
)
def test_a_scenario_with_spawn_or_objects_outside_the_walls_is_refused(tmp_path, extra, message):
    from ppl_ood.sim.scenarios import ScenarioError, get_env

    (tmp_path / "mine.toml").write_text(
        '[scenario]\nname = "mine"\ndescription = "x"\n[base]\n'
        "walls = [{ points = [[0, 0], [8, 0], [8, 6], [0, 6]], closed = true }]\n"
        f"{extra}\n[base.textures]\n"
        'wall = { kind = "plain", colors = [[200, 200, 200]] }\n'
        'floor = { kind = "plain", colors = [[90, 90, 90]] }\n[env.train]\n'
    )
    with pytest.raises(ScenarioError, match=message):
        get_env("mine", "train", [tmp_path])


# One writer per output ------------------------------------------------------------------------


def _generate(out, seed=0, motions=8, *extra):
    return ["generate", "--scenario", "textures", "--env", "train_a", "--motions", motions,
            "--seed", seed, "--shard-size", 4, "--no-progress", "--out", out, *extra]  # fmt: skip


@contextlib.contextmanager
def held_elsewhere(out):
    """``out``'s lock held by another live process (yields its pid); SIGKILLed at the end."""
    holder = subprocess.Popen(
        [sys.executable, "-c", "import time; from ppl_ood.lock import output_lock\n"
         f"with output_lock({str(out)!r}, command='ppl-ood test'):\n"
         " print('held', flush=True); time.sleep(120)"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        yield holder.pid
    finally:
        holder.kill()
        holder.wait(timeout=30)
        holder.stdout.close()


def test_a_second_writer_of_the_same_output_is_refused_naming_the_owner(made, capsys, tmp_path):
    from ppl_ood.experiment import load_experiment, reproduce
    from ppl_ood.lock import OutputLocked

    ck = tmp_path / "det"
    with held_elsewhere(ck) as pid:
        code, err = run(["train", "predictor", "--family", "deterministic", "--data",
                         made["data"], "--epochs", "1", "--out", ck], capsys)  # fmt: skip
        assert code == 2 and f"--out: {ck} is being written by pid {pid} on host" in err
        assert "(ppl-ood test, since" in err and not ck.exists()
    data = tmp_path / "data"
    final = data / "textures" / "train_a.h5"
    with held_elsewhere(final):
        code, err = run(_generate(data), capsys)
        assert code == 2 and "is being written by pid" in err and not final.exists()
    with held_elsewhere(tmp_path / "run"):
        code, err = run(["reproduce", "textures", "--out", tmp_path / "run"], capsys)
        assert code == 2 and "is being written by pid" in err
        with pytest.raises(OutputLocked, match="--out: .*run is being written"):
            reproduce(load_experiment("textures", "quick"), tmp_path / "run")  # the API, too
    assert not (tmp_path / "run").exists()


def test_a_lock_left_by_a_killed_process_is_taken_over(tmp_path):
    from ppl_ood.lock import lock_path, output_lock

    out = tmp_path / "ck"
    with held_elsewhere(out) as pid:
        assert f'"pid": {pid}' in lock_path(out).read_text()
    assert lock_path(out).exists()  # SIGKILL: no cleanup ran, the lock file stays
    with output_lock(out):  # the kernel dropped the dead process's lock
        assert f'"pid": {os.getpid()}' in lock_path(out).read_text()
        with output_lock(out):  # reentrant within a process
            pass
        assert lock_path(out).exists()
    assert not lock_path(out).exists()


def test_two_generates_at_once_never_mix_their_shards(tmp_path):
    out = tmp_path / "conc"
    cmds = [[sys.executable, "-m", "ppl_ood.cli", *map(str, _generate(out, seed, 120))]
            for seed in (1, 2)]  # fmt: skip
    procs = [subprocess.Popen(c, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for c in cmds]  # fmt: skip
    results = [(p.returncode, p.communicate(timeout=300)[1]) for p in procs]
    results = [(p.returncode, err) for p, (_, err) in zip(procs, results)]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results  # one wins, the other is refused (locked, or the file exists)
    loser = next(err for rc, err in results if rc == 2)
    # locked (its owner named, or caught before the owner wrote its name), or the file exists
    assert any(m in loser for m in ("is being written by pid", "names no owner yet",
                                    "pass --overwrite")), loser  # fmt: skip
    winner = 1 + [rc for rc, _ in results].index(0)
    m = read_motions(out / "textures" / "train_a.h5")
    assert m.attrs["seed"] == winner
    assert m.attrs["crash_rate_2s"] == pytest.approx(m.collided[:, 7].mean())  # labels agree


def test_assembly_uses_only_the_shards_this_run_wrote(tmp_path):
    from ppl_ood.data import manifest as mf
    from ppl_ood.data.generate import assemble, generate_env
    from ppl_ood.sim.scenarios import get_env

    spec = get_env("textures", "train_a")
    out = tmp_path / "textures" / "train_a.h5"
    generate_env(spec, 8, 0, out, shard_size=4, progress=False)
    before = sha(out)
    manifest = mf.read_json(mf.shard_dir_for(out) / mf.MANIFEST_NAME)
    records = [mf.read_json(mf.shard_dir_for(out) / s["file"].replace(".h5", ".json"))
               for s in manifest["shards"]]  # fmt: skip
    other = tmp_path / "other" / "textures" / "train_a.h5"
    generate_env(spec, 8, 5, other, shard_size=4, progress=False)  # another writer's shard 1
    shutil.copy(mf.shard_dir_for(other) / "shard_00001.h5", mf.shard_dir_for(out))
    with pytest.raises(DataFileError, match="shard_00001.h5: changed after this run wrote"):
        assemble(spec, 0, out, records, manifest)
    assert sha(out) == before


# Outputs of generate and reproduce ------------------------------------------------------------


def test_generate_replaces_data_only_with_overwrite_or_resume(capsys, tmp_path):
    data = tmp_path / "data"
    final = data / "textures" / "train_a.h5"
    assert run(_generate(data), capsys)[0] == 0
    first = sha(final)
    code, err = run(_generate(data, 3), capsys)
    assert code == 2 and "train_a.h5 exists; pass --overwrite" in err and sha(final) == first
    assert run(_generate(data, 0, 8, "--resume"), capsys)[0] == 0 and sha(final) == first
    code, err = run(_generate(data, 3, 8, "--resume", "--overwrite"), capsys)
    assert code == 2 and "pass one" in err
    assert run(_generate(data, 3, 8, "--overwrite"), capsys)[0] == 0 and sha(final) != first


def test_generate_and_reproduce_never_write_into_a_foreign_folder(made, capsys, tmp_path):
    before = tree_sha(made["det"]), sha(made["data"])
    code, err = run(_generate(made["det"]), capsys)
    assert code == 2 and "is or lies inside the checkpoint" in err
    code, err = run(_generate(made["data"]), capsys)
    assert code == 2 and "is a file" in err
    for out, says in ((made["det"], "holds a predictor checkpoint"),
                      (made["root"], "holds motions data"), (made["data"], "is a file")):
        code, err = run(["reproduce", "textures", "--out", out], capsys)
        assert code == 2 and says in err, err
    assert (tree_sha(made["det"]), sha(made["data"])) == before
    assert not (made["det"] / "config.json").exists() and not (made["root"] / "data").exists()


def test_os_errors_name_the_option_and_the_fix(made, capsys, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    for argv in (
        ["train", "predictor", "--family", "deterministic", "--data", made["data"], "--epochs", 1,
         "--out", blocker / "ck"],
        ["train", "vae", "--data", made["data"], "--epochs", 1, "--out", blocker / "vae"],
        _predict(made, blocker / "p.json"),
        ["reproduce", "textures", "--out", blocker / "run"],
    ):  # fmt: skip
        code, err = run(argv, capsys)
        assert code == 2 and f"error: --out: {blocker} is a file, where a folder must be" in err
        assert "choose another --out" in err and "Errno" not in err, err
    assert blocker.read_text() == "not a folder"


def test_show_grid_is_bounded(made, capsys, tmp_path):
    code, err = run(["show", made["data"], "--rows", 100, "--cols", 100,
                     "--out", tmp_path / "g.png"], capsys)  # fmt: skip
    assert code == 2 and "--rows: at most 16" in err and not (tmp_path / "g.png").exists()


def test_arrays_in_memory_are_checked_like_files():
    from ppl_ood.data.loader import Motions

    images = np.zeros((3, 36, 64, 3), np.uint8)
    actions, labels = np.zeros((3, 16), np.float32), np.zeros((3, 16), np.float32)
    labels[1, 4] = 1  # 1 then back to 0
    with pytest.raises(ValueError, match="from_arrays: row 1 .* back to 0"):
        Motions.from_arrays(images, actions, labels)
    with pytest.raises(ValueError, match=r"actions: expected shape \(N, 16\) with N = 3"):
        Motions.from_arrays(images, actions[:2], np.zeros((3, 16)))
    actions[2, 0] = np.inf
    with pytest.raises(ValueError, match="from_arrays: row 2 .* not finite"):
        Motions.from_arrays(images, actions, np.zeros((3, 16)))


def test_a_motions_file_edited_within_the_contract_fails_its_seal(made, tmp_path):
    edited = tmp_path / "edited.h5"
    shutil.copy(made["data"], edited)
    with h5py.File(edited, "r+") as f:  # valid values, so only the seal can tell
        pose = f["pose"][:]
        pose[0, 0] += 0.5
        f["pose"][:] = pose
    with pytest.raises(DataFileError, match="edited.h5: its data or attributes do not match"):
        read_motions(edited)
    assert len(read_motions(edited, rows=slice(0, 2))) == 2  # a read of rows is not checked


def test_a_lock_path_is_the_resolved_output(tmp_path, monkeypatch):
    from ppl_ood.lock import OutputLocked, lock_path, output_lock

    monkeypatch.chdir(tmp_path)
    (tmp_path / "run").mkdir()
    assert lock_path(".") == tmp_path.parent / f"{tmp_path.name}.lock"
    assert lock_path("run/../run") == lock_path(tmp_path / "run") == tmp_path / "run.lock"
    ro = tmp_path / "ro"
    (ro / "ck").mkdir(parents=True)
    ro.chmod(0o555)
    try:
        if os.access(ro, os.W_OK):  # root ignores the mode bits
            pytest.skip("this user can write to read-only folders")
        with pytest.raises(OutputLocked, match="--out: cannot create the lock file .*ck.lock"):
            with output_lock(ro / "ck"):
                pass
    finally:
        ro.chmod(0o755)


# ----------------------------------------------------------------------------- links (issue 24)
def test_show_never_writes_through_a_link_or_onto_its_input(made, capsys, tmp_path):
    """`show --out figs/x.png` with figs/x.png a link to the input made the data file a PNG."""
    data = tmp_path / "test.h5"
    shutil.copyfile(made["data"], data)
    before = sha(data)
    figs = tmp_path / "figs"
    figs.mkdir()
    (figs / "x.png").symlink_to(data)
    code, err = run(["show", data, "--out", figs / "x.png"], capsys)
    assert code == 2 and "--out" in err and "symbolic link" in err
    vae_file = made["vae"] / "model.safetensors"
    (figs / "v.png").symlink_to(vae_file)
    vae_before = sha(vae_file)
    assert run(["show", data, "--out", figs / "v.png"], capsys)[0] == 2
    assert (sha(data), sha(vae_file)) == (before, vae_before)
    assert (figs / "x.png").is_symlink() and (figs / "v.png").is_symlink()  # left as they were


def test_a_linked_lock_is_refused_and_its_target_kept(made, capsys, tmp_path):
    """`ln -s ../victim.h5 ck/run.lock` then `train ... --out ck/run` truncated victim.h5."""
    victim = tmp_path / "victim.h5"
    shutil.copyfile(made["data"], victim)
    before = sha(victim)
    ck = tmp_path / "ck"
    ck.mkdir()
    (ck / "run.lock").symlink_to(victim)
    code, err = run(["train", "predictor", "--family", "deterministic", "--data", made["data"],
                     "--epochs", "1", "--no-progress", "--out", ck / "run"], capsys)  # fmt: skip
    assert code == 2 and "lock" in err and "symbolic link" in err
    assert sha(victim) == before and not (ck / "run").exists()


def test_atomic_writes_refuse_a_linked_target(tmp_path):
    from ppl_ood.atomic import LinkedOutput, write_json_atomic

    target = tmp_path / "keep.txt"
    target.write_text("keep")
    (tmp_path / "out.json").symlink_to(target)
    with pytest.raises(LinkedOutput, match="out.json.*symbolic link"):
        write_json_atomic(tmp_path / "out.json", {"a": 1})
    assert target.read_text() == "keep"


def test_the_ray_write_back_maps_paths_by_the_tasks_table_not_by_a_prefix(tmp_path):
    """`train vae --backend ray --out _ppl_ood_abs/<absolute checkpoint>` (a new relative
    folder) replaced the real checkpoint: the write-back mapped the typed prefix to `/`."""
    from ppl_ood.ray_engine import ABS_DIR, WriteOutside, driver_path, new_abs_dir, write_back

    cwd, victim = tmp_path / "cwd", tmp_path / "elsewhere" / "ck" / "meta.json"
    cwd.mkdir()
    victim.parent.mkdir(parents=True)
    victim.write_text("the real checkpoint")
    abs_dir = new_abs_dir()
    assert abs_dir.startswith(ABS_DIR + "_") and abs_dir != new_abs_dir()  # drawn afresh per call
    typed = f"{ABS_DIR}{victim}"  # the relative folder a user typed
    assert driver_path(typed, cwd, abs_dir, {}) == cwd / typed  # stays in the working dir
    write_back({typed: b"x"}, [], cwd, abs_dir, {})
    assert victim.read_text() == "the real checkpoint"
    forged = f"{abs_dir}{victim}"  # even the random folder maps only through the table
    with pytest.raises(WriteOutside, match="outside every path"):
        write_back({forged: b"x", "ok.txt": b"y"}, [], cwd, abs_dir, {})
    assert victim.read_text() == "the real checkpoint" and not (cwd / "ok.txt").exists()
    roots = {f"{abs_dir}{victim.parent}": str(victim.parent)}  # an argument named this folder
    assert driver_path(forged, cwd, abs_dir, roots) == victim
    with pytest.raises(WriteOutside, match="outside"):
        driver_path("../escape.txt", cwd, abs_dir, {})


def test_two_predicts_on_one_out_cannot_mix(made, capsys, tmp_path):
    """Two `predict` runs on one --out both printed "wrote 120 motions": predict took no lock."""
    out = tmp_path / "p.json"
    holder = subprocess.Popen(  # another process writing the same --out
        [sys.executable, "-c", "import sys, time; from ppl_ood.lock import output_lock\n"
         f"with output_lock({str(out)!r}, '--out', 'ppl-ood predict'):\n"
         "    print('held', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        code, err = run(_predict(made, out), capsys)
    finally:
        holder.kill()
        holder.wait()
    assert code == 2 and "is being written by" in err and not out.exists()
    assert run(_predict(made, out), capsys)[0] == 0  # once the other writer is gone


def test_a_scenario_with_nan_spawn_is_refused(tmp_path):
    """`spawn = [[nan, nan, nan, nan]]` gave identical white images and NaN poses."""
    from ppl_ood.sim.scenarios import ScenarioError, list_scenarios

    (tmp_path / "nan.toml").write_text(
        '[scenario]\nname = "nan"\n[env.one]\nwalls = [{ points = [[0, 0], [6, 0], [6, 5], '
        '[0, 5]], closed = true }]\nspawn = [[nan, nan, nan, nan]]\n[env.one.textures]\n'
        'wall = { kind = "plain", colors = [[1, 2, 3]] }\nfloor = { kind = "plain", colors = '
        "[[4, 5, 6]] }\n"
    )
    with pytest.raises(ScenarioError, match=r"env\.one\.spawn\[0\]\[0\].*finite"):
        list_scenarios(extra_dirs=[tmp_path])
