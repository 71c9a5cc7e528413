"""Small shared helpers for named, swappable options.

Every swappable part (scenario, family, encoder-posterior method, likelihood) is a
``(str, Enum)`` value or a registry key. An unknown name is an error that lists the valid ones.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from enum import Enum
from pathlib import Path
from typing import TypeVar

E = TypeVar("E", bound=Enum)


class UnknownNameError(ValueError):
    """A name that is not one of the valid choices; the message lists them."""


def unknown_name(arg: str, value: object, valid: Iterable[str]) -> UnknownNameError:
    """Build the error for an unknown ``value`` of argument ``arg``.

    Args:
        arg: The argument's name as the user wrote it (``"--family"``, ``"scenario"``).
        value: What the user gave.
        valid: The valid names.

    Returns:
        An :class:`UnknownNameError` whose message names the argument and lists the choices.
    """
    names = ", ".join(sorted(str(v) for v in valid))
    return UnknownNameError(f"{arg}: unknown name {value!r}; valid names are: {names}")


def choose(enum_cls: type[E], value: str | E, arg: str) -> E:
    """Turn ``value`` into a member of ``enum_cls`` or raise an error listing the valid names.

    Args:
        enum_cls: A ``(str, Enum)`` class.
        value: A member or its string value.
        arg: The argument's name, for the message.

    Returns:
        The member.

    Raises:
        UnknownNameError: If ``value`` is not a member's value.
    """
    if isinstance(value, enum_cls):
        return value
    try:
        return enum_cls(value)
    except ValueError:
        raise unknown_name(arg, value, [m.value for m in enum_cls]) from None


def sha256_file(path: str | Path, block: int = 1 << 20) -> str:
    """Return the hex SHA-256 of a file's bytes (datasets, shards and checkpoints share it)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            digest.update(chunk)
    return digest.hexdigest()


# ----------------------------------------------------------------------------- seals
#: The field (JSON) or attribute (HDF5) that seals a file this project reads back.
SEAL = "content_sha256"


def canonical_json(obj: object) -> bytes:
    """``obj`` as canonical JSON bytes (sorted keys, no spaces): what seals hash.

    numpy scalars and arrays are written as their ``tolist()``; anything else JSON does not know
    as its ``str``.
    """
    import json

    def default(value: object) -> object:
        return value.tolist() if hasattr(value, "tolist") else str(value)

    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=default).encode()


def json_sha256(obj: object) -> str:
    """The SHA-256 of ``obj``'s canonical JSON (:func:`canonical_json`)."""
    return hashlib.sha256(canonical_json(obj)).hexdigest()


def arrays_sha256(meta: object, arrays: dict) -> str:
    """The seal of a file of named arrays: SHA-256 of ``meta`` and every array.

    The one content hash of the files a run reads back (prediction and NLL results, drive
    results, SMC caches): the canonical JSON of ``meta`` (the file's other attributes), then per
    array, in sorted name order, its name, dtype and shape and its bytes (C order), so that an
    edited value, a truncated, reshaped or retyped dataset, or an added or dropped one all change
    it. (Motions files keep their own seal, :func:`ppl_ood.data.storage.content_sha256`, over
    the data contract's datasets: files already written carry it.)

    Args:
        meta: JSON-able attributes (the seal itself left out).
        arrays: name -> array-like (numpy arrays; torch tensors as ``.numpy()``).
    """
    import numpy as np

    h = hashlib.sha256(canonical_json(meta))
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(canonical_json([name, a.dtype.str, list(a.shape)]))
        h.update(a.tobytes())
    return h.hexdigest()
