"""Checks of the user's generation options: each error names the option and the fix."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np


def check_positive(value: object, arg: str) -> int:
    """Return ``value`` as an int >= 1.

    Args:
        value: What the user gave.
        arg: The option's name, for the message (``"--motions"``).

    Returns:
        ``int(value)``.

    Raises:
        ValueError: Naming ``arg``, the value and an example, if it is not an integer >= 1.
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{arg}: must be a positive integer, got {value!r}; pass e.g. {arg} 100")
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
