"""One atomic writer: every output file appears whole or not at all.

:func:`atomic_path` yields a temporary path in the target's folder; when the block ends without
an error the temporary file is moved onto the target with ``os.replace`` (atomic on POSIX), and on
any error (an interrupt included) it is removed and the target is left as it was. The helpers
below write text, JSON and bytes through it; HDF5, safetensors and PNG writers write to the
yielded path themselves.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


class LinkedOutput(ValueError):
    """An output path is a symbolic link: nothing is written through it."""


def refuse_link(path: str | Path, arg: str = "output") -> None:
    """Refuse an output ``path`` that is a symbolic link (naming ``arg`` and the link's target).

    Raises:
        LinkedOutput: If ``path`` is a link (broken or not).
    """
    p = Path(path)
    if p.is_symlink():
        raise LinkedOutput(
            f"{arg}: {p} is a symbolic link (to {os.readlink(p)}); ppl-ood does not write "
            "through links, so that a link cannot make it overwrite another file: remove the "
            "link or choose another path (nothing was written)"
        )


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary sibling of ``path``; move it onto ``path`` if the block succeeds.

    The parent folder is created if needed. The temporary name starts with ``.`` and ends with
    ``.tmp`` so that globs of the real files never see it. A target that is a symbolic link is
    refused (:class:`LinkedOutput`): no output is written through a link, whatever it names.
    """
    target = Path(path)
    refuse_link(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; return ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; return ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_json_atomic(path: str | Path, obj: Any, indent: int | None = 1, **kwargs: Any) -> Path:
    """Write ``obj`` as JSON (sorted keys, trailing newline) to ``path`` atomically."""
    kwargs.setdefault("sort_keys", True)
    return write_text_atomic(path, json.dumps(obj, indent=indent, **kwargs) + "\n")
