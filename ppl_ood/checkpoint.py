"""Checkpoints without pickle: tensors in safetensors, everything else in JSON.

A checkpoint is a directory with two files:

* ``model.safetensors``: the tensors (read with ``safetensors.torch.load_file``, which parses a
  JSON header and raw bytes and never executes code);
* ``meta.json``: ``format_version``, ``kind`` (``"vae"`` / ``"family"`` / ...), the model and
  family config, the training config and record, data provenance, package versions, and a
  manifest of the tensors (name -> shape, dtype) with the SHA-256 of the tensor file.

Both are written to temporary files and moved into place with ``os.replace`` (tensors first,
metadata last), so a reader never sees a half-written file; a crash between the two renames
leaves a tensor file whose hash does not match the metadata, which loading refuses.

Loading refuses an unknown ``format_version``, a tensor file whose hash, names, shapes or dtypes
differ from the manifest, and anything that is not valid JSON/safetensors.
"""

from __future__ import annotations

import hashlib
import json
from importlib import metadata as _md
from pathlib import Path
from typing import Any

from ppl_ood.atomic import atomic_path, write_text_atomic
from ppl_ood.config import sha256_file

FORMAT_VERSION = 1
TENSOR_FILE = "model.safetensors"
META_FILE = "meta.json"


class CheckpointError(ValueError):
    """A checkpoint that cannot be trusted or read (the message says why and what to do)."""


def package_versions() -> dict[str, str | None]:
    """Versions of the packages that define a checkpoint's meaning."""
    out: dict[str, str | None] = {}
    for name in ("ppl-ood", "torch", "pyro-ppl", "safetensors", "numpy"):
        try:
            out[name] = _md.version(name)
        except _md.PackageNotFoundError:
            out[name] = None
    return out


def checkpoint_sha256(path: str | Path) -> str:
    """SHA-256 of a checkpoint folder's weights file (``model.safetensors``)."""
    return sha256_file(Path(path) / TENSOR_FILE)


def provenance(paths: list[str | Path] | None = None, **extra: Any) -> dict:
    """Data provenance: each path with its SHA-256 (``None`` if the file is missing)."""
    files = []
    for p in paths or []:
        p = Path(p)
        files.append({"path": str(p), "sha256": sha256_file(p) if p.is_file() else None})
    return {"files": files, **extra}


def save_checkpoint(out_dir: str | Path, tensors: dict, metadata: dict) -> Path:
    """Write ``tensors`` and ``metadata`` to ``out_dir`` atomically.

    Args:
        out_dir: Directory (created if needed).
        tensors: ``{name: torch.Tensor}``; saved contiguous, on the CPU.
        metadata: JSON-able dict (``kind``, configs, record, provenance, ...).

    Returns:
        ``out_dir`` as a ``Path``.
    """
    import torch
    from safetensors.torch import save_file

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    clean = {}
    for k, v in tensors.items():
        if not isinstance(v, torch.Tensor):
            raise ValueError(f"tensors[{k!r}]: expected a torch.Tensor, got {type(v).__name__}")
        clean[k] = v.detach().to("cpu").contiguous().clone()
    with atomic_path(out / TENSOR_FILE) as tmp:
        save_file(clean, str(tmp))
        digest = sha256_file(tmp)
        meta = {
            **metadata,
            "format_version": FORMAT_VERSION,
            "tensors": {
                k: {"shape": list(v.shape), "dtype": str(v.dtype).replace("torch.", "")}
                for k, v in clean.items()
            },
            "tensor_file": TENSOR_FILE,
            "tensor_sha256": digest,
            "versions": package_versions(),
        }
    write_metadata(out, meta)
    return out


def metadata_sha256(meta: dict) -> str:
    """SHA-256 of ``meta`` (without its ``meta_sha256``) as canonical JSON."""
    body = {k: v for k, v in meta.items() if k != "meta_sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), default=_json_default)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def write_metadata(path: str | Path, meta: dict) -> Path:
    """Write a checkpoint's ``meta.json`` atomically, sealed with its ``meta_sha256``.

    The seal detects a corrupted or truncated ``meta.json`` (any changed byte of its content);
    it is not a signature: whoever edits the file on purpose can seal it again, and the loaders'
    own checks (manifest, tensor checksum, bounds of every config) still apply.
    """
    from ppl_ood.atomic import json_safe

    meta = json_safe(json.loads(json.dumps(meta, default=_json_default)))  # what the file holds
    meta["meta_sha256"] = metadata_sha256(meta)
    text = json.dumps(meta, indent=2, sort_keys=True, allow_nan=False)  # strict JSON
    return write_text_atomic(_dir_of(path) / META_FILE, text)


def _json_default(obj: Any) -> Any:
    from enum import Enum

    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item") and callable(obj.item):  # numpy / torch scalars
        return obj.item()
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"metadata: {type(obj).__name__} is not JSON-serialisable")


def _dir_of(path: str | Path) -> Path:
    p = Path(path)
    if p.is_file() and p.name in (TENSOR_FILE, META_FILE):
        return p.parent
    return p


def read_metadata(path: str | Path) -> dict:
    """Read and check a checkpoint's ``meta.json`` (format version included)."""
    d = _dir_of(path)
    meta_path = d / META_FILE
    if not meta_path.is_file():
        raise FileNotFoundError(
            f"checkpoint: no {META_FILE} in {d}; pass the directory written by a training run"
        )
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(
            f"checkpoint: {meta_path} is not valid JSON ({e}); refusing it"
        ) from None
    except RecursionError:  # e.g. [[[[...]]]] a hundred thousand deep
        raise CheckpointError(
            f"checkpoint: {meta_path} is nested too deeply to be a checkpoint's metadata "
            "(damaged or crafted); refusing it: re-train, or restore the file"
        ) from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"checkpoint: {meta_path} does not hold a JSON object")
    if _depth(meta) > MAX_META_DEPTH:
        raise CheckpointError(
            f"checkpoint: {meta_path} is nested more than {MAX_META_DEPTH} levels deep, which "
            "no checkpoint's metadata is (damaged or crafted); refusing it: re-train, or "
            "restore the file"
        )
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint: {meta_path} has format_version {version!r}; this ppl-ood reads "
            f"format_version {FORMAT_VERSION} only (re-train or convert the checkpoint)"
        )
    seal = meta.get("meta_sha256")  # absent in checkpoints written before the seal existed
    try:
        matches = seal is None or seal == metadata_sha256(meta)
    except (RecursionError, TypeError, ValueError):  # too deep to hash, or not JSON's types
        matches = False
    if not matches:
        raise CheckpointError(
            f"checkpoint: {meta_path} does not match its meta_sha256 (corrupted, or edited by "
            "hand); refusing it: re-train, or restore the file"
        )
    return meta


#: The deepest nesting of lists and objects a ``meta.json`` may have (a real one has about 6).
MAX_META_DEPTH = 64


def _depth(obj: Any) -> int:
    """The nesting depth of JSON lists and objects in ``obj`` (walked without recursion)."""
    deepest, stack = 0, [(obj, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, (dict, list)):
            deepest = max(deepest, depth)
            if depth <= MAX_META_DEPTH:  # deeper is refused anyway: stop walking
                stack.extend((v, depth + 1) for v in (item.values() if isinstance(item, dict)
                                                      else item))  # fmt: skip
    return deepest


def load_checkpoint(path_dir: str | Path) -> tuple[dict, dict]:
    """Load ``(tensors, metadata)`` from a checkpoint directory, verifying it first.

    Raises:
        FileNotFoundError: If the directory or its files are missing.
        CheckpointError: On an unknown format version, a tensor file whose SHA-256, names,
            shapes or dtypes differ from the manifest, or an unreadable file. Nothing is ever
            unpickled.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    d = _dir_of(path_dir)
    meta = read_metadata(d)
    name = meta.get("tensor_file", TENSOR_FILE)
    if not isinstance(name, str) or Path(name).name != name or name in ("", ".", ".."):
        raise CheckpointError(
            f"checkpoint: {d / META_FILE} names the tensor file {name!r}, which is not a file "
            "name inside the checkpoint folder; refusing to read outside it"
        )
    tensor_path = d / name
    if not tensor_path.is_file():
        raise FileNotFoundError(f"checkpoint: tensor file {tensor_path} is missing")
    manifest = meta.get("tensors")
    if not isinstance(manifest, dict):
        raise CheckpointError(f"checkpoint: {d / META_FILE} has no tensor manifest")
    digest = sha256_file(tensor_path)
    if digest != meta.get("tensor_sha256"):
        raise CheckpointError(
            f"checkpoint: {tensor_path} does not match the SHA-256 in {META_FILE} (file "
            "replaced, corrupted or half-written); refusing to load it"
        )
    try:
        tensors = load_file(str(tensor_path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(
            f"checkpoint: {tensor_path} is not a safetensors file ({e})"
        ) from None
    if set(tensors) != set(manifest):
        raise CheckpointError(
            f"checkpoint: tensors {sorted(tensors)} in {tensor_path} do not match the manifest "
            f"{sorted(manifest)}"
        )
    for k, t in tensors.items():
        want = manifest[k]
        dtype = str(t.dtype).replace("torch.", "")
        if list(t.shape) != list(want.get("shape", [])) or dtype != want.get("dtype"):
            raise CheckpointError(
                f"checkpoint: tensor {k!r} is {dtype}{list(t.shape)} but the manifest says "
                f"{want.get('dtype')}{want.get('shape')}"
            )
    return tensors, meta
