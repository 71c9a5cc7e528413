"""The HDF5 data contract: round trip, reproducible bytes, and clear errors on bad files."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from ppl_ood.data.storage import (
    SCHEMA_VERSION,
    DataFileError,
    file_sha256,
    read_attrs,
    read_motions,
    write_motions,
)

ATTRS = {"dt": 0.25, "scenario": "textures", "env_config": {"a": [1, 2]}, "seed": 3}


def test_round_trip_and_attrs(motion_arrays, tmp_path):
    arrays = motion_arrays()
    path = write_motions(tmp_path / "m.h5", arrays, ATTRS)
    m = read_motions(path)
    assert len(m) == 10
    for name, arr in arrays.items():
        got = getattr(m, name)
        assert got.dtype == arr.dtype and got.shape == arr.shape
        np.testing.assert_array_equal(got, arr)
    assert m.attrs["schema_version"] == SCHEMA_VERSION
    assert m.attrs["scenario"] == "textures" and m.attrs["seed"] == 3
    assert m.spec == {"a": [1, 2]}  # dicts are stored as JSON
    assert read_attrs(path)["dt"] == 0.25
    assert not list(tmp_path.glob("*.tmp-*"))  # the temporary file was renamed away


def test_rows_selection(motion_arrays, tmp_path):
    arrays = motion_arrays()
    path = write_motions(tmp_path / "m.h5", arrays, ATTRS)
    m = read_motions(path, rows=np.array([1, 4, 7]))
    np.testing.assert_array_equal(m.images, arrays["images"][[1, 4, 7]])


def test_same_arrays_give_same_bytes(motion_arrays, tmp_path):
    a = write_motions(tmp_path / "a.h5", motion_arrays(), ATTRS)
    b = write_motions(tmp_path / "b.h5", motion_arrays(), ATTRS)
    assert file_sha256(a) == file_sha256(b)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.h5.*ppl-ood generate"):
        read_motions(tmp_path / "nope.h5")


def test_truncated_file(motion_arrays, tmp_path):
    path = write_motions(tmp_path / "m.h5", motion_arrays(50), ATTRS)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataFileError, match=r"m\.h5.*(truncated or corrupt).*ppl-ood generate"):
        read_motions(path)


def test_garbage_file(tmp_path):
    path = tmp_path / "g.h5"
    path.write_bytes(b"not an hdf5 file at all" * 10)
    with pytest.raises(DataFileError, match=r"g\.h5: not a readable HDF5 file"):
        read_motions(path)


def test_other_schema_version(motion_arrays, tmp_path):
    path = write_motions(tmp_path / "m.h5", motion_arrays(), ATTRS)
    with h5py.File(path, "r+") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION + 1
    with pytest.raises(DataFileError, match=r"m\.h5: schema_version 3 is not a supported version"):
        read_motions(path)
    with h5py.File(path, "r+") as f:
        del f.attrs["schema_version"]
    with pytest.raises(DataFileError, match=r"no 'schema_version' attribute"):
        read_motions(path)


@pytest.mark.parametrize(
    ("name", "bad", "match"),
    [
        ("images", np.zeros((10, 36, 64, 3), np.float32), r"'images' has dtype float32"),
        ("images", np.zeros((10, 64, 36, 3), np.uint8), r"'images' has shape \(10, 64, 36, 3\)"),
        ("collided", np.zeros((10, 15), np.uint8), r"'collided' has shape"),
        ("actions", np.zeros((9, 16), np.float32), r"different lengths"),
        ("pose", None, r"missing dataset\(s\) \['pose'\]"),
    ],
)
def test_contract_violations(motion_arrays, tmp_path, name, bad, match):
    path = write_motions(tmp_path / "m.h5", motion_arrays(), ATTRS)
    with h5py.File(path, "r+") as f:
        del f[name]
        if bad is not None:
            f.create_dataset(name, data=bad)
    with pytest.raises(DataFileError, match=match):
        read_motions(path)
    arrays = motion_arrays()
    if bad is None:
        del arrays[name]
    else:
        arrays[name] = bad
    with pytest.raises(DataFileError, match=match):  # the writer refuses the same arrays
        write_motions(tmp_path / "w.h5", arrays, ATTRS)
    assert not (tmp_path / "w.h5").exists()


def test_a_version_1_file_still_loads_without_attribution(motion_arrays, tmp_path):
    arrays = motion_arrays()
    path = write_motions(tmp_path / "m.h5", arrays, ATTRS)
    with h5py.File(path, "r+") as f:  # what a version-1 file looks like
        f.attrs["schema_version"] = 1
        for name in ("hit_kind", "hit_index", "hit_step"):
            del f[name]
    m = read_motions(path)
    assert not m.has_attribution and m.hit_index is None
    np.testing.assert_array_equal(m.collided, arrays["collided"])
    with pytest.raises(DataFileError, match="no crash attribution"):
        m.hit_kind_names()
    with h5py.File(path, "r+") as f:  # a version-2 file must have them
        f.attrs["schema_version"] = 2
    with pytest.raises(DataFileError, match="missing dataset"):
        read_motions(path)
