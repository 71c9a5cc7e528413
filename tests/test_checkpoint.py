"""Checkpoints: round trips give identical predictions; crafted files are refused, never run."""

from __future__ import annotations

import json
import os
import pickle

import pytest
import torch

from ppl_ood.checkpoint import (
    FORMAT_VERSION,
    META_FILE,
    TENSOR_FILE,
    CheckpointError,
    load_checkpoint,
    provenance,
    save_checkpoint,
    write_metadata,
)
from ppl_ood.models.families import FAMILIES, get_family
from ppl_ood.models.io import load_family, load_vae, save_family, save_vae
from ppl_ood.models.vae import VAE, PixelScale
from ppl_ood.registry import LIKELIHOODS


def _batch(b=3):
    return torch.rand(b, 3, 36, 64), torch.rand(b, 16) * 2 - 1


@pytest.mark.parametrize("name", FAMILIES.names())
def test_family_round_trip_identical_predictions(tmp_path, name):
    fam = get_family(name, **({"num_members": 2} if name == "bootstrap" else {}))
    with torch.no_grad():
        for p in fam.parameters():
            p.add_(0.01 * torch.randn_like(p))
    save_family(tmp_path, fam, provenance=provenance([tmp_path / "none.h5"]))
    back = load_family(tmp_path)
    assert type(back) is type(fam) and back.config() == fam.config()
    x, a = _batch()
    torch.manual_seed(7)
    p0 = fam.predict_probs(x, a, num_samples=4)
    torch.manual_seed(7)
    p1 = back.predict_probs(x, a, num_samples=4)
    assert torch.equal(p0, p1)


@pytest.mark.parametrize("pixel_scale", list(PixelScale))
@pytest.mark.parametrize("likelihood", LIKELIHOODS.names())
def test_vae_round_trip(tmp_path, likelihood, pixel_scale):
    vae = VAE(likelihood=likelihood, pixel_scale=pixel_scale, channels=(8, 8, 8))
    save_vae(tmp_path, vae)
    back = load_vae(tmp_path)
    z = torch.randn(2, 32)
    assert torch.equal(vae.decode_mean(z), back.decode_mean(z))
    x, _ = _batch()
    assert torch.equal(vae.encode(x)[0], back.encode(x)[0])
    meta = json.loads((tmp_path / META_FILE).read_text())
    assert meta["kind"] == "vae" and meta["format_version"] == FORMAT_VERSION
    assert {"torch", "pyro-ppl", "safetensors", "numpy", "ppl-ood"} <= set(meta["versions"])


def test_metadata_manifest_and_atomic_files(tmp_path):
    save_checkpoint(
        tmp_path, {"a": torch.zeros(2, 3), "b": torch.ones(4, dtype=torch.int64)}, {"kind": "test"}
    )
    meta = json.loads((tmp_path / META_FILE).read_text())
    assert meta["tensors"] == {
        "a": {"shape": [2, 3], "dtype": "float32"},
        "b": {"shape": [4], "dtype": "int64"},
    }
    assert sorted(os.listdir(tmp_path)) == sorted([TENSOR_FILE, META_FILE])  # no temp files left
    tensors, meta2 = load_checkpoint(tmp_path)
    assert torch.equal(tensors["b"], torch.ones(4, dtype=torch.int64)) and meta2["kind"] == "test"


def test_unknown_format_version_refused(tmp_path):
    save_checkpoint(tmp_path, {"a": torch.zeros(2)}, {"kind": "test"})
    meta = json.loads((tmp_path / META_FILE).read_text())
    meta["format_version"] = 99
    (tmp_path / META_FILE).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="format_version 99"):
        load_checkpoint(tmp_path)


def test_mismatching_tensors_refused(tmp_path):
    save_checkpoint(tmp_path, {"a": torch.zeros(2)}, {"kind": "test"})
    meta = json.loads((tmp_path / META_FILE).read_text())
    meta["tensors"]["a"]["shape"] = [3]
    (tmp_path / META_FILE).write_text(json.dumps(meta))  # edited: no longer matches its seal
    with pytest.raises(CheckpointError, match="does not match its meta_sha256"):
        load_checkpoint(tmp_path)
    write_metadata(tmp_path, meta)  # edited on purpose and sealed again: the manifest check
    with pytest.raises(CheckpointError, match="tensor 'a' is float32\\[2\\]"):
        load_checkpoint(tmp_path)
    # a swapped tensor file (valid safetensors, other content) fails the hash check
    other = tmp_path / "other"
    save_checkpoint(other, {"a": torch.ones(2)}, {"kind": "test"})
    os.replace(other / TENSOR_FILE, tmp_path / TENSOR_FILE)
    with pytest.raises(CheckpointError, match="does not match the SHA-256"):
        load_checkpoint(tmp_path)


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))  # unpickling would create the marker file


@pytest.mark.parametrize("where", ["tensors", "meta", "both_hash_ok"])
def test_pickle_disguised_as_checkpoint_is_never_run(tmp_path, where):
    marker = tmp_path / "PWNED"
    ckpt = tmp_path / "ckpt"
    save_checkpoint(ckpt, {"a": torch.zeros(2)}, {"kind": "family"})
    payload = pickle.dumps(_Evil(marker))
    if where in ("tensors", "both_hash_ok"):
        (ckpt / TENSOR_FILE).write_bytes(payload)
    if where == "meta":
        (ckpt / META_FILE).write_bytes(payload)
    if where == "both_hash_ok":  # the attacker also fixes the hash in meta.json
        import hashlib

        meta = json.loads((ckpt / META_FILE).read_text())
        meta["tensor_sha256"] = hashlib.sha256(payload).hexdigest()
        write_metadata(ckpt, meta)  # and seals meta.json again: the tensor file is parsed
    with pytest.raises(CheckpointError):
        load_family(ckpt)
    assert not marker.exists()


def test_wrong_kind_and_missing(tmp_path):
    save_vae(tmp_path / "vae", VAE())
    with pytest.raises(CheckpointError, match="not a predictor family"):
        load_family(tmp_path / "vae")
    with pytest.raises(FileNotFoundError, match="no meta.json"):
        load_vae(tmp_path / "nothing")


def test_tensors_that_do_not_fit_the_config_are_refused(tmp_path):
    save_vae(tmp_path / "vae", VAE(channels=(8, 8, 8)))
    tensors, meta = load_checkpoint(tmp_path / "vae")
    meta["config"]["channels"] = [4, 4, 4]  # consistent manifest, but another architecture
    save_checkpoint(tmp_path / "vae2", tensors, {k: meta[k] for k in ("kind", "config")})
    with pytest.raises(CheckpointError, match="does not hold a VAE this ppl-ood can build"):
        load_vae(tmp_path / "vae2")
    meta["config"] = {**meta["config"], "channels": [8, 8, 8], "wings": 2}
    save_checkpoint(tmp_path / "vae3", tensors, {k: meta[k] for k in ("kind", "config")})
    with pytest.raises(CheckpointError, match=r"unknown VAE option\(s\) \['wings'\]"):
        load_vae(tmp_path / "vae3")
    fam = get_family("deterministic", net_config={"channels": [4, 4, 4, 4], "feature_dim": 8})
    save_family(tmp_path / "fam", fam)
    t, m = load_checkpoint(tmp_path / "fam")
    m["family_meta"]["config"]["net"]["feature_dim"] = 16
    save_checkpoint(tmp_path / "fam2", t, {k: m[k] for k in ("kind", "family", "family_meta")})
    with pytest.raises(CheckpointError, match="does not hold a 'deterministic' family"):
        load_family(tmp_path / "fam2")


def test_vae_config_without_pixel_scale_means_per_channel():
    cfg = VAE(channels=(4, 4, 4), pixel_scale="channel").config()
    del cfg["pixel_scale"]  # a config written before the option existed
    assert VAE.from_config(cfg).pixel_scale is PixelScale.CHANNEL


def test_unknown_family_name_in_checkpoint_lists_valid_names(tmp_path):
    save_checkpoint(tmp_path, {"a": torch.zeros(2)}, {"kind": "family", "family": "gp"})
    with pytest.raises(CheckpointError, match=r"'gp'.*not registered.*bbb, bootstrap.*--plugin"):
        load_family(tmp_path)
