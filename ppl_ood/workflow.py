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


#: How a predictor trained on reconstructions sees them: ``frozen``, one sampled reconstruction
#: of each training image drawn before training (:func:`reconstruct`); ``fresh``, a new one of
#: each minibatch image at every step (:func:`fresh_reconstructions`), so that over the epochs
#: the predictor sees the spread of p(x | z), z ~ q(z | x*) rather than one draw of it.
RECON_MODES = ("frozen", "fresh")


def fresh_reconstructions(vae):
    """A minibatch transform: its images replaced by new draws x ~ p(x | z), z ~ q(z | x*).

    The draws come from the training stream (seeded by the training seed), so a run is
    reproducible; for :func:`~ppl_ood.inference.fit.fit_svi`'s ``transform``.
    """
    import torch

    def transform(batch):
        images, *rest = batch
        if next(vae.parameters()).device != images.device:  # the data's device (cfg.device)
            vae.to(images.device)
        with torch.no_grad():
            mu, sd = vae.encode(images)  # (b, D) each
            x = vae.sample_x(mu + sd * torch.randn_like(mu)).clamp(0, 1)  # (b, 3, 36, 64)
        return [x, *rest]

    return transform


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
    recon_mode: str = "frozen",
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
        recon_mode: With ``recon_vae``, one of :data:`RECON_MODES`: ``frozen`` (one sampled
            reconstruction per image, drawn before training) or ``fresh`` (a new one per
            minibatch image at every step; validation keeps one frozen draw, so that early
            stopping compares epochs on the same images). The checkpoint's provenance records
            ``fresh``.

    Returns:
        The :class:`~ppl_ood.inference.records.TrainRecord`.

    Raises:
        ValueError: If a file is given twice (by path or by content), or ``resume`` would
            continue a run of other settings.
        OutputLocked: If another live process is training into ``out``.
    """
    import pyro

    from ppl_ood.checkpoint import checkpoint_sha256, provenance
    from ppl_ood.config import unknown_name
    from ppl_ood.inference.svi import train_family, train_vae
    from ppl_ood.lock import output_lock
    from ppl_ood.models.vae import VAE

    if recon_mode not in RECON_MODES:
        raise unknown_name("recon_mode", recon_mode, RECON_MODES)
    fresh = bool(recon_vae) and recon_mode == "fresh"
    with output_lock(out, "--out", "ppl-ood train"):  # one writer per checkpoint
        files = [str(f) for f in files]
        prov = provenance(files)
        refuse_duplicates(prov["files"])
        kind = "vae" if isinstance(model, VAE) else f"family:{model.family_name}"
        request = _resume_request(model, cfg, prov, val_fraction, recon_vae)
        if fresh:
            request["recon_mode"] = "fresh"
        check_resume(out, resume, request, force=force_resume, restart=restart_on_mismatch,
                     kind=kind)  # fmt: skip
        train, val = load_rows(files).split(val_fraction, seed=cfg.seed)
        transform = None
        if recon_vae:
            from ppl_ood.models.io import load_vae

            vae = load_vae(recon_vae)
            if fresh:
                transform = fresh_reconstructions(vae)
                prov["recon_mode"] = "fresh"
            else:
                train.images = reconstruct(vae, train.images, seed=cfg.seed)
            val.images = reconstruct(vae, val.images, seed=cfg.seed + 1)
            prov["recon_of_sha256"] = checkpoint_sha256(recon_vae)
        if isinstance(model, VAE):
            return train_vae(model, train, val, cfg, out_dir=out, resume=resume, provenance=prov)
        pyro.set_rng_seed(cfg.seed)
        return train_family(
            model, train, val, cfg, out_dir=out, workers=workers, resume=resume, provenance=prov,
            transform=transform,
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
    """Refuse a motions file given twice, by real path or by content, or two that share motions.

    Two files share motions when they hold draws of one scenario, environment and seed (and
    the same spawn key, :func:`ppl_ood.data.identity.shares_motions`): a 120- and a 240-motion
    file of ``textures/train_a`` with seed 0 start with the same 120 motions.

    Args:
        files: ``[{"path": ..., "sha256": ...}, ...]`` (:func:`~ppl_ood.checkpoint.provenance`).

    Raises:
        ValueError: Naming both paths: the same motions would be in training and validation.
    """
    from ppl_ood.data.identity import shares_motions
    from ppl_ood.data.storage import read_attrs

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
    attrs = [(f["path"], read_attrs(f["path"])) for f in files if Path(f["path"]).is_file()]
    for i, (path, a) in enumerate(attrs):
        for other, b in attrs[:i]:
            if shares_motions(a, b):
                raise ValueError(
                    f"--data: {path} and {other} hold motions of one environment "
                    f"({a['scenario']}/{a['env_name']}) drawn with one seed ({a['seed']}) and "
                    "spawn key, so they share motions (the start of the same random stream), "
                    "which would be in training and in validation; give only the larger file, "
                    "or generate the other with another --seed"
                )


def refuse_resume_out(out: str | Path, arg: str = "--out") -> None:
    """Refuse a training output that is a run's resume state or lies inside a checkpoint.

    A resume state (``DIR/resume``, its ``meta.json`` of kind ``resume``) belongs to the run in
    ``DIR``: training into it would turn that run's state into another model. So is refused any
    ``out`` whose ``meta.json`` says ``resume``, any ``out`` named ``resume`` beside a training
    run (its parent holds ``meta.json`` or ``train_request.json``), and any ``out`` inside a
    checkpoint folder (an ensemble's ``members/member_KKK`` included).

    Raises:
        ValueError: Naming ``arg``, the folder and what to do instead.
    """
    import json

    from ppl_ood.checkpoint import META_FILE
    from ppl_ood.inference.fit import RESUME_DIR

    out = Path(out)
    real = out.expanduser().resolve()
    kind = None
    if (out / META_FILE).is_file():
        try:
            kind = json.loads((out / META_FILE).read_text(encoding="utf-8")).get("kind")
        except (OSError, UnicodeDecodeError, RecursionError, ValueError, AttributeError):
            kind = None
    parent = real.parent
    beside_run = (parent / META_FILE).is_file() or (parent / REQUEST_FILE).is_file()
    if kind == "resume" or (real.name == RESUME_DIR and beside_run):
        raise ValueError(
            f"{arg}: {out} is the resume state of the training run in {parent}, not a "
            f"checkpoint folder; continue that run with `{arg} {parent} --resume`, or choose "
            f"another {arg} (nothing was written)"
        )
    for folder in real.parents:
        if (folder / META_FILE).is_file():
            raise ValueError(
                f"{arg}: {out} lies inside the checkpoint {folder}; training there would mix "
                f"two models: choose another {arg} (nothing was written)"
            )


def resume_states(out: str | Path) -> list[Path]:
    """The resume states in a checkpoint folder: ``out/resume``, or each ensemble member's."""
    from ppl_ood.checkpoint import META_FILE
    from ppl_ood.inference.ensemble import MEMBERS_DIR
    from ppl_ood.inference.fit import RESUME_DIR

    out = Path(out)
    found = [out / RESUME_DIR] if (out / RESUME_DIR / META_FILE).is_file() else []
    if (out / MEMBERS_DIR).is_dir():
        found += sorted(p.parent for p in (out / MEMBERS_DIR).glob(f"*/{RESUME_DIR}/{META_FILE}"))
    return found


def drop_resume_states(out: Path) -> None:
    """Remove every resume state of ``out`` (the top one and the ensemble members' folders)."""
    import shutil

    from ppl_ood.inference.ensemble import MEMBERS_DIR
    from ppl_ood.inference.fit import RESUME_DIR

    for folder in (out / RESUME_DIR, out / MEMBERS_DIR):
        if folder.is_dir() and not folder.is_symlink():
            shutil.rmtree(folder)


def _resume_problem(out: Path, request: dict, kind: str | None, force: bool) -> str | None:
    """Why ``--resume`` must not continue in ``out`` (None: it may, or there is nothing to resume).

    A resume needs the run's request (``train_request.json``) and, where there is a resume
    state, a state of this kind; a finished checkpoint of other settings is never continued
    (``--overwrite`` replaces it). ``force`` lets a resume state of other settings (or without
    a request) be continued, never one of another kind, and never a finished checkpoint
    without a resume state. The request file is sealed (``content_sha256``): one edited by
    hand, damaged or written before the seal existed refuses the resume like a missing one.
    """
    from ppl_ood.atomic import read_sealed_json
    from ppl_ood.checkpoint import META_FILE, CheckpointError, read_metadata

    states = resume_states(out)
    finished = (out / META_FILE).is_file()
    if not states and not finished:
        return None  # a new folder, or a run killed before its first epoch: nothing to mix
    what = "a finished checkpoint" if finished else "an interrupted training run"
    again = "pass --overwrite (instead of --resume) to train it again from the start"
    for state in states[:1] if kind is not None else []:
        try:
            got = read_metadata(state).get("target_kind")
        except (CheckpointError, OSError) as err:
            return f"--resume: the resume state {state} is damaged ({err}); {again}"
        if state.parent == out and got != kind:
            return (
                f"--resume: {out} holds the resume state of a {got!r} run, not of a {kind!r} "
                f"run; {again}, or choose another --out"
            )
    side = out / REQUEST_FILE
    can_force = "" if not states else ", or --force-resume to continue anyway"
    if not side.is_file():
        if force and states:
            return None
        return (
            f"--resume: {out} holds {what} but no {REQUEST_FILE}, so whether it was started "
            f"with these settings and data cannot be checked; {again}{can_force}"
        )
    old, damage = read_sealed_json(side)
    if old is None:
        if force and states:
            return None
        return f"--resume: {side} {damage}; {again}{can_force}"
    try:
        diff = _differences(old, request)
    except RecursionError:  # nested deeper than any request: a crafted or damaged file
        diff = [f"{REQUEST_FILE}: nested too deeply to be a request"]
    if not diff or (force and states):
        return None
    if finished and not states:
        return (
            f"--resume: {out} holds {what} of other settings or data ({'; '.join(diff)}) and "
            "no resume state to continue; pass --overwrite (instead of --resume) to replace "
            "it, or choose another --out"
        )
    return (
        f"--resume: {out} holds {what} started with other settings or data "
        f"({'; '.join(diff)}); train into another --out, {again}{can_force}"
    )


def check_resume(
    out: str | Path,
    resume: bool,
    request: dict,
    force: bool = False,
    restart: bool = False,
    kind: str | None = None,
) -> None:
    """Refuse to resume a run of other settings; record this run's request in ``out``.

    The request (model options, training settings, data checksums, validation share, the VAE
    of a recon-trained predictor) is written to ``out/train_request.json`` before training. A
    resumed call compares it with the stored one and names what differs; it refuses a folder
    with a resume state or a finished checkpoint but no request file (what the run was cannot
    be checked), a resume state of another ``kind``, and a finished checkpoint of other
    settings (only a fresh start, ``--overwrite``, replaces it). A call that does not resume
    removes the resume states left in ``out``, so that they are never continued under this
    run's request.

    Args:
        out: The checkpoint folder.
        resume: Continue the run in ``out``.
        request: This run's request (:func:`_resume_request`).
        force: ``--force-resume``: continue a resume state even of other settings.
        restart: Instead of refusing, drop the other run's resume states and start over.
        kind: The record kind of this run (``vae``, ``family:<name>``), checked against a
            resume state's ``target_kind``.

    Raises:
        ValueError: On an ``out`` that is a resume state (:func:`refuse_resume_out`), or a
            resume that would mix runs (unless ``restart``).
    """
    from ppl_ood.atomic import write_json_atomic

    out = Path(out)
    refuse_resume_out(out)
    if resume:
        problem = _resume_problem(out, request, kind, force)
        if problem and restart:
            drop_resume_states(out)
        elif problem:
            raise ValueError(problem)
    else:
        drop_resume_states(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / REQUEST_FILE, request, seal=True)


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: was {a!r}, now {b!r}")
    return out
