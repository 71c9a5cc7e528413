"""The Ray engine on a real two-node cluster of this machine: the same files as the local engine.

The module starts a head node and a second node (``ray start --block``, one CPU each, their own
temporary folder, token authentication with a fresh token) and stops both by the process groups
it started. Skipped where Ray is not installed (``pip install 'ppl-ood[ray]'``).
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from ppl_ood.parallel import run_tasks, set_engine  # noqa: E402


@pytest.fixture(scope="module")
def cluster():
    """The address of a running two-node cluster; both nodes stopped afterwards."""
    from ppl_ood.ray_engine import LocalCluster

    with LocalCluster(nodes=2) as c:
        try:
            yield c.address
        finally:
            set_engine("local")


def test_generate_on_two_nodes_gives_the_bytes_of_a_local_run(cluster, tmp_path):
    from ppl_ood.data.generate import generate_env
    from ppl_ood.sim.scenarios import get_env

    spec = get_env("textures", "train_a")
    local = generate_env(spec, 24, 5, tmp_path / "local" / "a.h5", workers=2, shard_size=4,
                         progress=False)  # fmt: skip
    set_engine("ray", cluster)
    try:
        on_ray = generate_env(spec, 24, 5, tmp_path / "ray" / "a.h5", shard_size=4,
                              progress=False)  # fmt: skip
    finally:
        set_engine("local")
    assert on_ray["sha256"] == local["sha256"]
    assert [r["sha256"] for r in on_ray["shard_records"]] == [
        r["sha256"] for r in local["shard_records"]
    ]
    assert len({r["pid"] for r in on_ray["shard_records"]}) >= 2  # both nodes worked
    # the driver wrote the shards and their records from what the tasks returned
    assert sorted(p.name for p in (tmp_path / "ray" / "a.shards").glob("shard_*.json")) == [
        f"shard_{i:05d}.json" for i in range(6)
    ]


def _metrics(out: Path) -> str:
    def drop_times(x):
        if isinstance(x, dict):
            return {k: drop_times(v) for k, v in x.items() if not k.startswith("seconds")}
        return [drop_times(v) for v in x] if isinstance(x, list) else x

    return json.dumps(drop_times(json.loads((out / "metrics.json").read_text())["sets"]),
                      sort_keys=True)  # fmt: skip


@pytest.mark.slow  # 150 s on 2 cores; the cluster's generate and kill tests stay in CI
def test_a_tiny_reproduce_on_the_cluster_gives_the_metrics_of_a_local_run(cluster, tmp_path):
    from ppl_ood.experiment import load_experiment, reproduce
    from ppl_ood.experiment.run import Run
    from ppl_ood.experiment.tasks import read_result

    tiny = {"motions": 32, "predictor_epochs": 1, "samples": 3, "test_motions": 12,
            "train_eval_motions": 8, "nll_samples": 2, "vae": {"epochs": 1},
            "families": {"bootstrap": {"num_members": 2}},
            "encoders": {"mcmc": {"motions": 1, "warmup_steps": 4, "mode_steps": 10}},
            "recon_images": 2, "latent_images": 4, "latent_samples": 3,
            "drive_steps": 3}  # fmt: skip
    local_cfg = load_experiment("obstacles_dense", "quick", tiny)
    reproduce(local_cfg, tmp_path / "local", workers=2, progress=False)
    ray_cfg = load_experiment("obstacles_dense", "quick", {**tiny, "backend": "ray",
                                                      "ray_address": cluster})  # fmt: skip
    reproduce(ray_cfg, tmp_path / "ray", progress=False)
    assert _metrics(tmp_path / "ray") == _metrics(tmp_path / "local")
    a, b = Run(local_cfg, tmp_path / "local"), Run(ray_cfg, tmp_path / "ray")
    for model in ("vae", "bootstrap", "bbb", "deterministic-recon"):  # the same tensors
        assert (a.checkpoint(0, model) / "model.safetensors").read_bytes() == (
            b.checkpoint(0, model) / "model.safetensors"
        ).read_bytes(), model
    for row in ("bbb+vae", "deterministic"):  # and the same predictions
        pa = read_result(a.prediction(0, "test_cones", row))
        pb = read_result(b.prediction(0, "test_cones", row))
        for k in pa:
            if k != "seconds":
                np.testing.assert_array_equal(pa[k], pb[k], err_msg=f"{row} {k}")
    # a rerun on the cluster resumes: nothing is trained or predicted again
    stamp = (b.checkpoint(0, "bbb") / "meta.json").stat().st_mtime_ns
    reproduce(ray_cfg, tmp_path / "ray", progress=False)
    assert (b.checkpoint(0, "bbb") / "meta.json").stat().st_mtime_ns == stamp


def test_a_worker_killed_mid_task_loses_no_finished_task(cluster, tmp_path):
    from ppl_ood.testing import sleepy_task

    pids = tmp_path / "pids"
    pids.mkdir()
    tasks = [(i, str(tmp_path / "out" / f"t{i}.txt"), 1.5, f"pid:{pids}") for i in range(4)]
    done = {}

    def drive():
        done["results"] = run_tasks(sleepy_task, tasks, backend="ray", address=cluster,
                                    progress=False)  # fmt: skip

    thread = threading.Thread(target=drive)
    thread.start()
    deadline = time.time() + 120
    while not list(pids.glob("task_3_pid_*")) and not list(pids.glob("task_2_pid_*")):
        assert time.time() < deadline and thread.is_alive(), "the last tasks never started"
        time.sleep(0.05)
    victim_note = sorted(pids.glob("task_[23]_pid_*"))[0]
    victim = int(victim_note.read_text())
    os.kill(victim, signal.SIGKILL)  # a worker dies in the middle of its task
    thread.join(timeout=180)
    assert not thread.is_alive()
    results = done["results"]
    assert [r["index"] for r in results] == [0, 1, 2, 3]
    for i in range(4):
        assert (tmp_path / "out" / f"t{i}.txt").read_text() == f"task {i}\n"
    index = int(victim_note.name.split("_")[1])
    assert len(list(pids.glob(f"task_{index}_pid_*"))) == 2  # retried once, on a new worker
    assert results[index]["pid"] != victim


def test_train_and_predict_commands_on_the_cluster_match_the_local_ones(cluster, tmp_path):
    from ppl_ood.cli import main
    from ppl_ood.data.generate import generate_env
    from ppl_ood.sim.scenarios import get_env

    data = tmp_path / "data" / "train_a.h5"
    generate_env(get_env("textures", "train_a"), 24, 0, data, progress=False)
    engines = {"local": [], "ray": ["--backend", "ray", "--ray-address", cluster]}
    for name, extra in engines.items():
        ck = tmp_path / name / "bbb"
        assert main(["train", "predictor", "--family", "bbb", "--data", str(data), "--epochs",
                     "2", "--batch-size", "8", "--no-progress", "--out", str(ck), *extra]) == 0
        assert main(["predict", "--predictor", str(ck), "--encoder", "none", "--data", str(data),
                     "--samples", "4", "--no-progress", "--out", str(tmp_path / name / "p.json"),
                     *extra]) == 0  # fmt: skip
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    assert (on_ray / "bbb" / "model.safetensors").read_bytes() == (
        local / "bbb" / "model.safetensors"
    ).read_bytes()
    a, b = (json.loads((d / "p.json").read_text()) for d in (local, on_ray))
    assert a["motions"] == b["motions"]  # every prediction, to the last digit
    assert not list(on_ray.rglob("*.lock"))
    meta = (on_ray / "bbb" / "meta.json").read_text()  # the driver's paths, sealed again
    assert "ppl_ood_task_" not in meta and str(data) in meta
    from ppl_ood.models.io import load_family

    load_family(on_ray / "bbb")
    # a fresh training drops the old run's resume states here too, not only in the worker's copy
    stale = on_ray / "bbb" / "members" / "member_000"
    stale.mkdir(parents=True)
    (stale / "meta.json").write_text("{}")
    assert main(["train", "predictor", "--family", "bbb", "--data", str(data), "--epochs", "1",
                 "--batch-size", "8", "--no-progress", "--overwrite", "--out",
                 str(on_ray / "bbb"), *engines["ray"]]) == 0  # fmt: skip
    assert not (on_ray / "bbb" / "members").exists()


def test_a_task_that_fails_on_the_cluster_keeps_what_it_wrote(cluster, tmp_path):
    from ppl_ood.testing import failing_task

    out = tmp_path / "partial" / "state.txt"
    with pytest.raises(ValueError, match="failing_task: failed after writing state.txt"):
        run_tasks(failing_task, [(str(out),)], backend="ray", address=cluster, progress=False)
    assert out.read_text() == "written before the error\n"


def test_a_ray_address_needs_the_ray_backend(tmp_path, capsys):
    from ppl_ood.cli import main

    code = main(["generate", "--scenario", "textures", "--env", "train_a", "--motions", "2",
                 "--ray-address", "127.0.0.1:6379", "--out", str(tmp_path / "d")])  # fmt: skip
    assert code == 2 and "--ray-address: only with --backend ray" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()  # refused before anything was made
    code = main(["reproduce", "textures", "--ray-address", "127.0.0.1:6379",
                 "--out", str(tmp_path / "r")])  # fmt: skip
    assert code == 2 and "--ray-address (or the file's ray_address): only with" in (
        capsys.readouterr().err
    )
