r"""Fitting one (non-ensemble) predictor family, and the predictive NLL it early-stops on.

:func:`fit_family` runs :func:`~ppl_ood.inference.fit.fit_svi` with the family's own model, guide
and ELBO; :func:`family_val_fn` is its validation loss, :func:`predictive_nll`. Ensembles
(:mod:`ppl_ood.inference.ensemble`) call :func:`fit_family` once per member.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from ppl_ood.inference.fit import fit_svi
from ppl_ood.inference.records import TrainConfig, TrainRecord


def predictive_nll(
    fam, images: Tensor, actions: Tensor, collided: Tensor, num_samples: int, batch_size: int = 512
) -> float:
    r"""Posterior-predictive negative log-likelihood of the labels, nats per motion.

    .. math:: -\frac1M \sum_{i=1}^M \sum_{t=1}^{16} \log \operatorname{Bernoulli}
        \big(y_{i,t};\ \bar p_{i,t}\big), \qquad
        \bar p_{i,t} = \frac1S \sum_{s=1}^S \sigma\big(f_{w_s}(x_i, A_i)_t\big),

    with ``S = num_samples`` posterior samples :math:`w_s` and :math:`\bar p` clamped to
    ``[1e-6, 1 - 1e-6]``.

    Args:
        fam: A fitted family (``predict_probs``).
        images: ``(M, 3, 36, 64)`` float in ``[0, 1]`` (or uint8, divided by 255).
        actions: ``(M, 16)`` in ``[-1, 1]``.
        collided: ``(M, 16)`` 0/1 labels.
        num_samples: ``S``.
        batch_size: Motions per pass.
    """
    total = 0.0
    for xb, ab, yb in zip(
        images.split(batch_size), actions.split(batch_size), collided.split(batch_size)
    ):
        if xb.dtype == torch.uint8:
            xb = xb.float() / 255.0
        p = fam.predict_probs(xb, ab, num_samples=num_samples).mean(0)  # (B, 16)
        p = p.clamp(1e-6, 1 - 1e-6)
        total += float(-(yb * p.log() + (1 - yb) * (1 - p).log()).sum())
    return total / max(1, images.shape[0])


def family_val_fn(fam, val_arrays, cfg: TrainConfig) -> Callable[[], float]:
    """The validation loss of a family: :func:`predictive_nll` (one sample if deterministic)."""
    s = cfg.val_samples if fam.stochastic else 1

    def val() -> float:
        return predictive_nll(fam, *val_arrays, num_samples=s, batch_size=cfg.val_batch_size)

    return val


def fit_family(
    fam, train_arrays, val_arrays, cfg, out_dir=None, resume=False, index=None, desc=None,
    transform=None,
) -> TrainRecord:  # fmt: skip
    """Fit one (non-ensemble) family by :func:`fit_svi` with its own model, guide and ELBO.

    Args:
        fam: The family.
        train_arrays: ``(images (N, 3, 36, 64), actions (N, 16), collided (N, 16))``.
        val_arrays: The same for validation.
        cfg: Settings.
        out_dir: Resume checkpoints go to ``out_dir/resume`` (``None``: none).
        resume: Continue an interrupted run.
        index: ``(N',)`` training rows (a bootstrap resample), else all.
        desc: Progress-bar label.
        transform: A minibatch transform (:func:`~ppl_ood.inference.fit.fit_svi`), or None.
    """
    fam.train()
    record = fit_svi(
        fam,
        fam.model,
        fam.guide,
        fam.elbo(cfg.num_particles),
        train_arrays,
        family_val_fn(fam, val_arrays, cfg),
        cfg,
        kind=f"family:{fam.family_name}",
        out_dir=out_dir,
        resume=resume,
        index=index,
        desc=desc or f"train {fam.family_name}",
        transform=transform,
    )
    record.num_val = int(val_arrays[0].shape[0])
    fam.eval()
    return record
