"""Save and load the trained models (VAE, predictor families) as checkpoints.

A checkpoint is a folder written by :func:`ppl_ood.checkpoint.save_checkpoint` (safetensors +
JSON, never pickle). A family's checkpoint names its family by its *registered name*
(``meta.json`` ``"family"``); loading looks that name up in
:data:`~ppl_ood.registry.FAMILIES` and refuses a name that is not registered, listing the
registered ones and the ``--plugin`` hint. Nothing read from a checkpoint is ever imported.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ppl_ood.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from ppl_ood.config import UnknownNameError


def _record_dict(record: Any) -> dict | None:
    if record is None:
        return None
    return record.to_dict() if hasattr(record, "to_dict") else dict(record)


def _load_kind(out_dir: str | Path, kind: str, noun: str) -> tuple[dict, dict]:
    """Load a checkpoint and refuse it unless its metadata says it is of ``kind``."""
    tensors, meta = load_checkpoint(out_dir)
    if meta.get("kind") != kind:
        raise CheckpointError(
            f"checkpoint: {out_dir} holds a {meta.get('kind')!r}, not {noun}; "
            f"pass the folder of {noun}"
        )
    return tensors, meta


def save_vae(
    out_dir: str | Path,
    vae: Any,
    train_record: Any = None,
    provenance: dict | None = None,
    train_config: Any = None,
) -> Path:
    """Save a :class:`~ppl_ood.models.vae.VAE` (weights + config + record + provenance)."""
    tensors = {k: v for k, v in vae.state_dict().items()}
    meta = {
        "kind": "vae",
        "config": vae.config(),
        "train_config": _record_dict(train_config),
        "record": _record_dict(train_record),
        "provenance": provenance,
    }
    return save_checkpoint(out_dir, tensors, meta)


def load_vae(out_dir: str | Path) -> Any:
    """Load a VAE saved by :func:`save_vae` (in eval mode)."""
    from ppl_ood.models.vae import VAE

    tensors, meta = _load_kind(out_dir, "vae", "a VAE")
    try:
        vae = VAE.from_config(meta["config"])
        vae.load_state_dict(tensors, strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(
            f"checkpoint: {out_dir} does not hold a VAE this ppl-ood can build: its config or "
            f"tensors do not fit ({str(e).splitlines()[0]}); re-train or check the folder"
        ) from None
    return vae.eval()


def save_family(
    out_dir: str | Path,
    fam: Any,
    train_record: Any = None,
    provenance: dict | None = None,
    train_config: Any = None,
) -> Path:
    """Save a predictor family (its ``state()`` + record + provenance)."""
    tensors, fam_meta = fam.state()
    meta = {
        "kind": "family",
        "family": fam.family_name,
        "family_meta": fam_meta,
        "config": fam.config(),
        "train_config": _record_dict(train_config),
        "record": _record_dict(train_record),
        "provenance": provenance,
    }
    return save_checkpoint(out_dir, tensors, meta)


def load_family(out_dir: str | Path) -> Any:
    """Load a family saved by :func:`save_family`."""
    from ppl_ood.models.families import family_class

    tensors, meta = _load_kind(out_dir, "family", "a predictor family")
    try:
        cls = family_class(meta.get("family"))
    except UnknownNameError as e:
        raise CheckpointError(
            f"checkpoint: {out_dir} holds a family named {meta.get('family')!r}, which is not "
            f"registered here. {e}"
        ) from None
    if not isinstance(meta.get("family_meta"), dict):
        raise CheckpointError(
            f"checkpoint: {out_dir}/meta.json has no 'family_meta' table (the family's "
            "options); the file was edited or cut short: re-train or restore it"
        )
    try:
        return cls.from_state(tensors, meta["family_meta"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(
            f"checkpoint: {out_dir} does not hold a {cls.family_name!r} family this ppl-ood can "
            f"build: its config or tensors do not fit ({e}); re-train or check the folder"
        ) from None
