r"""The SVI driver: minibatch steps, validation, early stopping and exact resume.

:func:`fit_svi` steps ``pyro.infer.SVI`` over shuffled minibatches of ``N`` training rows; the
model, guide and objective come from the object being trained (the driver only steps).
Each step minimises the minibatch estimate of the negative ELBO

.. math:: -\mathcal L = \frac{N}{B}\sum_{i \in \text{batch}} -\mathbb E_q \log p(y_i \mid w)
    + \mathrm{KL}(q(w) \,\|\, p(w)),

where the model's ``pyro.plate("data", N, subsample=...)`` supplies the ``N / B`` factor and the
global sites (weights) sit outside it, so their KL counts once per data set.

After every epoch a validation loss is computed with a fixed RNG seed (so it is comparable
between epochs); the best weights are kept and restored at the end (early stopping with
``patience``). With ``out_dir`` a resume checkpoint (weights, best weights, Adam state, torch RNG
state, the record so far) is written to ``out_dir/resume`` every epoch; a resumed run continues
from its last finished epoch and ends with exactly the numbers of an uninterrupted one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyro
import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from ppl_ood.checkpoint import META_FILE, CheckpointError, load_checkpoint, save_checkpoint
from ppl_ood.inference.device import rng_devices
from ppl_ood.inference.optim import FusedAdam
from ppl_ood.inference.precision import autocast
from ppl_ood.inference.records import TrainConfig, TrainRecord

RESUME_DIR = "resume"
"""Sub-folder of ``out_dir`` that holds the resume checkpoint of a run."""


def rows(a: Tensor, idx: Tensor) -> Tensor:
    """``a[idx]``; 8-bit images (kept as uint8 to save memory) become floats in ``[0, 1]``."""
    out = a[idx]
    return out.float() / 255.0 if out.dtype == torch.uint8 else out


def epoch_seed(seed: int, epoch: int, salt: int = 0) -> int:
    """A 32-bit seed derived from ``(seed, epoch, salt)`` (``numpy.random.SeedSequence``)."""
    return int(np.random.SeedSequence([seed, epoch, salt]).generate_state(1)[0])


def validation_seed(seed: int) -> int:
    """The fixed seed every validation pass of a run uses (the same for every epoch)."""
    return epoch_seed(seed, 0, salt=1)


class _Run:
    """Mutable state of one fit: parameters, optimiser, record, best weights, patience count."""

    def __init__(self, target: nn.Module, cfg: TrainConfig, kind: str, n: int) -> None:
        self.params = dict(target.named_parameters())
        self.names = {id(p): k for k, p in self.params.items()}
        self.optim = FusedAdam({"lr": cfg.lr})
        self.record = TrainRecord(kind=kind, num_train=n)
        self.best = self.snapshot()
        self.bad = 0

    def snapshot(self) -> dict[str, Tensor]:
        return {k: p.detach().clone() for k, p in self.params.items()}

    def restore_best(self) -> None:
        with torch.no_grad():
            for k, p in self.params.items():
                p.copy_(self.best[k])

    def save(self, resume_dir: Path, cfg: TrainConfig, finished: bool) -> None:
        tensors = {f"param.{k}": p for k, p in self.params.items()}
        tensors.update({f"best.{k}": v for k, v in self.best.items()})
        tensors.update({f"optim.{k}": v for k, v in self.optim.state_tensors(self.names).items()})
        tensors["rng.torch"] = torch.get_rng_state()
        meta = {
            "kind": "resume",
            "target_kind": self.record.kind,
            "record": self.record.to_dict(),
            "train_config": cfg.to_dict(),
            "bad_epochs": self.bad,
            "finished": finished,
        }
        save_checkpoint(resume_dir, tensors, meta)

    def load(self, resume_dir: Path) -> None:
        """Continue from the resume state in ``resume_dir`` (weights, Adam, RNG, record).

        Raises:
            ValueError: If it is the state of another kind of run or model.
            CheckpointError: If it is damaged: a tensor of the wrong shape or dtype (a bad
                ``rng.torch``), a missing tensor or field, a record that does not parse.
        """
        tensors, meta = load_checkpoint(resume_dir)
        kind = self.record.kind
        if meta.get("kind") != "resume" or meta.get("target_kind") != kind:
            raise ValueError(
                f"resume: {resume_dir} is not a resume checkpoint of a {kind!r} run; pass "
                "resume=False or another out_dir"
            )
        missing = sorted(k for k in self.params if f"param.{k}" not in tensors)
        if missing:
            raise ValueError(
                f"resume: {resume_dir} lacks parameters {missing} of this model (another model "
                "configuration); pass resume=False or another out_dir"
            )
        try:
            self._restore(tensors, meta)
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise CheckpointError(
                f"resume: the resume state {resume_dir} is damaged ({type(err).__name__}: "
                f"{err}); start the run again (`ppl-ood train ... --overwrite` instead of "
                "--resume, or resume=False)"
            ) from None

    def _restore(self, tensors: dict[str, Tensor], meta: dict) -> None:
        """Put a resume state's tensors and record in place; every part checked first."""
        rng = tensors["rng.torch"]
        want = torch.get_rng_state()
        if rng.dtype != want.dtype or rng.shape != want.shape:
            raise ValueError(
                f"rng.torch is {str(rng.dtype).replace('torch.', '')}{list(rng.shape)}, not "
                f"the generator state uint8{list(want.shape)}"
            )
        for k, p in self.params.items():
            for name in (f"param.{k}", f"best.{k}"):
                t = tensors[name]
                if t.shape != p.shape or t.dtype != p.dtype:
                    raise ValueError(f"{name} has shape {list(t.shape)}, not {list(p.shape)}")
        record = TrainRecord.from_dict(meta["record"])
        done = record.epochs_run
        if isinstance(done, bool) or not isinstance(done, int) or done < 0:
            raise ValueError(f"record.epochs_run is {done!r}, not a count of epochs")
        if not (isinstance(record.losses, list) and isinstance(record.val_losses, list)):
            raise ValueError("record.losses / val_losses are not lists")
        if len(record.losses) != done or len(record.val_losses) != done:
            raise ValueError(f"the record's loss curves do not have its {done} epochs")
        bad = meta["bad_epochs"]
        if isinstance(bad, bool) or not isinstance(bad, int) or bad < 0:
            raise ValueError(f"bad_epochs is {bad!r}, not a count")
        torch.set_rng_state(rng)  # before any parameter changes: an invalid state fails here
        with torch.no_grad():
            for k, p in self.params.items():
                p.copy_(tensors[f"param.{k}"])
                self.best[k] = tensors[f"best.{k}"].clone()
        optim_state = {k[len("optim.") :]: v for k, v in tensors.items() if k.startswith("optim.")}
        self.optim.load_state_tensors(optim_state, self.params)
        self.record = record
        self.record.resumed_from = self.record.epochs_run
        self.bad = bad


def fit_svi(
    target: nn.Module,
    model: Callable,
    guide: Callable,
    elbo: pyro.infer.ELBO,
    arrays: tuple[Tensor, ...],
    val_fn: Callable[[], float],
    cfg: TrainConfig,
    kind: str,
    out_dir: str | Path | None = None,
    resume: bool = False,
    index: Tensor | None = None,
    desc: str = "train",
    transform: Callable[[list[Tensor]], list[Tensor]] | None = None,
) -> TrainRecord:
    """Train ``target``'s parameters by SVI with early stopping; restore the best weights.

    Args:
        target: Module whose ``named_parameters()`` are exactly the trained parameters.
        model: Pyro model called as ``model(*batch, num_data=N)``.
        guide: Pyro guide with the same signature.
        elbo: The objective.
        arrays: Data tensors with a leading data dimension ``(N_rows, ...)``, sliced into
            minibatches (uint8 tensors are divided by 255 per batch).
        val_fn: Returns the validation loss (called once per epoch, with a fixed RNG seed).
        cfg: Settings.
        kind: Label for the record (and the check that a resume folder belongs to this run).
        out_dir: If given, a resume checkpoint is written to ``out_dir/resume`` every epoch.
        resume: Continue from ``out_dir/resume`` if it exists.
        index: ``(N,)`` rows of ``arrays`` that form the training set (bootstrap resamples),
            else all rows.
        desc: Progress-bar label.
        transform: Applied to each minibatch (the sliced tensors, in order) before its step,
            drawing from the training stream: fresh VAE reconstructions of its images
            (:func:`ppl_ood.workflow.fresh_reconstructions`). ``None``: the rows as they are.

    Returns:
        The :class:`TrainRecord`; ``target`` holds the weights of its best epoch.

    Raises:
        ValueError: On an empty training set or a resume folder of another run.
        FloatingPointError: If the training loss becomes NaN or infinite.
    """
    n = int(index.numel()) if index is not None else arrays[0].shape[0]
    if n == 0:
        raise ValueError("train: the training set is empty; pass at least one example")
    run = _Run(target, cfg, kind, n)
    svi = pyro.infer.SVI(model, guide, run.optim, elbo)
    resume_dir = Path(out_dir) / RESUME_DIR if out_dir is not None else None
    if resume and resume_dir is not None and (resume_dir / META_FILE).is_file():
        run.load(resume_dir)
        if run.record.stopped_early or run.record.epochs_run >= cfg.epochs:  # nothing left
            run.restore_best()
            return run.record
    else:
        pyro.set_rng_seed(cfg.seed)
    record = run.record
    device = arrays[0].device.type
    t0, seconds0 = time.perf_counter(), record.seconds
    steps_per_epoch = -(-n // cfg.batch_size)
    bar = tqdm(
        desc=desc,
        disable=not cfg.progress,
        unit="step",
        initial=record.epochs_run * steps_per_epoch,
        total=cfg.epochs * steps_per_epoch,
    )
    for epoch in range(record.epochs_run, cfg.epochs):
        g = torch.Generator().manual_seed(epoch_seed(cfg.seed, epoch))
        perm = torch.randperm(n, generator=g)
        order = index[perm] if index is not None else perm  # (N,)
        total = 0.0
        with pyro.validation_enabled(cfg.pyro_validation), autocast(cfg.precision, device):
            for b0 in range(0, n, cfg.batch_size):
                idx = order[b0 : b0 + cfg.batch_size]
                batch = [rows(a, idx) for a in arrays]
                if transform is not None:
                    batch = transform(batch)
                total += svi.step(*batch, num_data=n)
                bar.update(1)
        train_loss = total / steps_per_epoch / n
        if not math.isfinite(train_loss):
            raise FloatingPointError(
                f"{desc}: the training loss became {train_loss} in epoch {epoch}; lower the "
                "learning rate (lr) or check the data"
            )
        with torch.random.fork_rng(devices=rng_devices(arrays[0])), torch.no_grad():
            pyro.set_rng_seed(validation_seed(cfg.seed))
            val = float(val_fn())
        record.losses.append(train_loss)
        record.val_losses.append(val)
        record.epochs_run = epoch + 1
        if val < record.best_val_loss:
            record.best_val_loss, record.best_epoch, run.bad = val, epoch, 0
            run.best = run.snapshot()
        else:
            run.bad += 1
        stop = cfg.patience is not None and run.bad >= cfg.patience and epoch + 1 < cfg.epochs
        record.stopped_early = stop
        record.seconds = seconds0 + time.perf_counter() - t0
        bar.set_postfix(epoch=epoch + 1, loss=f"{train_loss:.4g}", val=f"{val:.4g}")
        if resume_dir is not None:
            run.save(resume_dir, cfg, finished=stop or epoch + 1 == cfg.epochs)
        if stop:
            break
    bar.close()
    run.restore_best()
    return record
