"""Checks of the user's generation options: each error names the option and the fix."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

MAX_MOTIONS = 1_000_000
"""The most motions of one environment (33 times the paper's 30,000; a file of about 7 GB)."""

#: The most each count option may be, by its name (every command that takes it): checked with
#: :func:`check_positive` before any work, so ``--motions 10**12`` is refused at once instead of
#: planning a billion shards. Each bound is far beyond what the presets use.
MOST: dict[str, int] = {
    "--motions": MAX_MOTIONS,
    "--shard-size": MAX_MOTIONS,
    "--limit": MAX_MOTIONS,
    "--workers": 1024,
    "--epochs": 10_000,
    "--batch-size": 65_536,
    "--samples": 100_000,
    "--members": 100,
    "--latent-dim": 1024,
    "--mcmc-chains": 64,
    "--steps": 100_000,
    "--candidates": 10_000,
}


def check_positive(value: object, arg: str, most: int | None = None) -> int:
    """Return ``value`` as an int in ``[1, most]``.

    Args:
        value: What the user gave.
        arg: The option's name, for the message (``"--motions"``).
        most: The largest value allowed; default :data:`MOST` of ``arg`` (no bound if absent).

    Returns:
        ``int(value)``.

    Raises:
        ValueError: Naming ``arg``, the value and an example, if it is not an integer >= 1, or
            the bound if it is larger.
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{arg}: must be a positive integer, got {value!r}; pass e.g. {arg} 100")
    most = MOST.get(arg) if most is None else most
    if most is not None and value > most:
        raise ValueError(f"{arg}: must be at most {most:,}, got {int(value):,}")
    return int(value)


MAX_SEED = 2**63
"""Seeds must fit a signed 64-bit integer (torch and numpy keep them as int64)."""


def check_seed(value: object, arg: str = "--seed") -> int:
    """Return ``value`` as an int in [0, 2**63) (no negative entropy; torch needs int64).

    Args:
        value: What the user gave.
        arg: The option's name, for the message.

    Returns:
        ``int(value)``.

    Raises:
        ValueError: Naming ``arg``, if it is not an integer >= 0.
    """
    bad = isinstance(value, bool) or not isinstance(value, (int, np.integer))
    if bad or not 0 <= value < MAX_SEED:
        raise ValueError(
            f"{arg}: must be an integer in [0, 2**63), got {value!r}; pass e.g. {arg} 0 "
            "(the default)"
        )
    return int(value)


def check_writable(folder: str | Path, arg: str = "--out") -> Path:
    """Create ``folder`` if needed and check that a file can be written in it.

    Args:
        folder: The folder.
        arg: The option that chose it, for the message.

    Returns:
        ``folder`` as a :class:`~pathlib.Path`.

    Raises:
        PermissionError: Naming ``arg``, the folder, the reason and the fix.
    """
    folder = Path(folder)
    fix = f"choose a folder you can write to with {arg} (e.g. {arg} runs/data)"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-test-"):
            pass
    except OSError as err:
        reason = err.strerror or type(err).__name__
        raise PermissionError(f"{arg}: cannot write to {folder} ({reason}); {fix}") from None
    return folder
