"""One atomic writer: every output file appears whole or not at all.

:func:`atomic_path` yields a temporary path in the target's folder; when the block ends without
an error the temporary file is moved onto the target with ``os.replace`` (atomic on POSIX), and on
any error (an interrupt included) it is removed and the target is left as it was. The helpers
below write text, JSON and bytes through it; HDF5, safetensors and PNG writers write to the
yielded path themselves. The file gets the mode a plain ``open(path, "w")`` would give it
(``0o666`` less the umask), not the ``0o600`` of a temporary file.

JSON is strict: :func:`write_json_atomic` never writes ``NaN`` or ``Infinity`` (not JSON). A NaN
is written as ``null``, the value missing (a rate per 100 m of a drive that drove no metre, a
score of a set without crashes); an infinite float as the string ``"inf"`` or ``"-inf"`` (the
convention of :meth:`ppl_ood.evaluation.curves.Curve.to_dict`; ``float()`` reads it back), so
that an R-hat of chains that never mixed still says so. A JSON file that the project reads back is
sealed (``write_json_atomic(..., seal=True)``: a ``content_sha256`` field over the canonical JSON
of the rest, :func:`ppl_ood.config.json_sha256`) and read with :func:`read_sealed_json`, which
says what is wrong with a file edited by hand, truncated or written before the seal existed.
"""

from __future__ import annotations

import json
import math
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
        # the mode open(path, "w") would give, not mkstemp's 0o600 (set after the writer ran:
        # some writers, safetensors', replace the temporary file with one of their own)
        os.chmod(tmp, 0o666 & ~_umask())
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


def _umask() -> int:
    """The process's umask (read from ``/proc`` where it can be, so no thread sees it changed)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def json_safe(obj: Any) -> Any:
    """``obj`` for strict JSON: NaN -> ``None`` (``null``), +-inf -> ``"inf"`` / ``"-inf"``.

    Dicts, lists and tuples are walked (tuples become lists, as JSON has them).
    """
    if isinstance(obj, float):
        if math.isnan(obj):
            return None
        return obj if math.isfinite(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def write_json_atomic(
    path: str | Path, obj: Any, indent: int | None = 1, seal: bool = False, **kwargs: Any
) -> Path:
    """Write ``obj`` as strict JSON (sorted keys, trailing newline) to ``path`` atomically.

    Non-finite floats are written as :func:`json_safe` says (NaN as ``null``, infinities as
    ``"inf"``/``"-inf"``): the file is JSON that any reader parses. With ``seal``, ``obj`` (a
    dict) gets a :data:`~ppl_ood.config.SEAL` field over the rest, checked by
    :func:`read_sealed_json`.
    """
    kwargs.setdefault("sort_keys", True)
    obj = json_safe(obj)
    if seal:
        from ppl_ood.config import SEAL, json_sha256

        body = json.loads(json.dumps({k: v for k, v in obj.items() if k != SEAL}, **kwargs))
        obj = body | {SEAL: json_sha256(body)}
    text = json.dumps(obj, indent=indent, allow_nan=False, **kwargs)
    return write_text_atomic(path, text + "\n")


def read_sealed_json(path: str | Path) -> tuple[dict | None, str | None]:
    """A sealed JSON file (:func:`write_json_atomic` with ``seal``) and what is wrong with it.

    Returns:
        ``(obj, None)`` for a whole file whose seal matches (the seal field removed), else
        ``(None, problem)``: a phrase saying why it cannot be trusted (unreadable, not JSON,
        no seal, the seal does not match).
    """
    from ppl_ood.config import SEAL, json_sha256

    try:
        obj = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, RecursionError, ValueError) as err:
        return None, f"not a readable JSON file ({type(err).__name__})"
    if not isinstance(obj, dict):
        return None, "not a JSON object"
    seal = obj.pop(SEAL, None)
    if seal is None:
        return None, f"has no {SEAL} (written before the seal existed, or edited)"
    if seal != json_sha256(obj):
        return None, f"does not match its {SEAL} (edited by hand or corrupted)"
    return obj, None
