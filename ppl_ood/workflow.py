"""The jobs that ``ppl-ood train`` / ``ppl-ood predict`` and the experiments share.

- :func:`build_model`: a seeded, untrained VAE or family by registered name and options;
- :func:`train_from_files`: split motions files into training and validation motions (seeded),
  optionally replace the images by VAE reconstructions, and train with SVI into a checkpoint;
- :func:`load_rows`: the motions at given indices of concatenated files, as torch ``Motions``.

The prediction loop itself is :func:`ppl_ood.inference.batched.predict_motions`. The CLI and the
experiment call these same functions, so the same settings give the same checkpoint whichever
made it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

#: The name :func:`build_model` takes for the VAE (every other name is a registered family).
VAE_NAME = "vae"


def build_model(name: str, seed: int, options: dict | None = None) -> Any:
    """An untrained model whose initial weights follow from ``seed``.

    Args:
        name: ``"vae"`` or a registered family name.
        seed: Seed of the initial weights (for the VAE, Pyro's global seed is set first, as
            ``ppl-ood train vae`` always did; a family seeds its own weights).
        options: Constructor options (``VAE(...)`` or the family's).

    Raises:
        UnknownNameError: For an unregistered family (the message lists the registered ones).
        ValueError: For options the model does not take.
    """
    import pyro

    opts = dict(options or {})
    if name == VAE_NAME:
        from ppl_ood.models.vae import VAE

        pyro.set_rng_seed(seed)
        return VAE(**opts)
    from ppl_ood.models.families import get_family

    return get_family(name, seed=seed, **opts)


def load_rows(files: list[str], indices: list[int] | None = None):
    """The motions at ``indices`` of the concatenated ``files`` (all if None) as ``Motions``."""
    from ppl_ood.data.loader import Motions, load_motions

    if indices is None:
        return load_motions(files)
    r = read_rows(files, indices)
    return Motions.from_arrays(r["images"], r["actions"], r["collided"], r["env"])


def read_rows(files: list[str], indices: list[int]) -> dict[str, np.ndarray]:
    """The stored arrays at ``indices`` of the concatenated ``files`` (only those rows read).

    Returns:
        ``images`` uint8 (N, 36, 64, 3), ``actions`` (N, 16), ``collided`` (N, 16), ``env`` (N,),
        and ``hit_kind``, ``hit_index``, ``hit_step`` (N,) when every file has crash
        attribution (``schema_version`` 2).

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
    keys = ["images", "actions", "collided", "env"]
    if all(p.has_attribution for p in parts):
        keys += ["hit_kind", "hit_index", "hit_step"]
    return {k: np.concatenate([getattr(p, k) for p in parts]) for k in keys}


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
            mu, sd = vae.encode(images[s : s + chunk])  # (b, D) each
            z = mu + sd * torch.randn_like(mu)
            out[s : s + chunk] = vae.sample_x(z).clamp(0, 1)  # (b, 3, 36, 64)
    return out


def train_from_files(
    model: Any,
    files: list[str],
    out: str | Path,
    cfg: Any,
    val_fraction: float = 0.1,
    recon_vae: str | Path | None = None,
    resume: bool = False,
    workers: int = 1,
    force_resume: bool = False,
    restart_on_mismatch: bool = False,
) -> Any:
    """Train ``model`` (the VAE or a family) on the motions of ``files`` into checkpoint ``out``.

    The motions are split with ``cfg.seed`` (:meth:`Motions.split`); with ``recon_vae`` the
    predictor is trained on that VAE's sampled reconstructions of the images (seeds ``cfg.seed``
    and ``cfg.seed + 1``) and the checkpoint's provenance records the VAE's SHA-256. Families
    reseed Pyro with ``cfg.seed`` before training (the VAE's stream was seeded before its
    weights were drawn, by :func:`build_model`).

    Args:
        model: From :func:`build_model`.
        files: Motions ``.h5`` files.
        out: Checkpoint folder.
        cfg: A :class:`~ppl_ood.inference.records.TrainConfig`.
        val_fraction: Held-out share for early stopping.
        recon_vae: A VAE checkpoint folder, or ``None``.
        resume: Continue an interrupted run in ``out`` (refused when it was started with other
            settings or data, see :func:`check_resume`).
        workers: Processes for ensemble members.
        force_resume: Continue even so (the checkpoint then mixes two runs' epochs).
        restart_on_mismatch: Instead of refusing, drop the other run's resume state and start
            over (what an experiment stage wants).

    Returns:
        The :class:`~ppl_ood.inference.records.TrainRecord`.

    Raises:
        ValueError: If a file is given twice (by path or by content), or ``resume`` would
            continue a run of other settings.
        OutputLocked: If another live process is training into ``out``.
    """
    import pyro

    from ppl_ood.checkpoint import checkpoint_sha256, provenance
    from ppl_ood.inference.svi import train_family, train_vae
    from ppl_ood.lock import output_lock
    from ppl_ood.models.vae import VAE

    with output_lock(out, "--out", "ppl-ood train"):  # one writer per checkpoint
        files = [str(f) for f in files]
        prov = provenance(files)
        refuse_duplicates(prov["files"])
        check_resume(out, resume, _resume_request(model, cfg, prov, val_fraction, recon_vae),
                     force=force_resume, restart=restart_on_mismatch)  # fmt: skip
        train, val = load_rows(files).split(val_fraction, seed=cfg.seed)
        if recon_vae:
            from ppl_ood.models.io import load_vae

            vae = load_vae(recon_vae)
            train.images = reconstruct(vae, train.images, seed=cfg.seed)
            val.images = reconstruct(vae, val.images, seed=cfg.seed + 1)
            prov["recon_of_sha256"] = checkpoint_sha256(recon_vae)
        if isinstance(model, VAE):
            return train_vae(model, train, val, cfg, out_dir=out, resume=resume, provenance=prov)
        pyro.set_rng_seed(cfg.seed)
        return train_family(
            model, train, val, cfg, out_dir=out, workers=workers, resume=resume, provenance=prov
        )


def train_job(
    name: str,
    seed: int,
    options: dict,
    files: list[str],
    out: str,
    train_config: dict,
    val_fraction: float = 0.1,
    resume: bool = False,
    workers: int = 1,
    force_resume: bool = False,
    plugins: list[str] | None = None,
) -> dict:
    """``ppl-ood train`` as one task of plain arguments (for any engine): build, then train.

    Args:
        name: ``vae`` or a family name.
        seed: As :func:`build_model`.
        options: Constructor options, as :func:`build_model`.
        files: Motions ``.h5`` files.
        out: Checkpoint folder.
        train_config: A :class:`~ppl_ood.inference.records.TrainConfig` as a dict.
        val_fraction: As :func:`train_from_files`.
        resume: As :func:`train_from_files`.
        workers: As :func:`train_from_files`.
        force_resume: As :func:`train_from_files`.
        plugins: Modules to import first (a worker process has not imported them).

    Returns:
        The :class:`~ppl_ood.inference.records.TrainRecord` as a dict.
    """
    import torch

    from ppl_ood.inference.svi import TrainConfig
    from ppl_ood.registry import load_plugins

    load_plugins(plugins or [], "--plugin")
    torch.set_num_threads(1)
    model = build_model(name, seed, options)
    rec = train_from_files(model, files, out, TrainConfig.from_dict(train_config),
                           val_fraction=val_fraction, resume=resume, workers=workers,
                           force_resume=force_resume)  # fmt: skip
    return rec.to_dict()


def predict_job(job: dict) -> dict:
    """``ppl-ood predict`` as one task of plain arguments (for any engine): the output document.

    Args:
        job: ``predictor``, ``vae`` (checkpoint folders; ``vae`` may be None), ``data`` (a
            motions file), ``limit`` (the first motions, or None), ``encoder`` and ``options``,
            ``samples``, ``ttc``, ``decode``, ``seed``, ``batch``, ``progress``, ``precision``,
            ``device``, ``record_dir`` (where an encoder that keeps a record writes it, one per
            batch) and ``plugins``.

    Returns:
        ``{"config": ..., "motions": [per-motion rows], <encoder>: summary}``, what
        ``ppl-ood predict`` writes (see docs/cli.md).
    """
    import time

    import torch

    from ppl_ood.data.loader import load_motions
    from ppl_ood.inference.batched import predict_motions
    from ppl_ood.inference.encoders import get_encoder
    from ppl_ood.models.io import load_family, load_vae
    from ppl_ood.registry import load_plugins

    load_plugins(job.get("plugins") or [], "--plugin")
    torch.set_num_threads(1)
    encoder = get_encoder(job["encoder"], "--encoder", **job["options"])
    fam = load_family(job["predictor"])
    vae = load_vae(job["vae"]) if encoder.needs_vae else None
    motions = load_motions([job["data"]])
    if job["limit"] is not None:
        motions = motions.subset(list(range(min(job["limit"], len(motions)))))
    n = len(motions)
    t0 = time.perf_counter()
    record_dir = Path(job["record_dir"])
    # An encoder that writes a record (mcmc: arviz InferenceData) writes one per batch.
    per_batch, key = None, encoder.record_option
    if key is not None:
        per_batch = lambda k: {key: record_dir / f"chunk_{k:03d}"}  # noqa: E731
    pred = predict_motions(
        vae, fam, motions.images, motions.actions, encoder=encoder.name,
        num_samples=job["samples"], ttc=job["ttc"], seed=job["seed"], batch=job["batch"],
        decode=job["decode"], encoder_options=job["options"], batch_options=per_batch,
        progress=job["progress"], precision=job["precision"], device=job.get("device", "cpu"),
    )  # fmt: skip
    rows = []
    for i in range(n):
        row = {
            "index": i,
            "ttc_mean": float(pred.ttc_mean[i]),
            "ttc_std": float(pred.ttc_std[i]),
            "mean_probs": pred.mean_probs[i].tolist(),
            "collided": motions.collided[i].tolist(),
        }
        if pred.diagnostics:
            row[encoder.name] = {k: float(v[i]) for k, v in pred.diagnostics.items()}
        rows.append(row)
    out = {
        "config": {
            "vae": None if vae is None else str(job["vae"]),
            "predictor": str(job["predictor"]),
            "family": fam.family_name,
            "encoder": encoder.name,
            "encoder_options": encoder.options(),
            "samples": job["samples"],
            "ttc": job["ttc"],
            "decode": job["decode"],
            "seed": job["seed"],
            "data": str(job["data"]),
            "limit": job["limit"],
            "motions": n,
            "seconds": time.perf_counter() - t0,
        },
        "motions": rows,
    }
    records = [r.to_dict() for r in pred.records if hasattr(r, "to_dict")]
    if records and all("r_hat_max" in r for r in records):
        out[encoder.name] = {
            "r_hat_max": max(r["r_hat_max"] for r in records),
            "ess_min": min(r["ess_min"] for r in records),
            "divergences_total": sum(r["divergences_total"] for r in records),
            "seconds_per_image": sum(r["seconds"] for r in records) / max(1, n),
            "config": records[0]["config"],
            "inference_data": str(record_dir),
        }
    elif records and all("evaluations_per_particle" in r for r in records):  # smc
        out[encoder.name] = {
            "seconds_per_image": sum(r["seconds"] for r in records) / max(1, n),
            "evaluations_per_particle": max(r["evaluations_per_particle"] for r in records),
            "config": records[0]["config"],
            "records": str(record_dir),
        }
    return out


#: Training settings that do not change what a run computes.
TRAIN_IGNORED = ("progress", "device")


def train_key(train_config: dict) -> dict:
    """The training settings that make a checkpoint what it is.

    ``progress`` and ``device`` are left out; a record written before the ``precision`` option
    existed was trained in fp32.
    """
    key = {k: v for k, v in train_config.items() if k not in TRAIN_IGNORED}
    key.setdefault("precision", "fp32")
    return key


#: The file in a checkpoint folder that says what its (possibly unfinished) training run was.
REQUEST_FILE = "train_request.json"


def _resume_request(model: Any, cfg: Any, prov: dict, val_fraction: float, recon_vae) -> dict:
    from ppl_ood.checkpoint import checkpoint_sha256

    return {
        "model": model.config() if hasattr(model, "config") else type(model).__name__,
        "train_config": train_key(cfg.to_dict()),
        "data_sha256": [f["sha256"] for f in prov["files"]],
        "val_fraction": val_fraction,
        "recon_of_sha256": checkpoint_sha256(recon_vae) if recon_vae else None,
    }


def refuse_duplicates(files: list[dict]) -> None:
    """Refuse a motions file given twice, by real path or by content (SHA-256).

    Args:
        files: ``[{"path": ..., "sha256": ...}, ...]`` (:func:`~ppl_ood.checkpoint.provenance`).

    Raises:
        ValueError: Naming both paths: the same motions would be in training and validation.
    """
    seen: dict[str, str] = {}
    for f in files:
        for key in (str(Path(f["path"]).resolve()), f["sha256"]):
            if key is None:
                continue
            if key in seen:
                raise ValueError(
                    f"--data: {f['path']} and {seen[key]} are the same file (by path or by "
                    "content); give each motions file once, or validation motions would also "
                    "train"
                )
            seen[key] = f["path"]


def check_resume(
    out: str | Path, resume: bool, request: dict, force: bool = False, restart: bool = False
) -> None:
    """Refuse to resume a run of other settings; record this run's request in ``out``.

    The request (model options, training settings, data checksums, validation share, the VAE
    of a recon-trained predictor) is written to ``out/train_request.json`` before training. A
    resumed call compares it with the stored one and names what differs.

    Raises:
        ValueError: On a difference, unless ``force`` (``--force-resume``: continue) or
            ``restart`` (remove the other run's resume state and start over).
    """
    import json
    import shutil

    from ppl_ood.atomic import write_json_atomic
    from ppl_ood.inference.fit import RESUME_DIR

    out = Path(out)
    side = out / REQUEST_FILE
    if resume and (out / RESUME_DIR).is_dir() and side.is_file() and not force:
        try:
            old = json.loads(side.read_text())
        except (OSError, ValueError):
            old = {}
        diff = _differences(old, request)
        if diff and restart:
            shutil.rmtree(out / RESUME_DIR)
        elif diff:
            raise ValueError(
                f"--resume: {out} holds a run started with other settings or data "
                f"({'; '.join(diff)}); train into another --out, drop --resume to start over, "
                "or pass --force-resume to continue anyway"
            )
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(side, request)


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: was {a!r}, now {b!r}")
    return out
