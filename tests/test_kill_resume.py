"""Killed at a random point, resumed: nothing lost, and the result equals an uninterrupted run.

Each test makes one uninterrupted run of a command in a subprocess, then starts it again and
SIGKILLs its whole process group (the command and its workers) at seeded random points: after
a random number of finished steps (shards, epochs) plus a random 0-30 ms, or for ``reproduce``
after a random share of its wall time. It resumes, and compares the final files with the
uninterrupted run's, byte for byte (datasets, checkpoint tensors) or value for value (a run's
metrics). A kill point past the end simply lets the run finish (the resume then changes nothing).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ppl_ood.cli import main

KILLS = 3  # random kill points per command
EPOCHS = 6
RNG_SEED = 2026


def sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def timed(cmd):
    """Run ``cmd`` to the end; return its wall time."""
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def start(cmd):
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)  # fmt: skip


def killed_after(cmd, delay):
    """Start ``cmd``, SIGKILL its process group after ``delay`` s; True if it was still running."""
    return killed_after_started(start(cmd), delay)


def delays(total, n=KILLS, seed=RNG_SEED):
    """``n`` kill points in (0.2, 1.0) of an uninterrupted run's wall time ``total``, seeded."""
    return np.random.default_rng(seed).uniform(0.2, 1.0, n) * total


def killed_when(cmd, ready, extra):
    """Start ``cmd``; once ``ready()`` holds, wait ``extra`` s more, then SIGKILL its group.

    Returns True if the kill landed (the command was still running), False if it ended first.
    """
    proc = start(cmd)
    deadline = time.time() + 300
    while not ready() and proc.poll() is None:
        assert time.time() < deadline, "the command never reached its kill point"
        time.sleep(0.002)
    return killed_after_started(proc, extra)


def killed_after_started(proc, extra):
    try:
        proc.wait(timeout=extra)
        return False
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        return True


def points(n_steps, n=KILLS, seed=RNG_SEED):
    """``n`` seeded kill points: after step ``k`` of ``1..n_steps-1``, plus 0-30 ms."""
    rng = np.random.default_rng(seed)
    return [(int(k), float(e)) for k, e in zip(rng.integers(1, n_steps, n),
                                                rng.uniform(0, 0.03, n))]  # fmt: skip


def cli(*args):
    return [sys.executable, "-m", "ppl_ood.cli", *map(str, args)]


def test_generate_killed_anywhere_then_resumed_gives_the_same_bytes(tmp_path):
    def gen(out, *extra):
        return ["generate", "--scenario", "textures", "--env", "train_a", "--motions", 60,
                "--seed", 3, "--shard-size", 6, "--workers", 2, "--no-progress", "--out", out,
                *extra]  # fmt: skip

    ref = tmp_path / "ref"
    timed(cli(*gen(ref)))
    want = sha(ref / "textures" / "train_a.h5")
    killed = 0
    for i, (k, extra) in enumerate(points(10)):  # 10 shards: kill after shard k (+ 0-30 ms)
        out = tmp_path / f"k{i}"
        shards = out / "textures" / "train_a.shards"
        ready = lambda d=shards, k=k: len(list(d.glob("*.json"))) > k  # noqa: E731
        killed += killed_when(cli(*gen(out)), ready, extra)
        assert main([str(a) for a in gen(out, "--resume")]) == 0
        assert sha(out / "textures" / "train_a.h5") == want, f"kill after shard {k} + {extra} s"
    assert killed >= 1  # at least one kill landed inside the run


@pytest.fixture(scope="module")
def data(make_motions):
    return make_motions(64)


@pytest.mark.parametrize(
    "family", [pytest.param("bbb", marks=pytest.mark.slow), "bootstrap"]  # bbb: 34 s, slow
)
def test_training_killed_anywhere_then_resumed_gives_the_same_tensors(data, tmp_path, family):
    def argv(out, *extra):
        a = ["train", "predictor", "--family", family, "--data", data, "--epochs", EPOCHS,
             "--batch-size", 16, "--no-progress", "--out", out, *extra]  # fmt: skip
        return a + (["--members", 2, "--workers", 1] if family == "bootstrap" else [])

    def epochs_done(out):
        best = 0
        for meta in out.rglob("resume/meta.json"):
            try:
                best = max(best, json.loads(meta.read_text())["record"]["epochs_run"])
            except (OSError, ValueError, KeyError):  # being replaced right now
                pass
        return best

    ref = tmp_path / "ref"
    timed(cli(*argv(ref)))
    want = sha(ref / "model.safetensors")
    losses = json.loads((ref / "meta.json").read_text())["record"]["losses"]
    killed = 0
    for i, (k, extra) in enumerate(points(EPOCHS)):  # after epoch k of a member (+ 0-30 ms)
        out = tmp_path / f"k{i}"
        ready = lambda d=out, k=k: epochs_done(d) >= k  # noqa: E731
        killed += killed_when(cli(*argv(out)), ready, extra)
        assert main([str(a) for a in argv(out, "--resume")]) == 0
        assert sha(out / "model.safetensors") == want, f"kill after epoch {k} + {extra} s"
        assert json.loads((out / "meta.json").read_text())["record"]["losses"] == losses
    assert killed >= 1


@pytest.mark.slow
def test_reproduce_killed_anywhere_then_rerun_gives_the_same_metrics(tmp_path):
    """``pytest -m slow tests/test_kill_resume.py`` (about 5 min on 2 cores)."""
    tiny = json.dumps({"motions": 48, "predictor_epochs": 2, "samples": 3, "test_motions": 24,
                       "train_eval_motions": 12, "nll_samples": 2, "vae": {"epochs": 2},
                       "families": {"bootstrap": {"num_members": 2}},
                       "encoders": {"mcmc": {"motions": 1, "warmup_steps": 4, "mode_steps": 10}},
                       "recon_images": 2, "latent_images": 4, "latent_samples": 3})  # fmt: skip
    code = ("import json, sys; from ppl_ood.experiment import load_experiment, reproduce\n"
            f"reproduce(load_experiment('textures', 'quick', json.loads({tiny!r})), sys.argv[1],"
            " progress=False)")  # fmt: skip

    def metrics(out):  # every measured value but the wall times (seconds_per_*)
        def drop_times(x):
            if isinstance(x, dict):
                return {k: drop_times(v) for k, v in x.items() if not k.startswith("seconds")}
            return [drop_times(v) for v in x] if isinstance(x, list) else x

        sets = json.loads((out / "metrics.json").read_text())["sets"]
        return json.dumps(drop_times(sets), sort_keys=True)

    ref = tmp_path / "ref"
    total = timed([sys.executable, "-c", code, str(ref)])
    killed = 0
    for i, delay in enumerate(delays(total, n=2)):
        out = tmp_path / f"k{i}"
        killed += killed_after([sys.executable, "-c", code, str(out)], delay)
        subprocess.run([sys.executable, "-c", code, str(out)], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        assert metrics(out) == metrics(ref), f"kill at {delay:.2f} s"
    assert killed >= 1
