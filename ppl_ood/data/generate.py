"""Sharded, resumable, reproducible generation of motion datasets.

An environment's N motions are cut into shards of a fixed size (``shard_size``, independent of
the number of workers), each with its own seed (:mod:`ppl_ood.data.identity`). Each shard is
the pure function :func:`generate_shard` of (shard id, seed and spawn key, environment config,
size, output path): it builds its own :class:`~ppl_ood.sim.world.World`, records its chain of
motions, writes its own file atomically and returns a small record. The shards of every
requested environment run in one pool (:func:`ppl_ood.parallel.run_tasks`), in any order on any
number of workers (or on another engine such as Ray); the manifest is updated as each shard
finishes, and the final file ``DIR/S/E.h5`` is assembled from the shards in shard order, so the
same seed and shard size give the same arrays, and the same bytes, whatever the number of
workers. See :mod:`ppl_ood.data.manifest` for the shard folder and ``--resume``.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ppl_ood.data import manifest as mf
from ppl_ood.data.checks import check_positive, check_seed, check_writable
from ppl_ood.data.controller import record_motions
from ppl_ood.data.identity import (
    code_sha256,
    env_key,
    provenance_attrs,
    shard_identity,
    shard_sizes,
    shard_spawn_keys,
)
from ppl_ood.data.storage import (
    DATASETS,
    SCHEMA_VERSION,
    AtomicH5,
    DataFileError,
    file_sha256,
    read_motions,
    write_motions,
)
from ppl_ood.lock import output_lock
from ppl_ood.sim.car import CRASH_STEP_2S

__all__ = [  # check_* and shard_spawn_keys are re-exported for the CLI and the tests
    "DEFAULT_SHARD_SIZE",
    "assemble",
    "check_positive",
    "check_seed",
    "check_writable",
    "close_cached_world",
    "cpu_count",
    "generate_env",
    "generate_many",
    "generate_shard",
    "shard_spawn_keys",
]

DEFAULT_SHARD_SIZE = 500

# One World kept per process, so that consecutive shards of the same environment in a worker do
# not rebuild the scene (about 0.1 s, the time of ~80 motions). World(spec) is deterministic and
# its answers do not depend on what it was asked before, so reuse cannot change any result (the
# 1-vs-2-workers test checks this: the shards meet different Worlds there).
_WORLD: dict[str, Any] = {}


def _world_for(spec):
    """Return this process's World for ``spec`` (built, or reused); closes one of another spec."""
    from ppl_ood.sim.world import World

    key = json.dumps(spec.to_dict(), sort_keys=True)
    if _WORLD.get("key") != key:
        close_cached_world()
        _WORLD.update(key=key, world=World(spec))
        return _WORLD["world"], False
    return _WORLD["world"], True


def close_cached_world() -> None:
    """Close the World kept by :func:`generate_shard` in this process, if any."""
    world = _WORLD.pop("world", None)
    _WORLD.pop("key", None)
    if world is not None:
        world.close()


def generate_shard(
    shard_id: int,
    seed: int,
    spawn_key: Sequence[int],
    spec,
    motions: int,
    out_path: str | Path,
) -> dict[str, Any]:
    """Generate one shard: a pure function of its arguments (safe to run on any engine).

    Uses a World for ``spec`` (built here, or the one this process built for the previous shard
    of the same spec: the World is deterministic, so this changes nothing but time), records
    ``motions`` chained motions with the generator of ``SeedSequence(seed, spawn_key=spawn_key)``
    (the chain starts at a fresh free pose), writes ``out_path`` atomically, then its record
    next to it (``<out_path stem>.json``).

    Args:
        shard_id: Position of the shard in its environment.
        seed: The run's seed (entropy of the SeedSequence).
        spawn_key: The shard's spawn key, ``(env_key, shard_id)``.
        spec: The :class:`~ppl_ood.sim.scenarios.EnvSpec`.
        motions: Number of motions (>= 1).
        out_path: The shard's ``.h5`` path (its folder exists).

    Returns:
        The record: identity, ``sha256`` of the file, ``crashes_2s``/``crashes_4s`` counts,
        ``seconds`` (total), ``build_seconds`` (World construction, ~0 when reused),
        ``t_start``/``t_end`` (wall-clock times) and ``pid``, for throughput across workers.
    """
    out_path = Path(out_path)
    t_start = time.time()
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=tuple(spawn_key)))
    world, reused = _world_for(spec)
    t_built = time.time()
    arrays = record_motions(world, motions, rng)
    arrays["env"] = np.full(motions, spec.index, dtype=np.int64)
    record = {
        **shard_identity(shard_id, seed, spawn_key, spec, motions),
        "crashes_2s": int(arrays["collided"][:, CRASH_STEP_2S].sum()),
        "crashes_4s": int(arrays["collided"][:, -1].sum()),
    }
    attrs = {**provenance_attrs(spec, seed), "spawn_key": record["spawn_key"], "shard_id": shard_id}
    write_motions(out_path, arrays, attrs)
    t_end = time.time()
    record.update(
        sha256=file_sha256(out_path),
        file=out_path.name,
        seconds=t_end - t_start,
        build_seconds=t_built - t_start,
        world_reused=reused,
        pid=os.getpid(),
        t_start=t_start,
        t_end=t_end,
    )
    mf.write_json_atomic(out_path.with_suffix(".json"), record)
    return record


@dataclass
class _Plan:
    """The shards of one environment of a :func:`generate_many` call."""

    spec: Any
    out: Path
    folder: Path
    header: dict
    expected: list[dict]  # the identity of every planned shard, in order
    records: dict[int, dict]  # shard id -> finished record (kept ones first, new ones as done)
    kept: list[int]  # ids of the shards reused from an earlier run
    changed: dict[str, list]  # settings that differ from the earlier run's manifest
    previous_final: dict | None  # the earlier manifest's final file, if it had one

    def write_manifest(self, final: dict | None = None) -> None:
        pending = [self.records.get(e["id"], {**e, "sha256": None}) for e in self.expected]
        mf.write_manifest(self.folder, self.header, pending, final)


def _plan_env(spec, motions: int, seed: int, out_path: Path, shard_size: int, resume: bool):
    """Prepare an environment's shard folder and write its manifest; return a :class:`_Plan`."""
    folder = mf.shard_dir_for(out_path)
    folder.mkdir(parents=True, exist_ok=True)
    mf.remove_temporaries(folder)
    mf.remove_temporaries(out_path.parent, name=out_path.name)
    previous = mf.read_json(folder / mf.MANIFEST_NAME)
    sizes = shard_sizes(motions, shard_size)
    keys = shard_spawn_keys(seed, spec, len(sizes))
    cfg_hash = mf.config_sha256(spec.to_dict())
    expected = [
        shard_identity(i, seed, key, spec, size) for i, (size, key) in enumerate(zip(sizes, keys))
    ]
    records = {}
    if resume:
        for exp in expected:
            record = mf.reusable_shard(folder, exp)
            if record is not None:
                records[exp["id"]] = record
    header = {
        "scenario": spec.scenario,
        "env": spec.name,
        "seed": int(seed),
        "spawn_key": [env_key(spec)],
        "motions": int(motions),
        "shard_size": int(shard_size),
        "n_shards": len(sizes),
        "config_sha256": cfg_hash,
        "code_sha256": code_sha256(),
        "env_config": spec.to_dict(),
        "schema_version": SCHEMA_VERSION,
    }
    same_run = isinstance(previous, dict) and all(previous.get(k) == v for k, v in header.items())
    plan = _Plan(
        spec=spec,
        out=out_path,
        folder=folder,
        header=header,
        expected=expected,
        records=records,
        kept=sorted(records),
        changed=mf.changed_settings(previous, header) if resume else {},
        previous_final=previous.get("final") if same_run else None,
    )
    plan.write_manifest()
    return plan


def assemble(spec, seed: int, out_path: Path, records: list[dict], header: dict) -> dict:
    """Concatenate an environment's shards (in order) into ``out_path``, atomically.

    Args:
        spec: The :class:`~ppl_ood.sim.scenarios.EnvSpec`.
        seed: The run's seed.
        out_path: The final ``.h5`` file; replaced only once it is complete.
        records: The shard records, in shard order.
        header: The run's settings (see :func:`_plan_env`).

    Returns:
        ``{"file", "sha256", "motions"}`` of the written file (for the manifest).

    Raises:
        DataFileError: If a shard's file no longer has its record's SHA-256 (nothing written).
    """
    folder = mf.shard_dir_for(out_path)
    n = sum(r["motions"] for r in records)
    crashes_2s = sum(r["crashes_2s"] for r in records)
    crashes_4s = sum(r["crashes_4s"] for r in records)
    attrs = {
        **provenance_attrs(spec, seed),
        "motions": n,
        "shard_size": header["shard_size"],
        "n_shards": len(records),
        "shard_sha256": [r["sha256"] for r in records],
        "crash_rate_2s": crashes_2s / n,
        "crash_rate_4s": crashes_4s / n,
    }
    with AtomicH5(out_path, n, attrs) as h5:
        start = 0
        for record in records:
            shard = folder / record["file"]
            if file_sha256(shard) != record["sha256"]:  # only the shards this run wrote or kept
                raise DataFileError(
                    f"{shard}: changed after this run wrote (or checked) it, e.g. by another "
                    f"writer; {out_path} was not written: rerun with --resume"
                )
            part = read_motions(shard)
            for name in DATASETS:
                h5.write(name, start, getattr(part, name))
            start += len(part)
    return {"file": out_path.name, "sha256": file_sha256(out_path), "motions": n}


def _finish(plan: _Plan, seed: int, keep_shards: bool) -> dict:
    """Finish one environment: assemble, record the final file, drop shards; return its result.

    A resumed run whose every shard was kept and whose final file still has the checksum that
    the earlier manifest recorded is not assembled again.
    """
    records = [plan.records[e["id"]] for e in plan.expected]
    final = plan.previous_final
    up_to_date = (
        len(plan.kept) == len(records)
        and isinstance(final, dict)
        and plan.out.is_file()
        and final.get("sha256") == file_sha256(plan.out)
    )
    if not up_to_date:
        final = assemble(plan.spec, seed, plan.out, records, plan.header)
    plan.write_manifest(final)
    if not keep_shards:
        for record in records:
            (plan.folder / record["file"]).unlink(missing_ok=True)
            (plan.folder / record["file"]).with_suffix(".json").unlink(missing_ok=True)
        (plan.folder / mf.MANIFEST_NAME).unlink(missing_ok=True)
        try:
            plan.folder.rmdir()
        except OSError:  # the user put something else there: leave it
            pass
    new = [r for r in records if r["id"] not in plan.kept]
    worker_seconds = sum(r["seconds"] for r in new)
    n = final["motions"]
    return {
        "scenario": plan.spec.scenario,
        "env": plan.spec.name,
        "path": str(plan.out),
        "sha256": final["sha256"],
        "motions": n,
        "crash_rate_2s": sum(r["crashes_2s"] for r in records) / n,
        "crash_rate_4s": sum(r["crashes_4s"] for r in records) / n,
        "shards": len(records),
        "reused_shards": list(plan.kept),
        "generated_shards": [r["id"] for r in new],
        "assembled": not up_to_date,
        "changed_settings": plan.changed,
        "worker_seconds": worker_seconds,
        "motions_per_worker_s": (
            sum(r["motions"] for r in new) / worker_seconds if worker_seconds else None
        ),
        "shard_records": records,
    }


def generate_many(
    jobs: Sequence[tuple[Any, Path]],
    motions: int,
    seed: int,
    workers: int = 1,
    resume: bool = False,
    shard_size: int = DEFAULT_SHARD_SIZE,
    progress: bool = True,
    keep_shards: bool = True,
) -> list[dict]:
    """Generate several environments, all their shards in one pool of workers.

    Each environment's ``manifest.json`` is rewritten (atomically) as each of its shards
    finishes, so that it always lists the checksums of the shards done so far. An error or a
    kill leaves every finished shard and every earlier final file as they were: a final file
    is replaced only by a complete new one.

    Args:
        jobs: ``(spec, out_path)`` pairs; ``out_path`` is the final ``.h5`` file.
        motions: Motions per environment (>= 1).
        seed: The run's seed (>= 0).
        workers: Worker processes (spawned); results do not depend on it.
        resume: Keep finished shards whose record and checksum match; generate the rest.
        shard_size: Motions per shard (>= 1); part of the data's identity, like ``seed``.
        progress: Show a tqdm bar over shards.
        keep_shards: Keep the shard folders after assembly (needed for ``--resume``).

    Returns:
        One record per job (see :func:`generate_env`).

    Raises:
        ValueError: On a non-positive ``motions``, ``workers`` or ``shard_size``, or a
            negative ``seed``.
        PermissionError: If an output folder cannot be written (checked before any work).
        FileExistsError: If ``out_path`` (or its shard folder) is taken by a folder (a file).
    """
    from ppl_ood.parallel import run_tasks

    motions = check_positive(motions, "--motions")
    workers = check_positive(workers, "--workers")
    shard_size = check_positive(shard_size, "--shard-size")
    seed = check_seed(seed)
    jobs = [(spec, Path(out)) for spec, out in jobs]
    for _, out in jobs:
        check_writable(out.parent)
        for path, kind in ((out, "file"), (mf.shard_dir_for(out), "folder")):
            if path.exists() and (path.is_file() != (kind == "file")):
                raise FileExistsError(
                    f"--out: {path} exists and is not a {kind}; move it away or choose "
                    "another --out"
                )
    with contextlib.ExitStack() as locks:  # one writer per final file and its shards
        for _, out in jobs:
            locks.enter_context(output_lock(out, "--out", "ppl-ood generate"))
        t0 = time.time()
        plans = [_plan_env(spec, motions, seed, out, shard_size, resume) for spec, out in jobs]
        tasks, owners = [], []
        for plan in plans:
            for exp in plan.expected:
                if exp["id"] not in plan.records:
                    path = plan.folder / f"{mf.shard_name(exp['id'])}.h5"
                    spawn_key = tuple(exp["spawn_key"])
                    tasks.append((exp["id"], seed, spawn_key, plan.spec, exp["motions"], str(path)))
                    owners.append(plan)

        def on_result(index: int, record: dict) -> None:  # in this process, as each shard ends
            plan = owners[index]
            plan.records[record["id"]] = record
            plan.write_manifest()

        try:
            run_tasks(
                generate_shard,
                tasks,
                workers=workers,
                desc="shards",
                progress=progress,
                on_result=on_result,
            )
        finally:
            close_cached_world()  # the in-process World of workers=1
        t_generated = time.time()
        results = [_finish(plan, seed, keep_shards) for plan in plans]
        t_end = time.time()
        for res in results:
            res["seconds"] = t_end - t0  # wall time of the whole call (shared by all its jobs)
            res["generate_seconds"] = t_generated - t0
        return results


def generate_env(
    spec,
    motions: int,
    seed: int,
    out_path: str | Path,
    workers: int = 1,
    resume: bool = False,
    shard_size: int = DEFAULT_SHARD_SIZE,
    progress: bool = True,
    keep_shards: bool = True,
) -> dict:
    """Generate the motions file of one environment (see :func:`generate_many`).

    Args:
        spec: The :class:`~ppl_ood.sim.scenarios.EnvSpec`.
        motions: Number of motions (>= 1).
        seed: The run's seed (>= 0).
        out_path: The final ``.h5`` file (conventionally ``DIR/<scenario>/<env>.h5``).
        workers: Worker processes.
        resume: Reuse finished shards of an earlier, interrupted run.
        shard_size: Motions per shard.
        progress: Show progress.
        keep_shards: Keep ``<out_path stem>.shards/`` after assembly.

    Returns:
        A record: ``path``, ``motions``, ``crash_rate_2s``, ``crash_rate_4s``, ``seconds`` (wall),
        ``sha256``, ``shards``, ``reused_shards``, ``generated_shards``, ``assembled`` (False
        when a resumed run found its final file complete), ``changed_settings`` (with
        ``resume``: ``{key: [earlier, new]}`` of the settings that differ from the earlier
        run's manifest), ``worker_seconds``, ``motions_per_worker_s`` and the ``shard_records``.
    """
    return generate_many(
        [(spec, Path(out_path))],
        motions,
        seed,
        workers=workers,
        resume=resume,
        shard_size=shard_size,
        progress=progress,
        keep_shards=keep_shards,
    )[0]


def cpu_count() -> int:
    """Usable CPU cores of this process."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1
