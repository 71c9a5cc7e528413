"""Sharded generation: the random controller's motions, reproducibility, resume and bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ppl_ood.cli import main
from ppl_ood.config import UnknownNameError
from ppl_ood.data import generate as gen
from ppl_ood.data.generate import generate_env, shard_spawn_keys
from ppl_ood.data.manifest import MANIFEST_NAME, read_json, shard_dir_for
from ppl_ood.data.storage import file_sha256, read_motions
from ppl_ood.sim.car import CRASH_STEP_2S, DT, HORIZON, MAX_STEER_DEG, SPEED
from ppl_ood.sim.scenarios import get_env
from ppl_ood.sim.world import World

SCENARIO, ENV = "textures", "train_a"
# attributes that may legitimately differ between two runs of the same data
VOLATILE = {"git_commit", "shard_sha256"}


@pytest.fixture(scope="module")
def spec():
    return get_env(SCENARIO, ENV)


@pytest.fixture(scope="module")
def small(spec, tmp_path_factory):
    """24 motions in shards of 10 (sizes 10, 10, 4), one worker."""
    out = tmp_path_factory.mktemp("small") / SCENARIO / f"{ENV}.h5"
    record = generate_env(spec, 24, seed=5, out_path=out, shard_size=10, progress=False)
    return record, read_motions(out)


def _same_data(a, b):
    for name in ("images", "actions", "collided", "pose", "env"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    strip = lambda attrs: {k: v for k, v in attrs.items() if k not in VOLATILE}  # noqa: E731
    assert strip(a.attrs) == strip(b.attrs)


def test_data_contract(small, spec):
    record, m = small
    n = 24
    assert record["motions"] == n and record["shards"] == 3
    expected = {
        "images": (np.uint8, (n, 36, 64, 3)),
        "actions": (np.float32, (n, 16)),
        "collided": (np.uint8, (n, 16)),
        "pose": (np.float32, (n, 3)),
        "env": (np.int64, (n,)),
        "hit_kind": (np.uint8, (n,)),
        "hit_index": (np.int16, (n,)),
        "hit_step": (np.int8, (n,)),
    }
    for name, (dtype, shape) in expected.items():
        arr = getattr(m, name)
        assert arr.dtype == dtype and arr.shape == shape, name
    # attribution agrees with the labels: a crash at step t is hit_step t, a free motion none
    first = np.where(m.collided.any(1), m.collided.argmax(1), -1)
    np.testing.assert_array_equal(m.hit_step, first)
    assert np.all((m.hit_index == -2) == (first < 0)) and np.all((m.hit_kind == 0) == (first < 0))
    a = m.attrs
    assert a["schema_version"] == 2 and json.loads(a["hit_kinds"])[:2] == ["none", "wall"]
    assert (a["dt"], a["speed"], a["max_steer_deg"], a["horizon"]) == (
        DT,
        SPEED,
        MAX_STEER_DEG,
        HORIZON,
    )
    assert (a["scenario"], a["env_name"], a["env_index"]) == (SCENARIO, ENV, spec.index)
    assert json.loads(a["env_config"]) == json.loads(json.dumps(spec.to_dict()))
    assert a["seed"] == 5 and isinstance(json.loads(a["spawn_key"]), list)
    for key in ("ppl_ood_version", "numpy_version", "h5py_version", "pybullet_version"):
        assert a[key] and a[key] != "unknown", key
    assert a["git_commit"]
    assert a["crash_rate_2s"] == pytest.approx(m.collided[:, CRASH_STEP_2S].mean())
    assert a["crash_rate_4s"] == pytest.approx(m.collided[:, -1].mean())
    assert np.all(m.env == spec.index)
    assert np.all(np.abs(m.actions) <= 1.0)
    assert m.images.std() > 0  # real renders, not blank


def test_labels_monotone_and_chained(small, spec):
    _, m = small
    assert set(np.unique(m.collided)) <= {0, 1}
    assert np.all(np.diff(m.collided.astype(int), axis=1) >= 0)  # once collided, stays collided
    # Replay each motion: labels and chaining (next start = this end unless it crashed).
    with World(spec) as world:
        for i in range(len(m)):
            res = world.rollout(m.pose[i].astype(np.float64), m.actions[i])
            np.testing.assert_array_equal(res.collided, m.collided[i])
            if i < 3:  # the stored pose is the pose rendered: the same image again
                np.testing.assert_array_equal(
                    world.render(m.pose[i].astype(np.float64)), m.images[i]
                )
            if i + 1 < len(m) and (i + 1) % 10 != 0:  # within a shard of 10
                if m.collided[i, -1]:
                    assert not np.allclose(m.pose[i + 1], res.end_pose, atol=1e-3)
                else:  # the next motion starts exactly where this one ended
                    np.testing.assert_array_equal(m.pose[i + 1], res.end_pose.astype(np.float32))


def test_spawn_keys_are_per_env_and_shard(spec):
    other = get_env("textures", "test")
    keys = shard_spawn_keys(0, spec, 3)
    assert [k[1] for k in keys] == [0, 1, 2] and len({k[0] for k in keys}) == 1
    assert shard_spawn_keys(0, other, 3)[0][0] != keys[0][0]
    assert shard_spawn_keys(0, spec, 5)[:3] == keys  # independent of the number of shards


def test_same_seed_same_arrays_whatever_workers(small, spec, tmp_path):
    rec1, m1 = small
    out = tmp_path / "w2" / f"{ENV}.h5"
    rec = generate_env(spec, 24, seed=5, out_path=out, workers=2, shard_size=10, progress=False)
    assert rec["generated_shards"] == [0, 1, 2]
    _same_data(m1, read_motions(out))
    assert rec["sha256"] == rec1["sha256"]  # the same bytes, too (data contract)


def _done_in_manifest(folder) -> list[int]:
    """Ids of the shards whose checksum the manifest lists (empty while it is unreadable)."""
    manifest = read_json(folder / MANIFEST_NAME) or {"shards": []}
    return [s["id"] for s in manifest["shards"] if s["sha256"]]


def test_kill_mid_run_then_resume(spec, tmp_path):
    shard_size, motions = 10, 100  # 10 shards: the run outlives shard 0 by ~0.15 s
    out_dir = tmp_path / "killed"
    cmd = [
        sys.executable, "-m", "ppl_ood.cli", "generate", "--scenario", SCENARIO, "--env", ENV,
        "--motions", str(motions), "--seed", "7", "--shard-size", str(shard_size),
        "--workers", "1", "--out", str(out_dir), "--no-progress",
    ]  # fmt: skip
    final = out_dir / SCENARIO / f"{ENV}.h5"
    shards = shard_dir_for(final)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 60
        while not _done_in_manifest(shards):  # shard 0 done and listed, shard 1 under way
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.time() < deadline, "shard 0 never finished"
            time.sleep(0.002)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    assert not final.exists()  # no final file, let alone a corrupt one
    assert not (shards / "shard_00009.json").exists()
    kept = shards / "shard_00000.h5"
    stamp = kept.stat().st_mtime_ns
    half = shards / "shard_00001.h5.tmp-424242"  # what a kill inside the write leaves
    half.write_bytes(b"\x89HDF half written")
    manifest = json.loads((shards / "manifest.json").read_text())
    assert manifest["final"] is None and len(manifest["shards"]) == 10
    assert manifest["shards"][0]["sha256"] == file_sha256(kept)  # listed as soon as it finished

    rc = main(cmd[3:-1] + ["--resume", "--no-progress"])
    assert rc == 0
    assert kept.stat().st_mtime_ns == stamp  # the finished shard was kept, not redone
    assert not half.exists()
    manifest = json.loads((shards / "manifest.json").read_text())
    assert manifest["final"]["sha256"] and all(s["sha256"] for s in manifest["shards"])

    ref = tmp_path / "ref" / f"{ENV}.h5"
    generate_env(spec, motions, seed=7, out_path=ref, shard_size=shard_size, progress=False)
    _same_data(read_motions(final), read_motions(ref))

    # a damaged finished shard fails its checksum and is generated again
    data = kept.read_bytes()
    kept.write_bytes(data[:-10] + b"0123456789")
    rec = generate_env(
        spec, motions, seed=7, out_path=final, shard_size=shard_size, resume=True, progress=False
    )
    assert rec["generated_shards"] == [0] and rec["reused_shards"] == list(range(1, 10))
    _same_data(read_motions(final), read_motions(ref))


def test_manifest_lists_each_shard_as_it_finishes_and_failures_keep_old_data(
    spec, tmp_path, monkeypatch
):
    out = tmp_path / SCENARIO / f"{ENV}.h5"
    first = generate_env(spec, 9, seed=1, out_path=out, shard_size=3, progress=False)
    before = out.read_bytes()
    folder = shard_dir_for(out)
    seen, real = [], gen.generate_shard

    def failing_shard(shard_id, *args):
        seen.append(_done_in_manifest(folder))  # what the manifest says when a shard starts
        if shard_id == 2:
            raise OSError("disk full (simulated)")
        return real(shard_id, *args)

    monkeypatch.setattr(gen, "generate_shard", failing_shard)
    with pytest.raises(OSError, match="simulated"):  # another seed: every shard is new work
        generate_env(spec, 9, seed=2, out_path=out, shard_size=3, progress=False)
    assert seen == [[], [0], [0, 1]]
    assert out.read_bytes() == before  # the earlier complete file is untouched
    assert read_motions(out).attrs["seed"] == 1
    assert read_json(folder / MANIFEST_NAME)["final"] is None  # the new run did not finish

    monkeypatch.setattr(gen, "generate_shard", real)
    rec = generate_env(spec, 9, seed=2, out_path=out, shard_size=3, resume=True, progress=False)
    assert rec["reused_shards"] == [0, 1] and rec["generated_shards"] == [2]
    assert rec["changed_settings"] == {}  # the failed run's manifest has these settings
    assert rec["sha256"] != first["sha256"] and read_motions(out).attrs["seed"] == 2


def test_resume_of_a_finished_run_changes_nothing(spec, tmp_path):
    out = tmp_path / SCENARIO / f"{ENV}.h5"
    first = generate_env(spec, 6, seed=3, out_path=out, shard_size=3, progress=False)
    assert first["assembled"]
    stamp = out.stat().st_mtime_ns
    again = generate_env(spec, 6, seed=3, out_path=out, shard_size=3, resume=True, progress=False)
    assert again["generated_shards"] == [] and not again["assembled"]
    assert again["changed_settings"] == {} and again["sha256"] == first["sha256"]
    assert out.stat().st_mtime_ns == stamp
    more = generate_env(spec, 8, seed=3, out_path=out, shard_size=3, resume=True, progress=False)
    assert more["reused_shards"] == [0, 1] and more["generated_shards"] == [2]  # extended
    assert len(read_motions(out)) == 8
    other = generate_env(spec, 8, seed=4, out_path=out, shard_size=3, resume=True, progress=False)
    assert other["changed_settings"] == {"seed": [3, 4]} and other["reused_shards"] == []


def test_a_run_removes_only_its_own_temporaries(spec, tmp_path):
    folder = tmp_path / SCENARIO
    folder.mkdir()
    other = folder / "train_b.h5.tmp-12345"  # what another run may be writing right now
    mine = folder / f"{ENV}.h5.tmp-12345"  # left by a killed run of this environment
    other.write_bytes(b"x")
    mine.write_bytes(b"x")
    generate_env(spec, 2, seed=0, out_path=folder / f"{ENV}.h5", progress=False)
    assert other.exists() and not mine.exists()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"motions": 0}, r"--motions: must be a positive integer, got 0; pass e\.g\. --motions"),
        ({"motions": -3}, r"--motions: must be a positive integer"),
        ({"workers": 0}, r"--workers: must be a positive integer"),
        ({"shard_size": 0}, r"--shard-size: must be a positive integer"),
        ({"seed": -1}, r"--seed: must be an integer in \[0, 2\*\*63\), got -1"),
        ({"motions": 2.5}, r"--motions: must be a positive integer, got 2\.5"),
    ],
)
def test_bad_numbers(spec, tmp_path, kwargs, match):
    args = {"motions": 5, "seed": 0, **kwargs}
    with pytest.raises(ValueError, match=match):
        generate_env(spec, out_path=tmp_path / "x.h5", progress=False, **args)
    assert not list(tmp_path.iterdir())  # nothing was written


def test_unwritable_output_folder(spec, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(PermissionError, match=r"--out: cannot write to .*a_file.*choose a folder"):
        generate_env(spec, 5, seed=0, out_path=blocker / "sub" / "x.h5", progress=False)
    if os.geteuid() != 0:  # root may write anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        with pytest.raises(PermissionError, match=r"--out: cannot write to"):
            generate_env(spec, 5, seed=0, out_path=ro / "x.h5", progress=False)


def test_output_path_taken_by_a_folder(spec, tmp_path):
    (tmp_path / f"{ENV}.h5").mkdir()
    with pytest.raises(FileExistsError, match=r"--out: .*train_a\.h5 exists and is not a file"):
        generate_env(spec, 2, seed=0, out_path=tmp_path / f"{ENV}.h5", progress=False)
    assert not (tmp_path / f"{ENV}.shards").exists()  # refused before any work


def test_unknown_names():
    with pytest.raises(UnknownNameError, match=r"valid names are: .*textures"):
        get_env("no_such_scenario", "train")
    with pytest.raises(UnknownNameError, match=r"valid names are: .*train_a"):
        get_env("textures", "no_such_env")
