r"""Training of ensemble families: every member is an independent task.

A bootstrap family (:class:`~ppl_ood.models.families.bootstrap.BootstrapFamily`) is the uniform
mixture of ``K`` point masses, :math:`q(w) = \frac1K \sum_k \delta(w - \hat w_k)`. Member
:math:`k` is a deterministic family MAP-fit to its own seeded bootstrap resample
(``fam.resample_indices(k, N)``) from its own initial weights (``fam.member_config(k)``), so the
members are separate tasks: :func:`ppl_ood.parallel.run_tasks` runs them in ``workers`` spawned
processes (one torch thread each), and the result does not depend on ``workers``. With
``out_dir`` each member writes its own resume and final checkpoints under
``out_dir/members/member_KKK``; an interrupted ensemble resumes member by member.

With more than one worker the training arrays are shared through one temporary safetensors
file (images stored as uint8 when that is exact), not pickled into each task.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import pyro
import torch
from torch import Tensor

from ppl_ood.inference.device import resolve_device, rng_devices, to_device
from ppl_ood.inference.fit import validation_seed
from ppl_ood.inference.fit_family import family_val_fn, fit_family
from ppl_ood.inference.records import TrainConfig, TrainRecord

MEMBERS_DIR = "members"
"""Sub-folder of ``out_dir`` that holds one checkpoint folder per ensemble member."""


def member_dir(out_dir: str | Path, k: int) -> Path:
    """Checkpoint folder of member ``k``: ``out_dir/members/member_KKK``."""
    return Path(out_dir) / MEMBERS_DIR / f"member_{k:03d}"


def _member_task(
    k: int,
    member_config: dict,
    index: np.ndarray,
    cfg_dict: dict,
    data: dict | str,
    out_dir: str | None,
    resume: bool,
) -> tuple[dict, np.ndarray]:
    """Train ensemble member ``k`` (a top-level function, so worker processes can run it).

    Args:
        k: Member index.
        member_config: ``config()`` of the member (a deterministic family).
        index: ``(N,)`` int64 rows of the training set the member is fit to.
        cfg_dict: ``TrainConfig.to_dict()``.
        data: ``{"train": arrays, "val": arrays}`` (in-process) or the path of the shared
            safetensors file (worker processes).
        out_dir: The ensemble's checkpoint folder, or ``None``.
        resume: Continue the member's interrupted run.

    Returns:
        ``(record dict, flat weights (P,))``.
    """
    from ppl_ood.models.families import get_family

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # identical numerics whatever the number of workers
    try:
        if isinstance(data, str):
            from safetensors.torch import load_file

            raw = load_file(data)  # images stay uint8 when exact; batches are converted
            train_arrays = tuple(raw[f"train.{a}"] for a in ("images", "actions", "collided"))
            val_arrays = tuple(raw[f"val.{a}"] for a in ("images", "actions", "collided"))
        else:
            train_arrays, val_arrays = data["train"], data["val"]
        cfg = TrainConfig.from_dict(cfg_dict)
        cfg.progress = False
        device = resolve_device(cfg.device, "device")
        train_arrays, val_arrays = to_device(device, *train_arrays), to_device(device, *val_arrays)
        member = get_family(
            member_config["family"], **member_config["options"], net_config=member_config["net"]
        ).to(device)
        mdir = None if out_dir is None else str(member_dir(out_dir, k))
        rec = fit_family(
            member,
            train_arrays,
            val_arrays,
            cfg,
            mdir,
            resume,
            index=torch.as_tensor(index),
            desc=f"member {k}",
        )
        if mdir is not None:
            from ppl_ood.models.io import save_family

            save_family(mdir, member, rec, train_config=cfg)
        return rec.to_dict(), member.loc.detach().cpu().numpy().copy()
    finally:
        torch.set_num_threads(threads)


def _as_storable(images: Tensor) -> Tensor:
    """``images`` as uint8 when that is exact (images of ``k / 255``), else unchanged."""
    u8 = torch.round(images * 255.0).to(torch.uint8)
    return u8 if torch.equal(u8.float() / 255.0, images) else images


def _shared_file(folder: str, train_arrays, val_arrays) -> str:
    from safetensors.torch import save_file

    path = str(Path(folder) / "data.safetensors")
    tensors = {}
    for split, arrays in (("train", train_arrays), ("val", val_arrays)):
        images, actions, collided = arrays
        tensors[f"{split}.images"] = _as_storable(images).contiguous()
        tensors[f"{split}.actions"] = actions.contiguous()
        tensors[f"{split}.collided"] = collided.contiguous()
    save_file(tensors, path)
    return path


def _mean_curve(members: list[dict], key: str, epochs: int) -> list[float]:
    """Per epoch, the mean of ``key`` over the members that ran that epoch."""
    return [float(np.mean([m[key][e] for m in members if len(m[key]) > e])) for e in range(epochs)]


def train_ensemble(
    fam,
    train_arrays: tuple[Tensor, Tensor, Tensor],
    val_arrays: tuple[Tensor, Tensor, Tensor],
    cfg: TrainConfig,
    out_dir: str | Path | None = None,
    workers: int = 1,
    resume: bool = False,
) -> TrainRecord:
    """Fit every member of an ensemble family as an independent task; store their weights.

    Args:
        fam: An ensemble family (``is_ensemble``; ``num_members``, ``member_config(k)``,
            ``resample_indices(k, N)``, ``set_members(weights)``).
        train_arrays: ``(images (N, 3, 36, 64), actions (N, 16), collided (N, 16))``.
        val_arrays: The same for validation.
        cfg: Settings of every member's run.
        out_dir: Ensemble checkpoint folder (members under ``out_dir/members``), or ``None``.
        workers: Processes (1: in this process).
        resume: Continue interrupted member runs.

    Returns:
        A :class:`TrainRecord` whose curves are the member means per epoch, whose
        ``best_val_loss`` is the predictive NLL of the whole ensemble on the validation set,
        and whose ``members`` holds every member's record.
    """
    from ppl_ood.parallel import run_tasks

    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: must be a positive integer, got {workers!r}")
    n = train_arrays[0].shape[0]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ppl_ood_members_") as tmp:
        if workers > 1:
            data: dict | str = _shared_file(tmp, train_arrays, val_arrays)
        else:
            data = {"train": train_arrays, "val": val_arrays}
        out = None if out_dir is None else str(out_dir)
        tasks = [
            (k, fam.member_config(k), fam.resample_indices(k, n), cfg.to_dict(), data, out, resume)
            for k in range(fam.num_members)
        ]
        results = run_tasks(
            _member_task, tasks, workers=workers, desc="bootstrap members", progress=cfg.progress
        )
    fam.set_members([torch.as_tensor(w) for _, w in results])
    fam.to(val_arrays[0].device)  # the members' weights, where the data is
    members = [r for r, _ in results]
    epochs = max(m["epochs_run"] for m in members)
    record = TrainRecord(
        kind=f"family:{fam.family_name}",
        losses=_mean_curve(members, "losses", epochs),
        val_losses=_mean_curve(members, "val_losses", epochs),
        best_epoch=max(m["best_epoch"] for m in members),
        stopped_early=all(m["stopped_early"] for m in members),
        epochs_run=epochs,
        seconds=time.perf_counter() - t0,
        num_train=n,
        num_val=int(val_arrays[0].shape[0]),
        members=members,
    )
    with torch.random.fork_rng(devices=rng_devices(val_arrays[0])), torch.no_grad():
        pyro.set_rng_seed(validation_seed(cfg.seed))
        record.best_val_loss = family_val_fn(fam, val_arrays, cfg)()
    return record
