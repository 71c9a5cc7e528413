r"""SVI training of the VAE and of every predictor family [III-C, III-D].

* :func:`train_vae` fits the VAE's decoder :math:`p_\theta(x \mid z)` and amortized encoder
  :math:`q_\phi(z \mid x)` by maximising the ELBO of paper eq. (5) (``eqn:vae``),
  :math:`\mathbb E_{q_\phi}[\log p_\theta(x \mid z)] - \mathrm{KL}(q_\phi(z \mid x) \,\|\, p(z))`,
  with ``TraceMeanField_ELBO`` (analytic Gaussian KL). Validation loss: the negative ELBO per
  image; at the end the importance-sampled NLL of the validation images is recorded.
* :func:`train_family` fits a family's variational posterior :math:`q(w)` over the predictor's
  weights with the family's own model, guide and objective (``fam.model``, ``fam.guide``,
  ``fam.elbo()``); the likelihood is the Bernoulli of all 16 cumulative labels, i.e. the binary
  cross-entropy of the 16 steps. Validation loss: the posterior-predictive NLL of the labels
  (:func:`predictive_nll`). Ensembles train their members as independent tasks
  (:mod:`ppl_ood.inference.ensemble`, ``workers`` processes).

Both run :func:`~ppl_ood.inference.fit.fit_svi` (early stopping, tqdm, exact resume from
``out_dir/resume``) and, with ``out_dir``, end by writing the model checkpoint
(:func:`ppl_ood.models.io.save_vae` / :func:`~ppl_ood.models.io.save_family`).
Pyro overhead is kept low: one fused Adam (:class:`~ppl_ood.inference.optim.FusedAdam`),
Pyro's validation checks off in the hot loop (``TrainConfig.pyro_validation``), and one flat
weight site per family.

Every name of the training API is importable from here: :class:`TrainConfig`,
:class:`TrainRecord`, :class:`FusedAdam`, :func:`fit_svi`, :func:`train_vae`,
:func:`train_family`, :func:`predictive_nll`.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ppl_ood.inference.device import resolve_device, rng_devices, to_device
from ppl_ood.inference.ensemble import train_ensemble
from ppl_ood.inference.fit import RESUME_DIR, epoch_seed, fit_svi, rows, validation_seed
from ppl_ood.inference.fit_family import family_val_fn, fit_family, predictive_nll
from ppl_ood.inference.optim import FusedAdam
from ppl_ood.inference.records import TrainConfig, TrainRecord
from ppl_ood.models.elbo import MeanField_ELBO

__all__ = [
    "RESUME_DIR",
    "FusedAdam",
    "TrainConfig",
    "TrainRecord",
    "epoch_seed",
    "family_val_fn",
    "fit_family",
    "fit_svi",
    "predictive_nll",
    "rows",
    "train_family",
    "train_vae",
    "validation_seed",
]


def _arrays(data: Any, arg: str, with_labels: bool) -> tuple[Tensor, ...]:
    """``(images, actions, collided)`` or ``(images,)`` of a Motions-like object, checked."""
    from ppl_ood.models.validate import validate_batch

    need = ".images, .actions and .collided" if with_labels else ".images"
    try:
        images = data.images
        actions, collided = (data.actions, data.collided) if with_labels else (None, None)
    except AttributeError as e:
        raise ValueError(
            f"{arg}: expected a Motions-like object with {need} tensors ({e}); load one with "
            "ppl_ood.data.loader.load_motions"
        ) from None
    validate_batch(images, actions, collided)
    if images.shape[0] == 0 and arg == "val":
        raise ValueError("val: the validation set is empty; use a validation fraction > 0")
    return (images, actions, collided) if with_labels else (images,)


# --------------------------------------------------------------------------- VAE
def _vae_val_fn(vae, images: Tensor, cfg: TrainConfig) -> Callable[[], float]:
    elbo = MeanField_ELBO()

    def val() -> float:
        total = 0.0
        for xb in images.split(cfg.val_batch_size):
            total += float(elbo.loss(vae.model, vae.guide, xb, num_data=xb.shape[0]))
        return total / max(1, images.shape[0])

    return val


def train_vae(
    vae,
    train: Any,
    val: Any,
    cfg: TrainConfig,
    out_dir: str | Path | None = None,
    resume: bool = False,
    provenance: dict | None = None,
) -> TrainRecord:
    """Fit the VAE by SVI (``TraceMeanField_ELBO``: analytic KL of the Gaussian latents).

    Args:
        vae: A :class:`~ppl_ood.models.vae.VAE`.
        train: Motions-like object with ``.images`` ``(N, 3, 36, 64)`` float in ``[0, 1]``.
        val: The same for validation (negative ELBO per image; early stopping on it).
        cfg: Settings.
        out_dir: If given: resume checkpoints each epoch, and the final VAE checkpoint
            (``save_vae``) in ``out_dir``.
        resume: Continue an interrupted run from ``out_dir``.
        provenance: Data provenance stored in the checkpoint.

    Returns:
        The :class:`TrainRecord` (the VAE holds the best weights afterwards); ``val_nll`` is
        the mean importance-sampled NLL of the validation images (``cfg.nll_samples``), nats
        per image.

    Raises:
        ValueError: If ``train`` or ``val`` is not Motions-like, its images are not
            ``(N, 3, 36, 64)`` floats in ``[0, 1]``, or ``val`` is empty.
    """
    (x_train,) = _arrays(train, "train", with_labels=False)
    (x_val,) = _arrays(val, "val", with_labels=False)
    device = resolve_device(cfg.device, "device")
    vae.to(device)
    x_train, x_val = to_device(device, x_train, x_val)
    if cfg.precision != "fp32":
        warnings.warn(
            f"precision={cfg.precision!r}: VAE training under bf16 autocast diverged on the "
            "textures data (docs/models.md, 'Precision'); prefer precision='fp32'",
            stacklevel=2,
        )
    vae.train()
    record = fit_svi(
        vae,
        vae.model,
        vae.guide,
        MeanField_ELBO(num_particles=cfg.num_particles),
        (x_train,),
        _vae_val_fn(vae, x_val, cfg),
        cfg,
        kind="vae",
        out_dir=out_dir,
        resume=resume,
        desc="train vae",
    )
    record.num_val = int(x_val.shape[0])
    vae.eval()
    with torch.random.fork_rng(devices=rng_devices(x_val)):
        torch.manual_seed(validation_seed(cfg.seed))
        nll = vae.nll(x_val, num_samples=cfg.nll_samples)  # (N_val,)
    record.val_nll = float(nll.mean())
    if out_dir is not None:
        from ppl_ood.models.io import save_vae

        save_vae(out_dir, vae, record, provenance, train_config=cfg)
    return record


# --------------------------------------------------------------------------- families
def train_family(
    fam,
    train: Any,
    val: Any,
    cfg: TrainConfig,
    out_dir: str | Path | None = None,
    workers: int = 1,
    resume: bool = False,
    provenance: dict | None = None,
    transform: Any = None,
) -> TrainRecord:
    """Fit a predictor family by SVI (``fam.model``, ``fam.guide``, ``fam.elbo()``).

    Args:
        fam: A family from :func:`ppl_ood.models.families.get_family`.
        train: Motions-like object with ``.images`` ``(N, 3, 36, 64)`` float in ``[0, 1]``,
            ``.actions`` ``(N, 16)`` in ``[-1, 1]`` and ``.collided`` ``(N, 16)`` 0/1.
        val: The same for validation (predictive NLL per motion; early stopping on it).
        cfg: Settings.
        out_dir: If given: resume checkpoints every epoch and the final family checkpoint
            (``save_family``) in ``out_dir``; bootstrap members under ``out_dir/members``.
        workers: Processes for the bootstrap members (other families train in this process).
        resume: Continue an interrupted run from ``out_dir``.
        provenance: Data provenance stored in the checkpoint.
        transform: A minibatch transform (``(images, actions, collided)`` -> the same) applied
            before each step (:func:`~ppl_ood.inference.fit.fit_svi`): fresh reconstructions.
            Not for ensembles (their members train in worker processes).

    Returns:
        The :class:`TrainRecord` (the family holds the best weights afterwards).

    Raises:
        ValueError: If ``train`` or ``val`` is not Motions-like, has a wrong shape, dtype or
            range (the message names the tensor), ``val`` is empty, or a ``transform`` is
            given for an ensemble.
    """
    if transform is not None and getattr(fam, "is_ensemble", False):
        raise ValueError(
            f"transform: family {fam.family_name!r} is an ensemble, whose members train in "
            "worker processes; fresh reconstructions train the other families only (use "
            "recon_mode = 'frozen' for it)"
        )
    device = resolve_device(cfg.device, "device")
    train_arrays = to_device(device, *_arrays(train, "train", with_labels=True))
    val_arrays = to_device(device, *_arrays(val, "val", with_labels=True))
    fam.to(device)
    if getattr(fam, "is_ensemble", False):
        record = train_ensemble(fam, train_arrays, val_arrays, cfg, out_dir, workers, resume)
    else:
        record = fit_family(fam, train_arrays, val_arrays, cfg, out_dir, resume,
                            transform=transform)  # fmt: skip
    if out_dir is not None:
        from ppl_ood.models.io import save_family

        save_family(out_dir, fam, record, provenance, train_config=cfg)
    return record
