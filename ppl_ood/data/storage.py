"""HDF5 storage of motions (docs/architecture.md, data contract): atomic writes, checked reads.

One file holds the motions of one environment::

    images    uint8   (N, 36, 64, 3)   the front-camera image at each motion's start (H, W, C)
    actions   float32 (N, 16)          steering per step, normalised to [-1, 1]
    collided  uint8   (N, 16)          cumulative labels: 1 if collided at or before step t
    pose      float32 (N, 3)           (x, y, yaw) of the car at each motion's start
    env       int64   (N,)             index of the environment in its scenario
    hit_kind  uint8   (N,)             what the car hit first: an index into :data:`HIT_KINDS`
                                       ("none", "wall", then the object kinds)
    hit_index int16   (N,)             the object hit first (its index in the environment's
                                       ``objects``), -1 for a wall, -2 when the motion is free
    hit_step  int8    (N,)             the step of the first collision, -1 when free

(the three ``hit_*`` datasets since ``schema_version`` 2; version-1 files still load, without crash
attribution: :attr:`MotionArrays.has_attribution` is False) and root attributes (``schema_version``
and the provenance of :func:`provenance_attrs`). Files are written with ``track_times=False`` and
fixed chunking/compression, so the same arrays and attributes give the same bytes. Readers never
unpickle anything.

Every file written since the attribute existed carries ``content_sha256``: the SHA-256 of its
other attributes (canonical JSON) and of every dataset's bytes. :func:`read_motions` of a whole
file checks it, so a flipped byte that still decompresses, or an edit by hand, is refused
(reads of selected rows, and files without the attribute, are not checked).

Before anything is read, :func:`open_motions` checks what a file *declares*: every dataset is a
plain one stored in the file itself (no external storage, no virtual dataset, no soft or external
link: those would read other files), every chunk its shape declares was written (a tiny file that
declares millions of motions is refused, not read as zeros), and its motions fit in memory
(:func:`memory_limit`: half the machine's memory, or ``$PPL_OOD_MAX_BYTES``).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ppl_ood.config import sha256_file as file_sha256  # noqa: F401  (re-exported)
from ppl_ood.sim.car import HORIZON, IMAGE_SHAPE
from ppl_ood.sim.scenarios import OBJECT_KEYS
from ppl_ood.task import CRASH_STEP_2S

SCHEMA_VERSION = 2
"""Version of the layout above; bump it when a dataset or a required attribute changes."""

#: The versions this ppl-ood reads (1: without the crash-attribution datasets).
READABLE_VERSIONS = (1, 2)

#: Names of the ``hit_kind`` codes: 0 none, 1 wall, then the object kinds.
HIT_KINDS: tuple[str, ...] = ("none", "wall", *OBJECT_KEYS)

REGENERATE = "regenerate it with `ppl-ood generate`"

#: name -> (dtype, shape after the leading N)
DATASETS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "images": (np.dtype(np.uint8), tuple(IMAGE_SHAPE)),
    "actions": (np.dtype(np.float32), (HORIZON,)),
    "collided": (np.dtype(np.uint8), (HORIZON,)),
    "pose": (np.dtype(np.float32), (3,)),
    "env": (np.dtype(np.int64), ()),
    "hit_kind": (np.dtype(np.uint8), ()),
    "hit_index": (np.dtype(np.int16), ()),
    "hit_step": (np.dtype(np.int8), ()),
}

#: The datasets of crash attribution (absent from version-1 files).
ATTRIBUTION = ("hit_kind", "hit_index", "hit_step")

#: Bytes one motion takes in memory, all datasets together (6,912 of them the image).
ROW_BYTES = sum(int(dtype.itemsize) * int(np.prod(tail, dtype=np.int64)) for dtype, tail in
                DATASETS.values())  # fmt: skip

#: The environment variable that sets the most bytes a motions file may need in memory.
MAX_BYTES_ENV = "PPL_OOD_MAX_BYTES"

#: Without :data:`MAX_BYTES_ENV`, the share of the machine's physical memory a file may need.
MEMORY_FRACTION = 0.5

#: motions per HDF5 chunk (the images chunk is 256 * 6912 bytes, about 1.8 MB before compression)
CHUNK_MOTIONS = 256
COMPRESSION = "gzip"
COMPRESSION_OPTS = 1


class DataFileError(ValueError):
    """A motions file that is missing, unreadable or does not follow the data contract."""


def _size(n: int) -> str:
    """``n`` bytes for a message: ``12.9 GiB (13,852,000,000 bytes)``."""
    unit = next((u for u in ("TiB", "GiB", "MiB", "KiB") if n >= 1024 ** ("KMGT".index(u[0]) + 1)),
                "B")  # fmt: skip
    scaled = n / 1024 ** ("KMGT".index(unit[0]) + 1) if unit != "B" else n
    return f"{scaled:.3g} {unit} ({n:,} bytes)"


def memory_limit() -> tuple[int, str]:
    """The most bytes the arrays of one motions file may take in memory, and where it comes from.

    ``$PPL_OOD_MAX_BYTES`` (a positive integer of bytes) when set; otherwise
    :data:`MEMORY_FRACTION` of the machine's physical memory (16 GiB assumed where the system
    does not say).

    Returns:
        ``(bytes, what set it)``, the second for messages.

    Raises:
        DataFileError: If ``$PPL_OOD_MAX_BYTES`` is set but not a positive integer.
    """
    raw = os.environ.get(MAX_BYTES_ENV, "").strip()
    if raw:
        try:
            n = int(raw)
        except ValueError:
            n = 0
        if n < 1:
            raise DataFileError(
                f"${MAX_BYTES_ENV}: must be a positive integer of bytes, got {raw!r}; e.g. "
                f"{MAX_BYTES_ENV}={64 * 2**30} for 64 GiB, or unset it (half the memory)"
            )
        return n, f"${MAX_BYTES_ENV}"
    try:
        total = int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):  # pragma: no cover - not a POSIX system
        total = 16 * 2**30
    return int(total * MEMORY_FRACTION), f"{MEMORY_FRACTION:.0%} of this machine's memory"


def check_memory(nbytes: int, where: str, what: str) -> None:
    """Refuse to read ``nbytes`` into memory when that exceeds :func:`memory_limit`.

    Args:
        nbytes: What the read would allocate.
        where: The file (or files), for the message.
        what: What needs the bytes (``"its 2000000 motions"``), for the message.

    Raises:
        DataFileError: Naming the file, the bytes needed, the limit and how to raise it.
    """
    limit, source = memory_limit()
    if nbytes > limit:
        raise DataFileError(
            f"{where}: {what} need {_size(nbytes)} of memory, more than the limit of "
            f"{_size(limit)} ({source}); raise it with {MAX_BYTES_ENV}=<bytes> if the machine "
            "has the memory, or use fewer motions"
        )


#: What h5py raises on a corrupt file past its superblock (a damaged header, B-tree or filter).
H5_ERRORS = (OSError, KeyError, RuntimeError, ValueError, TypeError, UnicodeDecodeError)


@dataclass
class MotionArrays:
    """The arrays of one motions file (numpy, the stored dtypes) and its root attributes.

    Attributes:
        images: uint8 (N, 36, 64, 3).
        actions: float32 (N, 16) in [-1, 1].
        collided: uint8 (N, 16), cumulative.
        pose: float32 (N, 3).
        env: int64 (N,).
        hit_kind: uint8 (N,) codes into :data:`HIT_KINDS`, or None (a version-1 file).
        hit_index: int16 (N,) object hit first (-1 wall, -2 none), or None.
        hit_step: int8 (N,) step of the first collision (-1 none), or None.
        attrs: Root attributes (JSON strings left as strings).
    """

    images: np.ndarray
    actions: np.ndarray
    collided: np.ndarray
    pose: np.ndarray
    env: np.ndarray
    hit_kind: np.ndarray | None = None
    hit_index: np.ndarray | None = None
    hit_step: np.ndarray | None = None
    attrs: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def has_attribution(self) -> bool:
        """Whether the file says what each crash hit (``schema_version`` >= 2)."""
        return self.hit_kind is not None

    def arrays(self) -> dict[str, np.ndarray]:
        """Return the datasets present as a name -> array dict."""
        return {name: getattr(self, name) for name in DATASETS if getattr(self, name) is not None}

    def hit_kind_names(self) -> np.ndarray:
        """(N,) the kind hit first as strings (``"none"``, ``"wall"``, ``"cone"``, ...).

        Raises:
            DataFileError: For a version-1 file (no attribution).
        """
        if self.hit_kind is None:
            raise DataFileError(f"this file has no crash attribution (schema 1); {REGENERATE}")
        return np.asarray(HIT_KINDS, dtype=object)[self.hit_kind]

    @property
    def spec(self) -> dict[str, Any]:
        """The environment's resolved config (the ``env_config`` attribute, parsed)."""
        return json.loads(self.attrs.get("env_config", "{}"))


def check_arrays(
    arrays: Mapping[str, np.ndarray], where: str = "arrays", version: int = SCHEMA_VERSION
) -> int:
    """Check names, dtypes and shapes of the datasets of schema ``version``; return N.

    Args:
        arrays: name -> array for every entry of :data:`DATASETS` (version 1: without the
            attribution datasets).
        where: What to call the arrays in a message (a file name).
        version: The schema version the arrays follow.

    Returns:
        The common leading length N.

    Raises:
        DataFileError: On a missing dataset, a wrong dtype or shape, or mismatched lengths.
    """
    names = [n for n in DATASETS if version >= 2 or n not in ATTRIBUTION]
    missing = [name for name in names if name not in arrays]
    if missing:
        raise DataFileError(f"{where}: missing dataset(s) {missing}; {REGENERATE}")
    lengths = {}
    for name in names:
        dtype, tail = DATASETS[name]
        arr = arrays[name]
        if np.dtype(arr.dtype) != dtype:
            raise DataFileError(
                f"{where}: dataset {name!r} has dtype {arr.dtype}, expected {dtype}; {REGENERATE}"
            )
        if tuple(arr.shape[1:]) != tail or len(arr.shape) != 1 + len(tail):
            expected = ("N", *tail)
            raise DataFileError(
                f"{where}: dataset {name!r} has shape {tuple(arr.shape)}, expected "
                f"{expected}; {REGENERATE}"
            )
        lengths[name] = int(arr.shape[0])
    if len(set(lengths.values())) != 1:
        raise DataFileError(f"{where}: datasets have different lengths {lengths}; {REGENERATE}")
    return next(iter(lengths.values()))


def _attr_value(value: Any) -> Any:
    """Turn a Python value into something HDF5 stores as a plain attribute."""
    if isinstance(value, (dict, list, tuple)):
        return json.dumps(value, sort_keys=True)
    if value is None:
        return "null"
    return value


CONTENT_ATTR = "content_sha256"
"""The root attribute that seals a file's attributes and datasets."""

_BLOCK = 4096  # motions per block when hashing a stored dataset


def _attrs_json(attrs: Mapping[str, Any]) -> bytes:
    """The attributes (but the seal) as canonical JSON, as :func:`_decode_attrs` gives them."""
    body = {k: v for k, v in attrs.items() if k != CONTENT_ATTR}

    def default(obj: Any) -> Any:
        return obj.tolist() if hasattr(obj, "tolist") else str(obj)

    return json.dumps(body, sort_keys=True, separators=(",", ":"), default=default).encode()


def content_sha256(attrs: Mapping[str, Any], arrays: Mapping[str, Any]) -> str:
    """The seal of a motions file: SHA-256 of its attributes and datasets (in contract order).

    Args:
        attrs: The decoded root attributes (the seal itself is left out).
        arrays: name -> array or h5py dataset (hashed in blocks of rows).
    """
    h = hashlib.sha256(_attrs_json(attrs))
    for name, (dtype, _) in DATASETS.items():
        if name not in arrays:
            continue
        data = arrays[name]
        h.update(name.encode())
        for start in range(0, len(data), _BLOCK):
            block = np.ascontiguousarray(data[start : start + _BLOCK], dtype=dtype)
            h.update(memoryview(block).cast("B"))
    return h.hexdigest()


def write_motions(path: str | Path, arrays: Mapping[str, np.ndarray], attrs: Mapping) -> Path:
    """Write one motions file atomically (temporary file, then ``os.replace``).

    Args:
        path: Destination ``.h5`` file; its folder must exist.
        arrays: The datasets of :data:`DATASETS`, checked before anything is written.
        attrs: Root attributes; dicts and lists are stored as JSON strings.
            ``schema_version`` is set here.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    n = check_arrays(arrays, where=str(path))
    with AtomicH5(path, n, attrs) as h5:
        for name in DATASETS:
            h5.write(name, 0, arrays[name])
    return path


class AtomicH5:
    """An HDF5 motions file written in pieces to a temporary name and renamed on success.

    Used as ``with AtomicH5(path, n, attrs) as f: f.write("images", start, block)``. On any
    error the temporary file is removed and ``path`` is left as it was.
    """

    def __init__(self, path: str | Path, n: int, attrs: Mapping) -> None:
        self.path = Path(path)
        self.tmp = self.path.with_name(f"{self.path.name}.tmp-{os.getpid()}")
        self.n = int(n)
        self.attrs = dict(attrs)
        self._file: h5py.File | None = None

    def __enter__(self) -> AtomicH5:
        self._file = h5py.File(self.tmp, "w", libver="earliest")
        f = self._file
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["hit_kinds"] = json.dumps(list(HIT_KINDS))
        for key in sorted(self.attrs):
            if key not in ("schema_version", "hit_kinds"):
                f.attrs[key] = _attr_value(self.attrs[key])
        for name, (dtype, tail) in DATASETS.items():
            chunk = (max(1, min(CHUNK_MOTIONS, self.n)), *tail)
            f.create_dataset(
                name,
                shape=(self.n, *tail),
                dtype=dtype,
                chunks=chunk if self.n > 0 else None,
                compression=COMPRESSION if self.n > 0 else None,
                compression_opts=COMPRESSION_OPTS if self.n > 0 else None,
                shuffle=name != "images" and self.n > 0,
                track_times=False,
            )
        return self

    def write(self, name: str, start: int, block: np.ndarray) -> None:
        """Write ``block`` into dataset ``name`` at rows ``start:start + len(block)``."""
        assert self._file is not None
        dtype = DATASETS[name][0]
        self._file[name][start : start + len(block)] = np.asarray(block, dtype=dtype)

    def __exit__(self, exc_type, exc, tb) -> None:
        assert self._file is not None
        ok = exc_type is None
        try:
            if ok:  # seal what was written, read back from the file itself
                f = self._file
                f.attrs[CONTENT_ATTR] = content_sha256(_decode_attrs(f.attrs), f)
        except BaseException:  # an error or Ctrl-C while sealing: the old file stays
            ok = False
            raise
        finally:
            try:
                self._file.close()
            except BaseException:
                ok = False
                raise
            finally:
                self._file = None
                if ok:
                    os.replace(self.tmp, self.path)
                else:
                    self.tmp.unlink(missing_ok=True)


def open_motions(path: str | Path) -> h5py.File:
    """Open a motions file read-only after checking that it follows the data contract.

    Args:
        path: A ``.h5`` file written by :func:`write_motions`.

    Returns:
        The open :class:`h5py.File` (the caller closes it).

    Raises:
        FileNotFoundError: If ``path`` does not exist.
        DataFileError: If the file is truncated or corrupt, has another ``schema_version``, or
            a dataset is missing or has the wrong dtype, shape or length.
    """
    path = Path(path)
    if path.is_dir():
        raise FileNotFoundError(
            f"{path}: is a folder, not a motions file; pass its files (DIR/<scenario>/<env>.h5)"
        )
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no such motions file; {REGENERATE} (it writes DIR/<scenario>/<env>.h5)"
        )
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise DataFileError(
            f"{path}: not a readable HDF5 file (truncated or corrupt: {err}); {REGENERATE}"
        ) from None
    try:
        _check_links(f, path)
        version = f.attrs.get("schema_version")
        if version is None:
            raise DataFileError(f"{path}: no 'schema_version' attribute; {REGENERATE}")
        if int(version) not in READABLE_VERSIONS:
            raise DataFileError(
                f"{path}: schema_version {int(version)} is not a supported version "
                f"{READABLE_VERSIONS}; {REGENERATE} with this version of ppl-ood"
            )
        n = check_arrays(
            {k: f[k] for k in DATASETS if k in f}, where=str(path), version=int(version)
        )
        _check_storage(f, path, n)
    except DataFileError:
        f.close()
        raise
    except H5_ERRORS as err:  # a corrupt header, attribute or link inside an openable file
        f.close()
        raise DataFileError(
            f"{path}: corrupt HDF5 structure ({type(err).__name__}: {err}); {REGENERATE}"
        ) from None
    except BaseException:
        f.close()
        raise
    return f


def link_kind(f: h5py.File, name: str) -> str | None:
    """What the root member ``name`` links to, read without following it (None: held here).

    ``"an external link to FILE:PATH"``, ``"a soft link to PATH"``; every HDF5 file this
    project reads (motions, results) holds its data itself, so any link is refused.
    """
    link = f.get(name, getlink=True)
    if isinstance(link, h5py.HardLink):
        return None
    if isinstance(link, h5py.ExternalLink):
        return f"an external link to {link.filename}:{link.path}"
    if isinstance(link, h5py.SoftLink):
        return f"a soft link to {link.path}"
    return f"a link of another kind ({type(link).__name__})"  # pragma: no cover


def storage_kind(d: h5py.Dataset) -> str | None:
    """How dataset ``d`` is stored when not in the file itself (None: it is)."""
    if d.is_virtual:
        return "a virtual dataset"
    return "stored in external file(s)" if d.external else None


def _check_links(f: h5py.File, path: Path) -> None:
    """Refuse soft and external links at the root (read without following them)."""
    for name in f:  # iterating the names follows no link
        kind = link_kind(f, name)
        if kind is None:
            continue
        raise DataFileError(
            f"{path}: {name!r} is {kind}; a motions file holds its data itself and ppl-ood "
            f"follows no link; {REGENERATE}"
        )


def _check_storage(f: h5py.File, path: Path, n: int) -> None:
    """Each dataset is stored in the file itself and whole, and the motions fit in memory."""
    for name in DATASETS:
        if name not in f:
            continue
        d = f[name]
        kind = storage_kind(d)
        if kind is not None:
            raise DataFileError(
                f"{path}: dataset {name!r} is {kind}; a motions file holds its data itself and "
                f"ppl-ood reads no other file; {REGENERATE}"
            )
        if n == 0:
            continue
        if d.chunks is not None:
            need = int(np.prod([-(-s // c) for s, c in zip(d.shape, d.chunks)], dtype=np.int64))
            have = int(d.id.get_num_chunks())
        else:
            need = int(n * d.dtype.itemsize * np.prod(d.shape[1:], dtype=np.int64))
            have = int(d.id.get_storage_size())
        if have < need:
            raise DataFileError(
                f"{path}: declares {n} motions, but dataset {name!r} stores only part of them "
                f"({have} of {need} {'chunks' if d.chunks is not None else 'bytes'} written): "
                f"cut short, or not written by ppl-ood; {REGENERATE}"
            )
    check_memory(n * ROW_BYTES, str(path), f"its {n} motions")


def num_motions(path: str | Path) -> int:
    """The number of motions in a motions file (reads only the shape)."""
    with open_motions(path) as f:
        return int(f["images"].shape[0])


def crash_shares(path: str | Path) -> dict[str, float] | None:
    """Per cause (``wall`` or an object kind), its share of the file's crashes within 2 s.

    Returns ``None`` for a version-1 file (no attribution) and ``{}`` when nothing crashes.
    """
    with open_motions(path) as f:
        if "hit_kind" not in f:
            return None
        crashed = np.asarray(f["collided"][:, CRASH_STEP_2S]).astype(bool)
        kinds = np.asarray(f["hit_kind"])
        _refuse(kinds >= len(HIT_KINDS), _BAD_KIND, str(path), np.arange(len(kinds)), REGENERATE)
        kinds = kinds[crashed]
    if not len(kinds):
        return {}
    counts = np.bincount(kinds, minlength=len(HIT_KINDS))
    return {HIT_KINDS[i]: float(c) / len(kinds) for i, c in enumerate(counts) if c}


def read_attrs(path: str | Path) -> dict[str, Any]:
    """Return the root attributes of a validated motions file.

    Args:
        path: A motions ``.h5`` file.

    Returns:
        name -> value; bytes decoded to str, numpy scalars to Python numbers, JSON left as str.
    """
    with open_motions(path) as f:
        return _decode_attrs(f.attrs)


def _decode_attrs(attrs: h5py.AttributeManager) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in attrs.items():
        if isinstance(value, bytes):
            value = value.decode()
        elif isinstance(value, np.generic):
            value = value.item()
        out[key] = value
    return out


def read_motions(path: str | Path, rows: slice | np.ndarray | None = None) -> MotionArrays:
    """Read (part of) a validated motions file into memory.

    Args:
        path: A ``.h5`` motions file.
        rows: Optional selection of motions (a slice or sorted index array); all by default.

    Returns:
        The arrays in their stored dtypes and the root attributes.

    Raises:
        FileNotFoundError, DataFileError: As :func:`open_motions`; also when the data itself
            cannot be decompressed (a file truncated inside a dataset), its values break the
            contract (:func:`check_values`: the message names the first bad row), or a whole
            file does not match its ``content_sha256``.
    """
    with open_motions(path) as f:
        sel = slice(None) if rows is None else rows
        try:
            arrays = {name: np.asarray(f[name][sel]) for name in DATASETS if name in f}
            attrs = _decode_attrs(f.attrs)
        except DataFileError:
            raise
        except H5_ERRORS as err:
            raise DataFileError(
                f"{path}: cannot read the data (truncated or corrupt: {err}); {REGENERATE}"
            ) from None
        row_ids = np.arange(int(f["actions"].shape[0]))[sel]
        hits = {k: arrays[k] for k in ATTRIBUTION if k in arrays}
        check_values(arrays["actions"], arrays["collided"], str(path), row_ids,
                     pose=arrays["pose"], **hits)  # fmt: skip
        seal = attrs.get(CONTENT_ATTR)
        if rows is None and seal is not None and attrs.get("schema_version") == SCHEMA_VERSION:
            if content_sha256(attrs, arrays) != seal:
                raise DataFileError(
                    f"{path}: its data or attributes do not match its {CONTENT_ATTR} (corrupted, "
                    f"or edited by hand); {REGENERATE}"
                )
        return MotionArrays(**arrays, attrs=attrs)


_BAD_KIND = f"has a hit_kind that is not a code of {list(HIT_KINDS)} (0 to {len(HIT_KINDS) - 1})"


def _refuse(mask: np.ndarray, what: str, where: str, rows: np.ndarray, fix: str) -> None:
    """Raise naming the first row of ``mask`` (and how many more) unless ``mask`` is all False."""
    bad = np.flatnonzero(mask)
    if len(bad):
        r = bad[0]
        raise DataFileError(f"{where}: row {int(rows[r])} (and {len(bad) - 1} more) {what}; {fix}")


def check_values(
    actions: np.ndarray,
    collided: np.ndarray,
    where: str,
    rows: np.ndarray | None = None,
    fix: str = REGENERATE,
    *,
    pose: np.ndarray | None = None,
    hit_kind: np.ndarray | None = None,
    hit_index: np.ndarray | None = None,
    hit_step: np.ndarray | None = None,
) -> None:
    """Refuse actions outside [-1, 1] (or not finite) and labels that are not cumulative 0/1.

    Args:
        actions: (N, 16) steering.
        collided: (N, 16) labels: each 0 or 1, and once 1 always 1 (the car stays crashed).
        where: The file, for the message.
        rows: (N,) the rows' indices in the file (for the message); ``arange(N)`` if None.
        fix: What the message suggests.
        pose: (N, 3) start poses, when given: finite.
        hit_kind: (N,) when given: codes into :data:`HIT_KINDS`.
        hit_index: (N,) when given: an object index, -1 (a wall) or -2 (free).
        hit_step: (N,) when given: a step in [0, 16) or -1 (free).

    Raises:
        DataFileError: Naming the file, the first bad row and what is wrong with it.
    """
    rows = np.arange(len(actions)) if rows is None else np.asarray(rows)

    def refuse(mask: np.ndarray, what: str) -> None:
        _refuse(mask, what, where, rows, fix)

    a = np.asarray(actions, dtype=np.float64)
    refuse(~np.isfinite(a).all(1) | (np.abs(a) > 1.0).any(1),
           "has actions outside [-1, 1] or not finite")  # fmt: skip
    y = np.asarray(collided)
    refuse(~np.isin(y, (0, 1)).all(1), "has labels other than 0 and 1")
    back = (np.diff(y.astype(np.int16), axis=1) < 0).any(1)
    refuse(back, "has labels that go from 1 back to 0 (a crash is final: labels are cumulative)")
    if pose is not None:
        refuse(~np.isfinite(np.asarray(pose, dtype=np.float64)).all(1), "has a pose not finite")
    if hit_kind is not None:
        refuse(np.asarray(hit_kind) >= len(HIT_KINDS), _BAD_KIND)
    if hit_index is not None:
        refuse(np.asarray(hit_index) < -2, "has a hit_index below -2 (-1 a wall, -2 free)")
    if hit_step is not None:
        s = np.asarray(hit_step)
        refuse((s < -1) | (s >= HORIZON), f"has a hit_step outside [-1, {HORIZON - 1}]")
