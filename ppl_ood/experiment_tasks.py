"""The worker tasks of an experiment (:mod:`ppl_ood.experiment`): train, predict, NLL.

Each task is a top-level function of one JSON-able ``spec`` dict, so that it can run in a spawned
worker process (:func:`ppl_ood.parallel.run_tasks`) or in another engine. It writes its own
output atomically and returns a small record; a task whose output already exists for the same
spec returns ``{"skipped": True}`` without doing anything (the resumable stages).

Prediction files (HDF5, never pickle) hold per evaluated motion: ``index`` (N,) into the set's
files, ``ttc_mean``/``ttc_std`` (N,) seconds, ``mean_probs`` (N, 16), ``collided`` (N, 16), and for
the MCMC encoder ``r_hat``/``ess``/``divergences`` (N,); NLL files hold ``index`` and ``nll`` (N,)
nats per image. The spec is stored as the JSON attribute ``request``.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np

#: The keys of a training spec that define the checkpoint (compared before skipping).
_TRAIN_IGNORED = ("progress",)


def _write_h5(path: Path, arrays: dict[str, np.ndarray], request: dict, seconds: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with h5py.File(tmp, "w") as f:
            for k, v in arrays.items():
                f.create_dataset(k, data=v)
            f.attrs["request"] = json.dumps(request, sort_keys=True)
            f.attrs["seconds"] = float(seconds)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def stored_request(path: str | Path) -> dict | None:
    """The ``request`` a result file was made for (None if missing or unreadable)."""
    try:
        with h5py.File(path, "r") as f:
            return json.loads(f.attrs["request"])
    except (OSError, KeyError, ValueError):
        return None


def read_result(path: str | Path) -> dict[str, np.ndarray]:
    """All datasets of a prediction or NLL file, plus ``seconds``."""
    with h5py.File(path, "r") as f:
        out = {k: f[k][()] for k in f.keys()}
        out["seconds"] = float(f.attrs["seconds"])
    return out


#: Spec keys that name files: requests hold their SHA-256 instead, so that a moved run folder
#: is still recognised and a remade checkpoint or data file is not.
_DATA_KEYS = ("files", "train_files")
_CHECKPOINT_KEYS = ("predictor", "vae")


def checkpoint_sha256(path: str | Path) -> str:
    """SHA-256 of a checkpoint folder's weights file (``model.safetensors``)."""
    from ppl_ood.checkpoint import TENSOR_FILE
    from ppl_ood.config import sha256_file

    return sha256_file(Path(path) / TENSOR_FILE)


def _request(spec: dict) -> dict:
    """What a result depends on: the spec without its output and with hashes for paths."""
    from ppl_ood.config import sha256_file

    req = {}
    for k, v in spec.items():
        if k in ("out", "progress"):
            continue
        if k in _DATA_KEYS:
            req[k + "_sha256"] = [sha256_file(f) for f in v]
        elif k in _CHECKPOINT_KEYS:
            req[k + "_sha256"] = None if v is None else checkpoint_sha256(v)
        else:
            req[k] = v
    return json.loads(json.dumps(req, sort_keys=True))


def _done(spec: dict) -> bool:
    return Path(spec["out"]).is_file() and stored_request(spec["out"]) == _request(spec)


def read_rows(files: list[str], indices: list[int]) -> dict[str, np.ndarray]:
    """The stored arrays at ``indices`` of the concatenated ``files`` (only those rows read).

    Returns:
        ``images`` uint8 (N, 36, 64, 3), ``actions`` (N, 16), ``collided`` (N, 16), ``env`` (N,).

    Raises:
        ValueError: If ``indices`` are not strictly increasing or lie outside the files.
    """
    from ppl_ood.data.storage import open_motions, read_motions

    idx = np.asarray(indices, dtype=np.int64)
    if np.any(np.diff(idx) <= 0):
        raise ValueError("indices: must be strictly increasing motion indices")
    parts, start = [], 0
    for f in files:
        with open_motions(f) as h:
            n = int(h["images"].shape[0])
        local = idx[(idx >= start) & (idx < start + n)] - start
        if len(local):
            parts.append(read_motions(f, rows=local))
        start += n
    if len(idx) and (idx[0] < 0 or idx[-1] >= start):
        raise ValueError(f"indices: must lie in [0, {start}) for these files")
    keys = ("images", "actions", "collided", "env")
    return {k: np.concatenate([getattr(p, k) for p in parts]) for k in keys}


def _load(files: list[str], indices: list[int] | None = None):
    """The motions at ``indices`` of the concatenated ``files`` as torch ``Motions``."""
    from ppl_ood.data.loader import Motions, load_motions

    if indices is None:
        return load_motions(files)
    r = read_rows(files, indices)
    return Motions.from_arrays(r["images"], r["actions"], r["collided"], r["env"])


# ----------------------------------------------------------------------------- training
def _expected_checksums(files: list[str]) -> list[str]:
    from ppl_ood.config import sha256_file

    return [sha256_file(f) for f in files]


def checkpoint_matches(spec: dict, model_config: dict, train_config: dict) -> bool:
    """Whether ``spec["out"]`` holds a finished checkpoint of exactly this training request."""
    from ppl_ood.checkpoint import CheckpointError, read_metadata

    try:
        meta = read_metadata(spec["out"])
    except (CheckpointError, OSError, ValueError):
        return False
    got = {k: v for k, v in (meta.get("train_config") or {}).items() if k not in _TRAIN_IGNORED}
    want = {k: v for k, v in train_config.items() if k not in _TRAIN_IGNORED}
    prov = meta.get("provenance") or {}
    sums = [f.get("sha256") for f in prov.get("files") or []]
    vae = spec.get("vae")
    return (
        meta.get("config") == model_config
        and got == want
        and sums == _expected_checksums(spec["train_files"])
        and prov.get("recon_of_sha256") == (None if vae is None else checkpoint_sha256(vae))
    )


def _drop_stale_resume(out: Path, train_config: dict) -> None:
    """Remove a resume state of other training settings (it would be continued otherwise)."""
    import shutil

    from ppl_ood.checkpoint import CheckpointError, read_metadata
    from ppl_ood.inference.fit import RESUME_DIR

    resume = out / RESUME_DIR
    if not resume.is_dir():
        return
    try:
        got = read_metadata(resume).get("train_config") or {}
    except (CheckpointError, OSError, ValueError):
        got = None
    strip = lambda d: {k: v for k, v in d.items() if k not in _TRAIN_IGNORED}  # noqa: E731
    if got is None or strip(got) != strip(train_config) or (out / "meta.json").is_file():
        shutil.rmtree(resume)


def reconstruct(vae, images, seed: int, chunk: int = 1024):
    """One sampled VAE reconstruction x ~ p(x | z), z ~ q(z | x*) of every image (seeded).

    Args:
        vae: The trained VAE.
        images: (N, 3, 36, 64) floats in [0, 1].
        seed: Seed of the draws.
        chunk: Images per pass.

    Returns:
        (N, 3, 36, 64) reconstructions, floats in [0, 1].
    """
    import torch

    gen = torch.Generator().manual_seed(seed)
    out = torch.empty_like(images)
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=gen)))
        for s in range(0, images.shape[0], chunk):
            mu, sd = vae.encode(images[s : s + chunk])
            z = mu + sd * torch.randn_like(mu)
            out[s : s + chunk] = vae.sample_x(z).clamp(0, 1)
    return out


def train_task(spec: dict) -> dict:
    """Train the VAE (``spec["kind"] == "vae"``) or a predictor family; skip if already done.

    Spec keys: ``kind``, ``out``, ``train_files``, ``seed``, ``epochs``, ``batch_size``, ``lr``,
    ``patience``, ``val_fraction``, ``progress``; families also ``family``, ``members`` and
    ``vae`` (a VAE checkpoint folder: train on its reconstructions of the images, else None).
    The split, seeds and settings are those of ``ppl-ood train``, so a checkpoint the CLI made
    with the same settings is accepted as this stage's output.
    """
    import pyro
    import torch

    from ppl_ood.checkpoint import load_vae, provenance
    from ppl_ood.inference.svi import TrainConfig, train_family, train_vae
    from ppl_ood.models.families import get_family
    from ppl_ood.models.vae import VAE

    torch.set_num_threads(1)
    cfg = TrainConfig(
        epochs=spec["epochs"],
        batch_size=spec["batch_size"],
        lr=spec["lr"],
        patience=spec["patience"],
        seed=spec["seed"],
        progress=spec.get("progress", False),
    )
    if spec["kind"] == "vae":
        pyro.set_rng_seed(spec["seed"])  # seeds the initial weights, as ``ppl-ood train vae``
        model = VAE()
    else:
        options = {"seed": spec["seed"]}
        if spec["family"] == "bootstrap":
            options["num_members"] = spec["members"]
        model = get_family(spec["family"], **options)
    if checkpoint_matches(spec, model.config(), cfg.to_dict()):
        return {"out": spec["out"], "skipped": True}
    t0 = time.perf_counter()
    # A finished checkpoint of other settings, or a resume state of other settings: start over.
    # (A resume state of these settings is continued: an interrupted run loses no epoch.)
    _drop_stale_resume(Path(spec["out"]), cfg.to_dict())
    train, val = _load(spec["train_files"]).split(spec["val_fraction"], seed=spec["seed"])
    prov = provenance(spec["train_files"])
    if spec.get("vae"):
        vae = load_vae(spec["vae"])
        train.images = reconstruct(vae, train.images, seed=spec["seed"])
        val.images = reconstruct(vae, val.images, seed=spec["seed"] + 1)
        prov["recon_of_sha256"] = checkpoint_sha256(spec["vae"])
    if spec["kind"] != "vae":  # the VAE's stream was seeded before its weights were drawn
        pyro.set_rng_seed(spec["seed"])
    if spec["kind"] == "vae":
        rec = train_vae(model, train, val, cfg, out_dir=spec["out"], resume=True, provenance=prov)
    else:
        rec = train_family(
            model, train, val, cfg, out_dir=spec["out"], workers=1, resume=True, provenance=prov
        )
    return {
        "out": spec["out"],
        "skipped": False,
        "seconds": time.perf_counter() - t0,
        "best_val_loss": rec.best_val_loss,
    }


# ----------------------------------------------------------------------------- prediction
def predict_task(spec: dict) -> dict:
    """Posterior-predictive time to collision for the motions ``spec["indices"]`` of ``files``.

    Spec keys: ``out``, ``files``, ``indices``, ``predictor``, ``vae`` (or None), ``encoder``
    (``none`` | ``amortized`` | ``mcmc``), ``samples``, ``ttc``, ``seed``, ``batch``; for mcmc
    ``mcmc_chains`` and ``mcmc_warmup``. One set of S weight draws serves all motions (as
    ``ppl-ood predict``).
    """
    if _done(spec):
        return {"out": spec["out"], "skipped": True}
    import torch

    from ppl_ood.checkpoint import load_family, load_vae
    from ppl_ood.inference.predictive import posterior_predictive

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    fam = load_family(spec["predictor"])
    vae = load_vae(spec["vae"]) if spec["encoder"] != "none" else None
    m = _load(spec["files"], spec["indices"])
    torch.manual_seed(spec["seed"])
    with torch.no_grad():
        draws = fam.sample_weight_draws(spec["samples"])  # (S, P)
    cols: dict[str, list] = {k: [] for k in ("ttc_mean", "ttc_std", "mean_probs")}
    diag: dict[str, list] = {"r_hat": [], "ess": [], "divergences": []}
    batch = spec["batch"]
    for k, s in enumerate(range(0, len(m), batch)):
        mcmc_kwargs = None
        if spec["encoder"] == "mcmc":
            mcmc_kwargs = {"warmup_steps": spec["mcmc_warmup"], "num_chains": spec["mcmc_chains"]}
        res = posterior_predictive(
            vae,
            fam,
            m.images[s : s + batch],
            m.actions[s : s + batch],
            encoder=spec["encoder"],
            num_samples=spec["samples"],
            ttc=spec["ttc"],
            seed=spec["seed"] + k,
            weight_draws=draws,
            mcmc_kwargs=mcmc_kwargs,
        )
        cols["ttc_mean"].append(res.ttc_mean.numpy())
        cols["ttc_std"].append(res.ttc_std.numpy())
        cols["mean_probs"].append(res.mean_probs.numpy())
        if res.mcmc is not None:
            diag["r_hat"].append(res.mcmc.r_hat.numpy())
            diag["ess"].append(res.mcmc.ess.numpy())
            diag["divergences"].append(res.mcmc.divergences.numpy())
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    arrays |= {k: np.concatenate(v) for k, v in diag.items() if v}
    arrays["index"] = np.asarray(spec["indices"], dtype=np.int64)
    arrays["collided"] = m.collided.numpy().astype(np.uint8)
    seconds = time.perf_counter() - t0
    _write_h5(Path(spec["out"]), arrays, _request(spec), seconds)
    return {"out": spec["out"], "skipped": False, "seconds": seconds}


def nll_task(spec: dict) -> dict:
    """The VAE's importance-sampled NLL of the motions' images (nats per image).

    Spec keys: ``out``, ``files``, ``indices``, ``vae``, ``nll_samples``, ``seed``.
    """
    if _done(spec):
        return {"out": spec["out"], "skipped": True}
    import torch

    from ppl_ood.checkpoint import load_vae

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    vae = load_vae(spec["vae"])
    m = _load(spec["files"], spec["indices"])
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(spec["seed"])
        nll = vae.nll(m.images, num_samples=spec["nll_samples"]).numpy()  # (N,)
    arrays: dict[str, Any] = {"index": np.asarray(spec["indices"], dtype=np.int64), "nll": nll}
    arrays["collided"] = m.collided.numpy().astype(np.uint8)
    seconds = time.perf_counter() - t0
    _write_h5(Path(spec["out"]), arrays, _request(spec), seconds)
    return {"out": spec["out"], "skipped": False, "seconds": seconds}


def run_task(kind: str, spec: dict) -> dict:
    """Dispatch ``kind`` (``train`` | ``predict`` | ``nll``) to its task (one pool, all kinds)."""
    return {"train": train_task, "predict": predict_task, "nll": nll_task}[kind](spec)
