"""The worker tasks of an experiment (:mod:`ppl_ood.experiment.config`): train, predict, NLL.

Each task is a top-level function of one JSON-able ``spec`` dict, so that it can run in a spawned
worker process (:func:`ppl_ood.parallel.run_tasks`) or in another engine. It writes its own
output atomically and returns a small record; a task whose output already exists for the same
spec returns ``{"skipped": True}`` without doing anything (the resumable stages).

Prediction files (HDF5, never pickle) hold per evaluated motion: ``index`` (N,) into the set's
files, ``ttc_mean``/``ttc_std`` (N,) seconds, ``mean_probs`` (N, 16), ``collided`` (N, 16), and for
the MCMC encoder ``r_hat``/``ess``/``divergences`` (N,); NLL files hold ``index`` and ``nll`` (N,)
nats per image. The spec is stored as the JSON attribute ``request``.

Every result file is sealed: the root attribute ``content_sha256`` is
:func:`ppl_ood.config.arrays_sha256` of the ``request`` and ``seconds`` attributes and of every
dataset (name, dtype, shape and bytes), computed from what the file holds once written. A file
is *sound* (:func:`result_problem` says None) when its seal matches, every member is a plain
dataset stored in the file (no links, no external storage) and, where it has ``index``, every
dataset has one row per motion of ``index``. The resumable stages treat a file that is not sound
as not done: they say so (a :class:`StaleResultWarning` naming the file) and recompute it;
:func:`read_result`, which the report reads through, refuses it (:class:`ResultFileError`).
Files written before the seal existed have none, so they count as not sound: a rerun recomputes
them (the honest choice: nothing tells an old file from one edited by hand) and a
``--report-only`` on such a run folder refuses until a plain rerun has redone them.
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import h5py
import numpy as np

from ppl_ood.atomic import atomic_path
from ppl_ood.checkpoint import checkpoint_sha256
from ppl_ood.config import SEAL, arrays_sha256
from ppl_ood.data.storage import link_kind, storage_kind
from ppl_ood.workflow import train_key


class ResultFileError(ValueError):
    """A result file that is not sound (:func:`result_problem`): edited, truncated, unsealed."""


class StaleResultWarning(UserWarning):
    """A result file that was not sound and is being recomputed (the message names it)."""


def _seal_of(f: h5py.File) -> tuple[dict, dict[str, np.ndarray]]:
    """The attributes and arrays a result file's seal covers (read from the open file)."""
    request = f.attrs["request"]
    meta = {
        "request": request.decode() if isinstance(request, bytes) else str(request),
        "seconds": float(f.attrs["seconds"]),
    }
    return meta, {k: np.asarray(f[k][()]) for k in f.keys()}


def write_result(
    path: Path, arrays: dict[str, np.ndarray], request: dict, seconds: float
) -> None:
    """Write a result file atomically: ``arrays``, the ``request``/``seconds`` attributes, sealed.

    The seal (module docstring) is computed from the datasets as the file stores them.
    """
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
        f.attrs["request"] = json.dumps(request, sort_keys=True)
        f.attrs["seconds"] = float(seconds)
        f.attrs[SEAL] = arrays_sha256(*_seal_of(f))


def _load(path: str | Path) -> tuple[dict[str, np.ndarray] | None, float, str | None]:
    """``(arrays, seconds, problem)`` of a result file; ``problem`` None when it is sound."""
    try:
        with h5py.File(path, "r") as f:
            for k in f.keys():
                kind = link_kind(f, k)
                if kind is not None:
                    return None, 0.0, f"member {k!r} is {kind}"
                obj = f[k]
                if not isinstance(obj, h5py.Dataset) or storage_kind(obj) is not None:
                    return None, 0.0, f"member {k!r} is not a dataset stored in the file"
            seal = f.attrs.get(SEAL)
            if seal is None:
                return None, 0.0, f"has no {SEAL} (written before results were sealed)"
            meta, arrays = _seal_of(f)
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as err:
        return None, 0.0, f"not a readable result file ({type(err).__name__}: {err})"
    seal = seal.decode() if isinstance(seal, bytes) else str(seal)
    if arrays_sha256(meta, arrays) != seal:
        return None, 0.0, f"does not match its {SEAL} (edited by hand or corrupted)"
    if "index" in arrays:
        n = len(arrays["index"])
        short = sorted(k for k, v in arrays.items() if v.ndim == 0 or v.shape[0] != n)
        if short:
            return None, 0.0, f"datasets {short} do not hold one row per motion of index ({n})"
    return arrays, meta["seconds"], None


def result_problem(path: str | Path) -> str | None:
    """What is wrong with a result file (a phrase), or None when it is sound."""
    return _load(path)[2]


def result_done(path: str | Path, request: dict) -> bool:
    """Whether ``path`` holds a sound result of ``request`` (a resumable stage skips it).

    A file that is there but not sound is not done: a :class:`StaleResultWarning` names it and
    says it is recomputed.
    """
    if not Path(path).is_file():
        return False
    problem = result_problem(path)
    if problem is not None:
        warnings.warn(f"{path}: {problem}; recomputing it", StaleResultWarning, stacklevel=2)
        return False
    stored = stored_request(path)
    return stored is not None and _comparable(stored) == _comparable(
        json.loads(json.dumps(request, sort_keys=True))
    )


def _comparable(request: dict) -> dict:
    """A request less what its result cannot depend on: ``decode`` of a row without a VAE.

    Requests written before rows without a VAE dropped ``decode`` still hold it; compared
    without it, their files stay the run's own.
    """
    if request.get("vae_sha256", "") is None:
        return {k: v for k, v in request.items() if k != "decode"}
    return request


def stored_request(path: str | Path) -> dict | None:
    """The ``request`` a result file was made for (None if missing or unreadable; not checked)."""
    try:
        with h5py.File(path, "r") as f:
            return json.loads(f.attrs["request"])
    except (OSError, KeyError, ValueError):
        return None


def read_result(path: str | Path) -> dict[str, np.ndarray]:
    """All datasets of a sound prediction, NLL or drive file, plus ``seconds``.

    Raises:
        ResultFileError: For a file that is not sound (:func:`result_problem`), naming it.
    """
    arrays, seconds, problem = _load(path)
    if problem is not None:
        raise ResultFileError(
            f"{path}: {problem}; the report reads only sound results: rerun `ppl-ood "
            "reproduce` with the same settings (without --report-only) and it recomputes it"
        )
    return arrays | {"seconds": seconds}


#: Spec keys that name files: requests hold their SHA-256 instead, so that a moved run folder
#: is still recognised and a remade checkpoint or data file is not.
_DATA_KEYS = ("files", "train_files")
_CHECKPOINT_KEYS = ("predictor", "vae")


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
        elif k == "encoder_options" and v:
            req[k] = _members_hashed(spec, v)
        else:
            req[k] = v
    return json.loads(json.dumps(req, sort_keys=True))


def _members_hashed(spec: dict, options: dict) -> dict:
    """``options`` with the encoder's member checkpoints (``members_option``) as SHA-256s."""
    from ppl_ood.registry import ENCODERS, load_plugins

    encoder = spec.get("encoder")
    if encoder is None:
        return options
    load_plugins(spec.get("plugins", []), "plugins")  # a plugin's encoder may be asked first
    key = ENCODERS.get(encoder, "encoder").members_option
    if key is None or key not in options:
        return options
    return {**options, key: [checkpoint_sha256(p) for p in options[key]]}


def _done(spec: dict) -> bool:
    return result_done(spec["out"], _request(spec))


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
    got, want = train_key(meta.get("train_config") or {}), train_key(train_config)
    prov = meta.get("provenance") or {}
    sums = [f.get("sha256") for f in prov.get("files") or []]
    vae = spec.get("vae")
    return (
        meta.get("config") == model_config
        and got == want
        and sums == _expected_checksums(spec["train_files"])
        and prov.get("recon_of_sha256") == (None if vae is None else checkpoint_sha256(vae))
        and prov.get("recon_mode", "frozen") == spec.get("recon_mode", "frozen")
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
    if got is None or train_key(got) != train_key(train_config) or (out / "meta.json").is_file():
        shutil.rmtree(resume)


def train_task(spec: dict) -> dict:
    """Train the VAE (``spec["kind"] == "vae"``) or a predictor family; skip if already done.

    Spec keys: ``kind``, ``out``, ``train_files``, ``seed``, ``epochs``, ``batch_size``, ``lr``,
    ``patience``, ``val_fraction``, ``plugins``, ``progress`` (and ``precision`` for bf16,
    ``device`` off the CPU); the
    VAE also ``vae_config`` (its constructor options); families also ``family``, ``options``
    (constructor options) and ``vae`` (a VAE checkpoint folder: train on its reconstructions
    of the images, else None), with ``recon_mode`` ``fresh`` for new reconstructions at every
    step (absent: ``frozen``).
    The work is :func:`ppl_ood.workflow.train_from_files`, the entry of ``ppl-ood train``, so a
    checkpoint the CLI made with the same settings is accepted as this stage's output.
    """
    import torch

    from ppl_ood.inference.svi import TrainConfig
    from ppl_ood.registry import load_plugins
    from ppl_ood.workflow import build_model, train_from_files

    load_plugins(spec.get("plugins", []), "plugins")
    torch.set_num_threads(1)
    cfg = TrainConfig(
        epochs=spec["epochs"],
        batch_size=spec["batch_size"],
        lr=spec["lr"],
        patience=spec["patience"],
        seed=spec["seed"],
        precision=spec.get("precision", "fp32"),
        device=spec.get("device", "cpu"),
        progress=spec.get("progress", False),
    )
    if spec["kind"] == "vae":
        model = build_model("vae", spec["seed"], spec.get("vae_config") or {})
    else:
        model = build_model(spec["family"], spec["seed"], spec.get("options") or {})
    if checkpoint_matches(spec, model.config(), cfg.to_dict()):
        return {"out": spec["out"], "skipped": True}
    t0 = time.perf_counter()
    # A finished checkpoint of other settings, or a resume state of other settings: start over.
    # (A resume state of these settings is continued: an interrupted run loses no epoch.)
    _drop_stale_resume(Path(spec["out"]), cfg.to_dict())
    rec = train_from_files(
        model,
        spec["train_files"],
        spec["out"],
        cfg,
        val_fraction=spec["val_fraction"],
        recon_vae=spec.get("vae"),
        resume=True,
        restart_on_mismatch=True,
        recon_mode=spec.get("recon_mode", "frozen"),
    )
    return {
        "out": spec["out"],
        "skipped": False,
        "seconds": time.perf_counter() - t0,
        "best_val_loss": rec.best_val_loss,
    }


# ----------------------------------------------------------------------------- prediction
def _start(spec: dict) -> float:
    """What every prediction task does first: import the plugins, one torch thread; t0."""
    import torch

    from ppl_ood.registry import load_plugins

    load_plugins(spec.get("plugins", []), "plugins")
    torch.set_num_threads(1)
    return time.perf_counter()


def _motions(spec: dict):
    """The spec's motions (torch ``Motions``) and the per-motion arrays every result stores.

    The files are read once: the stored ``collided`` labels, the motion ``index`` and, where the
    data has it, the crash attribution (``hit_kind``, ``hit_index``, ``hit_step``).
    """
    from ppl_ood.data.loader import Motions
    from ppl_ood.data.storage import ATTRIBUTION
    from ppl_ood.workflow import read_rows

    r = read_rows(spec["files"], spec["indices"])
    m = Motions.from_arrays(r["images"], r["actions"], r["collided"], r["env"])
    stored = {"index": np.asarray(spec["indices"], dtype=np.int64)}
    stored["collided"] = np.asarray(r["collided"], dtype=np.uint8)
    stored |= {k: r[k] for k in ATTRIBUTION if k in r}  # what each crash hit
    return m, stored


def _finish(spec: dict, arrays: dict, t0: float) -> dict:
    seconds = time.perf_counter() - t0
    write_result(Path(spec["out"]), arrays, _request(spec), seconds)
    return {"out": spec["out"], "skipped": False, "seconds": seconds}


def predict_task(spec: dict) -> dict:
    """Posterior-predictive time to collision for the motions ``spec["indices"]`` of ``files``.

    Spec keys: ``out``, ``files``, ``indices``, ``predictor``, ``vae`` (or None), ``encoder`` (a
    registered encoder posterior), ``encoder_options``, ``samples``, ``ttc``, ``decode``,
    ``seed``, ``batch``, ``plugins`` and, for bf16, ``precision``. The loop is
    :func:`~ppl_ood.inference.batched.predict_motions`, as ``ppl-ood predict``.
    """
    if _done(spec):
        return {"out": spec["out"], "skipped": True}
    from ppl_ood.inference.batched import predict_motions
    from ppl_ood.inference.encoders import get_encoder
    from ppl_ood.models.io import load_family, load_vae

    t0 = _start(spec)
    fam = load_family(spec["predictor"])
    options = spec.get("encoder_options") or {}
    needs_vae = get_encoder(spec["encoder"], "encoder", **options).needs_vae
    vae = load_vae(spec["vae"]) if needs_vae else None
    m, stored = _motions(spec)
    pred = predict_motions(
        vae,
        fam,
        m.images,
        m.actions,
        encoder=spec["encoder"],
        num_samples=spec["samples"],
        ttc=spec["ttc"],
        seed=spec["seed"],
        batch=spec["batch"],
        decode=spec.get("decode", "sample"),
        encoder_options=options,
        precision=spec.get("precision", "fp32"),
        device=spec.get("device", "cpu"),
    )
    return _finish(spec, pred.arrays() | stored, t0)


#: The spec keys every row of a prediction group shares (the analogues depend on them alone).
GROUP_KEYS = (
    "files", "indices", "vae", "encoder", "encoder_options", "samples", "decode", "seed",
    "batch", "plugins", "precision", "device",
)  # fmt: skip


def predict_group_task(spec: dict) -> dict:
    """Every row of one set and encoder on one draw of analogues, and the NLL of x* from it.

    Spec keys: ``rows``, a list of :func:`predict_task` specs that agree on :data:`GROUP_KEYS`
    (they differ in ``predictor`` and ``out``), and ``nll``: an :func:`nll_task` spec computed
    from the same draws (``from_analogues`` true; amortized encoder), or None. The motions are
    read, the VAE loaded and each batch's z and x drawn and decoded once
    (:func:`~ppl_ood.inference.batched.predict_families`); each row's file is written as
    :func:`predict_task` writes it, with that row's own request, so a finished row is skipped and
    only the missing ones run, on the same analogues (a family's numbers do not depend on which
    rows run beside it).
    """
    rows = [r for r in spec["rows"] if not _done(r)]
    nll = spec.get("nll")
    nll = nll if nll is not None and not _done(nll) else None
    outs = [r["out"] for r in spec["rows"]] + ([spec["nll"]["out"]] if spec.get("nll") else [])
    if not rows and nll is None:
        return {"out": outs, "skipped": True}
    first = spec["rows"][0]
    for r in spec["rows"]:
        bad = [k for k in GROUP_KEYS if r.get(k) != first.get(k)]
        if bad:
            raise ValueError(f"rows: a prediction group's rows differ in {bad}; group by them")
    if nll is not None and (
        first["encoder"] != "amortized" or nll["indices"] != first["indices"]
        or nll["nll_samples"] > first["samples"] or first.get("precision", "fp32") != "fp32"
    ):  # fmt: skip
        raise ValueError("nll: the shared NLL needs the rows' motions, amortized, fp32, K <= S")
    from ppl_ood.inference.batched import predict_families
    from ppl_ood.models.io import load_family, load_vae

    t0 = _start(first)
    vae = load_vae(first["vae"])
    fams = {r["out"]: load_family(r["predictor"]) for r in rows}  # none: only the NLL is missing
    m, stored = _motions(first)
    preds, nlls = predict_families(
        vae, fams, m.images, m.actions, encoder=first["encoder"], num_samples=first["samples"],
        ttc=first["ttc"], seed=first["seed"], batch=first["batch"],
        decode=first.get("decode", "sample"), encoder_options=first.get("encoder_options") or {},
        precision=first.get("precision", "fp32"), device=first.get("device", "cpu"),
        nll_samples=None if nll is None else nll["nll_samples"],
    )  # fmt: skip
    seconds = (time.perf_counter() - t0) / max(1, len(rows) + (nll is not None))
    for r in rows:
        write_result(Path(r["out"]), preds[r["out"]].arrays() | stored, _request(r), seconds)
    if nll is not None:
        write_result(Path(nll["out"]), {"nll": nlls} | stored, _request(nll), seconds)
    return {"out": outs, "skipped": False, "seconds": time.perf_counter() - t0}


def nll_task(spec: dict) -> dict:
    """The VAE's importance-sampled NLL of the motions' images (nats per image).

    Spec keys: ``out``, ``files``, ``indices``, ``vae``, ``nll_samples``, ``seed``.
    """
    if _done(spec):
        return {"out": spec["out"], "skipped": True}
    import torch

    from ppl_ood.models.io import load_vae

    t0 = _start(spec)
    vae = load_vae(spec["vae"])
    m, stored = _motions(spec)
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(spec["seed"])
        nll = vae.nll(m.images, num_samples=spec["nll_samples"]).numpy()  # (N,)
    return _finish(spec, {"nll": nll} | stored, t0)


def run_task(kind: str, spec: dict) -> dict:
    """Dispatch ``kind`` (``train`` | ``predict`` | ``predict_group`` | ``nll``) to its task."""
    tasks = {
        "train": train_task,
        "predict": predict_task,
        "predict_group": predict_group_task,
        "nll": nll_task,
    }
    return tasks[kind](spec)
