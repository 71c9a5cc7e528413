"""Corrupt inputs never give a traceback, a hang or silently changed data.

Seeded random byte flips (1 to 8 bits at random offsets) and truncations (at a random length) of
a real motions file (HDF5) and of a real checkpoint (``meta.json`` and ``model.safetensors``).
Every case must end in one of two ways:

* ``refused``: the reader raises its own error (``DataFileError`` / ``CheckpointError``, both
  ``ValueError``, which the CLI prints as one line and exit status 2), naming the file;
* ``same``: the reader returns exactly what the intact file holds (a flip in bytes the format
  does not use: padding, free space).

Never another exception (a traceback), never more than ``TIMEOUT_S`` (a hang), never changed
data. Run with ``-s`` to print the counts (the README's reliability section quotes them).
"""

from __future__ import annotations

import contextlib
import shutil
import signal

import numpy as np
import pytest
import torch

from ppl_ood.checkpoint import CheckpointError
from ppl_ood.data.storage import DATASETS, DataFileError, read_motions

FLIPS, CUTS = 80, 20  # cases per file
TIMEOUT_S = 20


@contextlib.contextmanager
def deadline(seconds):
    def hang(*_):
        raise TimeoutError(f"no answer within {seconds} s (a hang)")

    old = signal.signal(signal.SIGALRM, hang)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def mutations(data: bytes, seed: int):
    """``FLIPS`` bit-flipped copies and ``CUTS`` truncated copies of ``data`` (seeded)."""
    rng = np.random.default_rng(seed)
    for _ in range(FLIPS):
        out = bytearray(data)
        for offset in rng.integers(0, len(data), rng.integers(1, 9)):
            out[offset] ^= 1 << int(rng.integers(0, 8))
        if bytes(out) != data:
            yield "flip", bytes(out)
    for cut in rng.integers(0, len(data), CUTS):
        yield "cut", data[:cut]


def fuzz(target, load, same, seed):
    """Write each mutation of ``target`` in place, load it, classify; restore; return counts."""
    intact = target.read_bytes()
    counts = {"cases": 0, "refused": 0, "same": 0, "cuts refused": 0}
    try:
        for kind, data in mutations(intact, seed):
            target.write_bytes(data)
            counts["cases"] += 1
            try:
                with deadline(TIMEOUT_S):
                    result = load()
            except (DataFileError, CheckpointError) as err:
                assert target.parent.name in str(err) or target.name in str(err), str(err)
                counts["refused"] += 1
                counts["cuts refused"] += kind == "cut"
                continue
            assert same(result), f"{kind} of {target.name}: loaded, but not what it held"
            counts["same"] += 1
    finally:
        target.write_bytes(intact)
    return counts


@pytest.fixture(scope="module")
def motions_file(make_motions):
    return make_motions(12)


def test_a_corrupt_motions_file_is_refused_never_misread(motions_file, tmp_path):
    path = tmp_path / motions_file.name
    shutil.copy(motions_file, path)
    ref = read_motions(path)

    def same(m):
        return m.attrs == ref.attrs and all(
            np.array_equal(getattr(m, k), getattr(ref, k)) for k in DATASETS
        )

    counts = fuzz(path, lambda: read_motions(path), same, seed=0)
    print(f"\nfuzz motions file ({path.stat().st_size} bytes): {counts}")
    assert counts["cases"] == FLIPS + CUTS == counts["refused"] + counts["same"]
    assert counts["cuts refused"] == CUTS  # a truncated file is never read


@pytest.fixture(scope="module")
def checkpoint(motions_file, tmp_path_factory):
    from ppl_ood.cli import main

    out = tmp_path_factory.mktemp("fuzzck") / "det"
    assert main(["train", "predictor", "--family", "deterministic", "--data", str(motions_file),
                 "--epochs", "1", "--batch-size", "8", "--no-progress", "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("name", ["meta.json", "model.safetensors"])
def test_a_corrupt_checkpoint_is_refused_never_misread(checkpoint, tmp_path, name):
    from ppl_ood.models.io import load_family

    folder = tmp_path / "det"
    shutil.copytree(checkpoint, folder)
    ref = load_family(folder)

    def same(fam):
        (a, meta_a), (b, meta_b) = fam.state(), ref.state()
        return meta_a == meta_b and a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    counts = fuzz(folder / name, lambda: load_family(folder), same, seed=1)
    print(f"\nfuzz checkpoint {name} ({(folder / name).stat().st_size} bytes): {counts}")
    assert counts["cases"] == FLIPS + CUTS == counts["refused"]  # both files are sealed
