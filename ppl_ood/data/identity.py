"""What identifies a dataset: per-shard seeds, the code's hash and the provenance attributes.

Shard ``i`` of environment ``"<scenario>/<env>"`` draws its randomness from
``numpy.random.SeedSequence(seed, spawn_key=(env_key, i))``, the ``i``-th child of
``SeedSequence(seed, spawn_key=(env_key,))`` (:func:`shard_spawn_keys`), so the data of a
``(seed, shard_size)`` pair does not depend on the number of workers, and environments with the
same seed get independent streams. :func:`provenance_attrs` are the root attributes of every
motions file (docs/architecture.md, "Data contract").
"""

from __future__ import annotations

import hashlib
import platform
import subprocess
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from ppl_ood.data.manifest import config_sha256
from ppl_ood.data.storage import SCHEMA_VERSION
from ppl_ood.sim.car import CRASH_STEP_2S, DT, HORIZON, IMAGE_SHAPE, MAX_STEER_DEG, SPEED


def env_key(spec) -> int:
    """A stable 32-bit integer naming ``"<scenario>/<env>"`` (first word of its SHA-256)."""
    digest = hashlib.sha256(f"{spec.scenario}/{spec.name}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


def shard_sizes(motions: int, shard_size: int) -> list[int]:
    """Sizes of the shards of ``motions`` motions: full shards, then the remainder."""
    full, rest = divmod(motions, shard_size)
    return [shard_size] * full + ([rest] if rest else [])


def shard_spawn_keys(seed: int, spec, n_shards: int) -> list[tuple[int, ...]]:
    """Spawn keys of the shards of one environment.

    Args:
        seed: The run's seed (the SeedSequence's entropy).
        spec: The :class:`~ppl_ood.sim.scenarios.EnvSpec`.
        n_shards: Number of shards.

    Returns:
        ``[(env_key, i) for i in range(n_shards)]``: the keys of the children of
        ``SeedSequence(seed, spawn_key=(env_key,)).spawn(n_shards)``; key ``i`` does not
        depend on ``n_shards``.
    """
    root = np.random.SeedSequence(seed, spawn_key=(env_key(spec),))
    return [tuple(int(k) for k in child.spawn_key) for child in root.spawn(n_shards)]


@lru_cache(maxsize=1)
def git_commit() -> str:
    """The git commit of the package's checkout, or ``"unknown"`` outside git (best effort)."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


NOT_DATA_CODE = {"report.py"}
"""Modules of ``ppl_ood/sim`` that cannot change a motion (left out of :func:`code_sha256`)."""


@lru_cache(maxsize=1)
def code_sha256() -> str:
    """SHA-256 of the code that decides a motion's content.

    Hashes ``ppl_ood/sim/**/*.py`` (but :data:`NOT_DATA_CODE`), the built-in scenario files
    and the random controller
    (``ppl_ood/data/controller.py``). Part of a shard's identity, so that ``--resume`` never
    mixes shards made by different code.
    """
    root = Path(__file__).resolve().parents[1]  # the ppl_ood package
    files = sorted(f for f in (root / "sim").rglob("*.py") if f.name not in NOT_DATA_CODE)
    files += sorted((root / "sim").rglob("*.toml"))
    files.append(root / "data" / "controller.py")
    digest = hashlib.sha256()
    for path in files:
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "unknown"


def provenance_attrs(spec, seed: int) -> dict[str, Any]:
    """Root attributes shared by shard and final files (docs/architecture.md, "Data contract").

    Args:
        spec: The :class:`~ppl_ood.sim.scenarios.EnvSpec`.
        seed: The run's seed.

    Returns:
        The task's constants (``dt``, ``speed``, ``max_steer_deg``, ``horizon``,
        ``crash_step_2s``, ``image_shape``), the controller, ``scenario``, ``env_name``,
        ``env_index``, ``env_config`` (the resolved config), ``seed``, ``spawn_key``, the
        versions of ppl-ood, numpy, h5py, HDF5, pybullet and Python, ``git_commit`` and
        ``code_sha256``.
    """
    import h5py

    from ppl_ood import __version__

    return {
        "dt": DT,
        "speed": SPEED,
        "max_steer_deg": MAX_STEER_DEG,
        "horizon": HORIZON,
        "crash_step_2s": CRASH_STEP_2S,
        "image_shape": list(IMAGE_SHAPE),
        "controller": "random: 16 steering actions i.i.d. uniform in [-1, 1] per motion",
        "scenario": spec.scenario,
        "env_name": spec.name,
        "env_index": int(spec.index),
        "env_config": spec.to_dict(),
        "seed": int(seed),
        "spawn_key": [env_key(spec)],
        "ppl_ood_version": __version__,
        "numpy_version": np.__version__,
        "h5py_version": h5py.__version__,
        "hdf5_version": h5py.version.hdf5_version,
        "pybullet_version": _version("pybullet"),
        "python_version": platform.python_version(),
        "git_commit": git_commit(),
        "code_sha256": code_sha256(),
    }


def shard_identity(shard_id: int, seed: int, spawn_key, spec, motions: int) -> dict[str, Any]:
    """The fields that decide a shard's content (and that ``--resume`` compares).

    Args:
        shard_id: Position of the shard in its environment.
        seed: The run's seed.
        spawn_key: The shard's spawn key (see :func:`shard_spawn_keys`).
        spec: The :class:`~ppl_ood.sim.scenarios.EnvSpec`.
        motions: The shard's number of motions.

    Returns:
        ``{id, seed, spawn_key, motions, config_sha256, code_sha256, schema_version}``, the keys
        of :func:`ppl_ood.data.manifest.shard_identity`.
    """
    return {
        "id": int(shard_id),
        "seed": int(seed),
        "spawn_key": [int(k) for k in spawn_key],
        "motions": int(motions),
        "config_sha256": config_sha256(spec.to_dict()),
        "code_sha256": code_sha256(),
        "schema_version": SCHEMA_VERSION,
    }


def _stream_key(attrs: dict) -> list[int] | None:
    """A file's spawn key as a list of ints (stored as JSON text), or None if it has none."""
    import json

    key = attrs.get("spawn_key")
    if isinstance(key, str):
        try:
            key = json.loads(key)
        except ValueError:
            return None
    try:
        return [int(k) for k in np.asarray(key).reshape(-1)]
    except (TypeError, ValueError):
        return None


def shares_motions(a: dict, b: dict) -> bool:
    """Whether two motions files (their root attributes) hold some of the same motions.

    Shard ``i`` of an environment draws from ``SeedSequence(seed, spawn_key=(env_key, i))``
    whatever the number of motions or the shard size, so two files of one scenario,
    environment and seed share motions: two whole files (spawn key ``[env_key]``) always share
    the start of shard 0 (120 and 240 motions: the first 120 are the same), a whole file and a
    shard file (spawn key ``[env_key, i]``) share shard ``i`` when the whole file has it, and two
    shard files share motions when they are the same shard. Files without this provenance
    (not written by ``ppl-ood generate``) are not compared.

    Args:
        a: :func:`~ppl_ood.data.storage.read_attrs` of one file.
        b: The same of the other.
    """
    names = ("scenario", "env_name", "seed")
    if any(a.get(k) is None or a.get(k) != b.get(k) for k in names):
        return False
    ka, kb = _stream_key(a), _stream_key(b)
    if not ka or not kb:
        return False
    (short, whole), (long, _) = sorted([(ka, a), (kb, b)], key=lambda p: len(p[0]))
    if long[: len(short)] != short:
        return False
    if len(long) == len(short):
        return True
    shards = whole.get("n_shards")  # a whole file and one shard: is that shard in the file?
    return not isinstance(shards, int) or long[len(short)] < shards
