"""Outputs never overwrite inputs or another kind's files: checked before any work starts.

Every command that writes resolves its inputs and its output to real paths first and refuses:

* an output that is one of the inputs, lies inside an input folder (a checkpoint), or holds
  an input inside it;
* an output of another kind (a dataset or a checkpoint where a prediction goes, a predictor
  checkpoint where a VAE goes, ...), whatever the flags;
* an existing output of the same kind without ``--overwrite`` (or, for training, ``--resume``).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

#: What ``meta.json`` says a checkpoint folder holds (``models.io``), per training command.
CHECKPOINT_KINDS = {"vae": "vae", "predictor": "family"}


def _real(p: str | Path) -> Path:
    return Path(p).expanduser().resolve()


def refuse_overlap(out: str | Path, out_arg: str, inputs: Iterable[tuple[str, str | Path]]) -> None:
    """Refuse an output that is, lies inside, or contains one of the inputs.

    Args:
        out: The output path.
        out_arg: Its option (``--out``).
        inputs: ``(option, path)`` of every input (files and checkpoint folders).

    Raises:
        ValueError: Naming both options and paths.
    """
    o = _real(out)
    for arg, path in inputs:
        if path is None:
            continue
        i = _real(path)
        if o == i or i in o.parents or o in i.parents:
            how = "is" if o == i else ("lies inside" if i in o.parents else "contains")
            raise ValueError(
                f"{out_arg}: {out} {how} the input {arg} {path}; writing there would destroy "
                f"the input: choose another {out_arg}"
            )


def _kind_of_folder(folder: Path) -> str | None:
    """What a folder holds: ``vae``, ``family``, ``resume``, ``data``, ``other`` or ``None``.

    A checkpoint's kind, ``data`` for one with motions files, ``other`` for a non-empty folder
    of something else, ``None`` for an empty one.
    """
    meta = folder / "meta.json"
    if meta.is_file():
        try:
            return str(json.loads(meta.read_text()).get("kind", "other"))
        except (OSError, ValueError):
            return "other"
    if (folder / "resume" / "meta.json").is_file():
        return "resume"
    if any(folder.rglob("*.h5")):
        return "data"
    return "other" if any(folder.iterdir()) else None


def check_checkpoint_out(out: Path, what: str, overwrite: bool, resume: bool) -> None:
    """Refuse a training ``--out`` that would replace something else.

    Args:
        out: The checkpoint folder.
        what: ``vae`` or ``predictor`` (the command).
        overwrite: ``--overwrite`` was given.
        resume: ``--resume`` was given.

    Raises:
        ValueError: On a file, a folder of another kind (a dataset, another model's checkpoint),
            or a finished checkpoint of this kind without ``--overwrite`` / ``--resume``.
    """
    if out.is_file():
        raise ValueError(f"--out: {out} is a file; training writes a checkpoint *folder* there")
    if not out.is_dir():
        return
    kind = _kind_of_folder(out)
    want = CHECKPOINT_KINDS[what]
    if kind is None or (kind == "resume" and resume):
        return
    if kind == want:
        if overwrite or resume:
            return
        raise ValueError(
            f"--out: {out} already holds a trained {what} checkpoint; pass --overwrite to replace "
            "it, --resume to continue it, or choose another --out"
        )
    if kind == "resume":
        raise ValueError(
            f"--out: {out} holds an interrupted training run; pass --resume to continue it, or "
            "choose another --out"
        )
    names = {"vae": "a VAE checkpoint", "family": "a predictor checkpoint", "data": "motions data"}
    raise ValueError(
        f"--out: {out} holds {names.get(kind, 'other files')}, not a {what} checkpoint; "
        "choose another --out (nothing was written)"
    )


def check_prediction_out(out: Path, overwrite: bool) -> None:
    """Refuse a ``predict --out`` that is not a prediction file, or one without ``--overwrite``."""
    if out.is_dir():
        raise ValueError(f"--out: {out} is a folder; pass a FILE.json")
    if not out.exists():
        return
    try:
        doc = json.loads(out.read_text())
        ours = isinstance(doc, dict) and {"config", "motions"} <= set(doc)
    except (OSError, ValueError, UnicodeDecodeError):
        ours = False
    if not ours:
        raise ValueError(
            f"--out: {out} exists and is not a prediction file of `ppl-ood predict`; choose "
            "another --out (nothing was written)"
        )
    if not overwrite:
        raise ValueError(
            f"--out: {out} already holds predictions; pass --overwrite to replace them, or "
            "choose another --out"
        )
