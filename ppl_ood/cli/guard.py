"""Outputs never overwrite inputs or another kind's files: checked before any work starts.

Every command that writes resolves its inputs and its output to real paths first and refuses:

* an output that is one of the inputs, lies inside an input folder (a checkpoint), or holds
  an input inside it;
* an output of another kind (a dataset or a checkpoint where a prediction goes, a predictor
  checkpoint where a VAE goes, ...), whatever the flags;
* an existing output of the same kind without ``--overwrite`` (or, for training and
  generation, ``--resume``).

A second writer of the same output, while the first runs, is refused by the output's lock
(:mod:`ppl_ood.lock`).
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
        except (OSError, ValueError, RecursionError, AttributeError):  # not a JSON object
            return "other"
    if (folder / "resume" / "meta.json").is_file() or (folder / "train_request.json").is_file():
        return "resume"  # an interrupted training run (killed before or after its first epoch)
    if any(folder.rglob("*.h5")):
        return "data"
    return "other" if any(folder.iterdir()) else None


def check_checkpoint_out(out: Path, what: str, overwrite: bool, resume: bool) -> None:
    """Refuse a training ``--out`` that would replace something else.

    ``--resume`` continues an interrupted run or keeps a finished checkpoint of the same
    request (which request, kind and family is checked by :func:`ppl_ood.workflow.check_resume`
    before any data is read); ``--overwrite`` starts again in a folder of this kind (a finished
    checkpoint or an interrupted run). A run's resume state (``DIR/resume``) and a folder inside
    a checkpoint are never an ``--out`` (:func:`ppl_ood.workflow.refuse_resume_out`).

    Args:
        out: The checkpoint folder.
        what: ``vae`` or ``predictor`` (the command).
        overwrite: ``--overwrite`` was given.
        resume: ``--resume`` was given.

    Raises:
        ValueError: On a file, a resume state, a folder inside a checkpoint, a folder of another
            kind (a dataset, another model's checkpoint), a finished checkpoint or an
            interrupted run of this kind without ``--overwrite`` / ``--resume``, or both flags.
    """
    from ppl_ood.workflow import refuse_resume_out

    if overwrite and resume:
        raise ValueError(
            "--overwrite and --resume: pass one (train again from the start, or continue the run)"
        )
    if out.is_file():
        raise ValueError(f"--out: {out} is a file; training writes a checkpoint *folder* there")
    refuse_resume_out(out)
    if not out.is_dir():
        return
    kind = _kind_of_folder(out)
    want = CHECKPOINT_KINDS[what]
    if kind is None or (kind == "resume" and (resume or overwrite)):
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
            f"--out: {out} holds an interrupted training run; pass --resume to continue it, "
            "--overwrite to start it again, or choose another --out"
        )
    names = {"vae": "a VAE checkpoint", "family": "a predictor checkpoint", "data": "motions data"}
    raise ValueError(
        f"--out: {out} holds {names.get(kind, 'other files')}, not a {what} checkpoint; "
        "choose another --out (nothing was written)"
    )


def check_prediction_out(out: Path, overwrite: bool) -> None:
    """Refuse a ``predict --out`` that is not a prediction file, or one without ``--overwrite``."""
    if out.is_dir():
        raise ValueError(
            f"--out: {out} is a folder; predict writes one file: give a file name (e.g. "
            f"{out}/predictions.json)"
        )
    if not out.exists():
        return
    try:
        doc = json.loads(out.read_text())
        ours = isinstance(doc, dict) and {"config", "motions"} <= set(doc)
    except (OSError, ValueError, UnicodeDecodeError, RecursionError):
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


def check_run_out(out: Path) -> None:
    """Refuse a ``reproduce --out`` that is not a run folder (or a new or empty folder).

    A run folder is recognised by its ``config.json`` of an experiment; whether its settings are
    those of this call is checked by the run itself (:meth:`Run.write_config`), which resumes it
    when they are.

    Raises:
        ValueError: On a file, a checkpoint, a motions dataset or any other non-empty folder.
    """
    if out.is_file():
        raise ValueError(f"--out: {out} is a file; reproduce writes a run *folder* there")
    if not out.is_dir():
        return
    config = out / "config.json"
    if config.is_file():
        try:
            if "experiment" in json.loads(config.read_text()):
                return
        except (OSError, ValueError, UnicodeDecodeError, RecursionError, TypeError):
            pass
    kind = _kind_of_folder(out)
    if kind is None:
        return
    names = {"vae": "a VAE checkpoint", "family": "a predictor checkpoint", "data": "motions data",
             "resume": "an interrupted training run"}  # fmt: skip
    raise ValueError(
        f"--out: {out} holds {names.get(kind, 'files that are not a run folder')}; a run folder "
        "must be new, empty, or an earlier run of `ppl-ood reproduce`: choose another --out "
        "(nothing was written)"
    )


def check_data_out(
    out: Path, finals: Iterable[Path], overwrite: bool, resume: bool, motions: int | None = None
) -> None:
    """Refuse a ``generate --out`` that would write into something else, or replace data silently.

    Args:
        out: The data folder ``DIR``.
        finals: The final files the call would write (``DIR/S/E.h5``).
        overwrite: ``--overwrite`` was given.
        resume: ``--resume`` was given (finished files are kept, not replaced).
        motions: ``--motions``: with ``resume``, a finished file of more motions is refused
            (resuming would shrink it); a larger ``--motions`` extends it.

    Raises:
        ValueError: On a file, a checkpoint folder (or a folder inside one), a run folder's root,
            an existing final file without ``--overwrite`` / ``--resume``, or (``--resume``) a
            finished file larger than ``motions``.
    """
    if out.is_file():
        raise ValueError(f"--out: {out} is a file; generate writes a data *folder* there")
    for folder in (out, *_real(out).parents):
        if (folder / "meta.json").is_file():
            raise ValueError(
                f"--out: {out} is or lies inside the checkpoint {folder}; writing data there "
                "would mix it with the model: choose another --out (nothing was written)"
            )
    if (out / "config.json").is_file() and (out / "data").is_dir():
        raise ValueError(
            f"--out: {out} is a run folder of `ppl-ood reproduce`; its data lives in {out}/data "
            "and is written by the run: choose another --out (nothing was written)"
        )
    if resume and motions is not None:
        _refuse_shrink(list(finals), motions)
    if overwrite or resume:
        return
    existing = [str(f) for f in finals if f.exists()]
    if existing:
        raise ValueError(
            f"--out: {existing[0]} exists"
            + (f" (and {len(existing) - 1} more)" if len(existing) > 1 else "")
            + "; pass --overwrite to generate it again, --resume to keep finished work, or "
            "choose another --out"
        )


def _refuse_shrink(finals: list[Path], motions: int) -> None:
    """Refuse ``generate --resume --motions N`` where a finished file holds more than N motions.

    (A file that is not a readable motions file is left to generation, which replaces it.)
    """
    from ppl_ood.data.storage import DataFileError, num_motions

    for final in finals:
        if not final.is_file():
            continue
        try:
            n = num_motions(final)
        except (DataFileError, OSError):
            continue
        if n > motions:
            raise ValueError(
                f"--motions: {final} is a finished file of {n} motions; --resume with --motions "
                f"{motions} would shrink it to {motions}: pass --motions {n} (or more, to extend "
                f"it) to keep it, --overwrite to generate {motions} motions again, or choose "
                "another --out (nothing was written)"
            )
