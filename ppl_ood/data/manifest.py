"""The shard folder of one environment: shard files, their records and the manifest.

Generation of ``DIR/<scenario>/<env>.h5`` works in ``DIR/<scenario>/<env>.shards/``::

    shard_00000.h5      the motions of shard 0 (same data contract as the final file)
    shard_00000.json    its record: identity (seed, spawn key, size, config and code hashes),
                        the file's sha256, crash counts, timings
    ...
    manifest.json       every planned shard with its checksum (null until done) and the final file

Every file is written to a temporary name (``*.tmp-<pid>``) and renamed into place, so a killed
run leaves only whole files and stray temporaries (removed by the next run). A shard is reused by
``--resume`` only when its record has the identity the new run would give it and the file's
SHA-256 matches the record; anything else is generated again. The folder is kept after the final
file is assembled (delete it, or pass ``--drop-shards``, once you no longer need to resume or
extend the run).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from ppl_ood import atomic
from ppl_ood.data.storage import file_sha256

MANIFEST_VERSION = 1
MANIFEST_NAME = "manifest.json"


def shard_dir_for(out_path: str | Path) -> Path:
    """Return the shard folder of a final file: ``DIR/S/E.h5`` -> ``DIR/S/E.shards``."""
    out_path = Path(out_path)
    return out_path.with_name(out_path.stem + ".shards")


def shard_name(shard_id: int) -> str:
    """File name (without suffix) of shard ``shard_id``."""
    return f"shard_{shard_id:05d}"


def config_sha256(config: dict) -> str:
    """A stable hash of a JSON-able config (keys sorted)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()


def write_json_atomic(path: str | Path, data: Any) -> Path:
    """Write ``data`` as indented JSON (2 spaces, sorted keys) onto ``path`` atomically."""
    return atomic.write_json_atomic(path, data, indent=2)


def read_json(path: str | Path) -> Any | None:
    """Return the parsed JSON of ``path``, or ``None`` if it is missing or unreadable."""
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


def remove_temporaries(folder: str | Path, name: str = "*") -> list[Path]:
    """Delete half-written temporaries (``<name>.tmp-<pid>``) left in ``folder`` by a killed run.

    Args:
        folder: The folder to clean (nothing happens if it does not exist).
        name: Glob of the files whose temporaries are removed: ``"*"`` in a shard folder (it
            belongs to one environment), the final file's name (``"E.h5"``) in ``DIR/S/``, so
            that a run never deletes what another run is writing there for another environment.

    Returns:
        The removed paths.
    """
    folder = Path(folder)
    removed = []
    if folder.is_dir():
        for path in sorted(folder.glob(f"{name}.tmp-*")):
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


HEADER_IDENTITY = ("seed", "shard_size", "config_sha256", "code_sha256", "schema_version")
"""Settings of a run whose change makes every earlier shard of the environment unusable."""


def changed_settings(previous: dict | None, header: dict) -> dict[str, list]:
    """What differs between an earlier run's manifest and this run's header.

    Args:
        previous: The earlier ``manifest.json`` (parsed), or ``None``.
        header: This run's header (see :func:`write_manifest`).

    Returns:
        ``{key: [earlier value, new value]}`` for the keys of :data:`HEADER_IDENTITY` that
        differ (empty when there was no earlier run or nothing differs).
    """
    if not isinstance(previous, dict):
        return {}
    return {
        k: [previous.get(k), header.get(k)]
        for k in HEADER_IDENTITY
        if previous.get(k) != header.get(k)
    }


def shard_identity(record: dict) -> dict:
    """The fields of a shard record that decide its content.

    Args:
        record: A shard record (see :func:`ppl_ood.data.generate.generate_shard`).

    Returns:
        ``{id, seed, spawn_key, motions, config_sha256, code_sha256, schema_version}``.
    """
    keys = ("id", "seed", "spawn_key", "motions", "config_sha256", "code_sha256", "schema_version")
    return {k: record.get(k) for k in keys}


def reusable_shard(folder: str | Path, expected: dict) -> dict | None:
    """Return the stored record of a finished shard that can be kept, else ``None``.

    Args:
        folder: The shard folder.
        expected: The identity the shard would have in this run (see :func:`shard_identity`).

    Returns:
        The record when the shard's JSON record matches ``expected`` and the SHA-256 of its
        ``.h5`` file matches the record; otherwise ``None`` (the shard must be generated again).
    """
    folder = Path(folder)
    name = shard_name(expected["id"])
    record = read_json(folder / f"{name}.json")
    h5 = folder / f"{name}.h5"
    if not isinstance(record, dict) or not h5.is_file():
        return None
    if shard_identity(record) != shard_identity(expected):
        return None
    if record.get("sha256") != file_sha256(h5):
        return None
    return record


def write_manifest(
    folder: str | Path, header: dict, records: list[dict], final: dict | None
) -> Path:
    """Write ``manifest.json``: the run's settings, every shard, and the final file.

    Args:
        folder: The shard folder.
        header: Settings of the run (scenario, env, seed, motions, shard size, ...).
        records: One dict per planned shard, in order (``sha256`` is ``None`` while pending).
        final: ``{"file", "sha256"}`` of the assembled file, or ``None`` before assembly.
    """
    data = {
        "manifest_version": MANIFEST_VERSION,
        **header,
        "shards": records,
        "final": final,
    }
    return write_json_atomic(Path(folder) / MANIFEST_NAME, data)
