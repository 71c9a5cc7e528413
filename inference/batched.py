"""The prediction loop over many motions, shared by ``ppl-ood predict`` and the experiments.

:func:`predict_motions` draws one set of S weight draws for the whole run (as a deployed robot
would: each motion's estimate is still an S-sample Monte Carlo estimate), then calls
:func:`~ppl_ood.inference.predictive.posterior_predictive` on batches of motions with seed
``seed + k`` for batch ``k``, and gathers the per-motion summaries.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from ppl_ood.inference.device import resolve_device
from ppl_ood.inference.predictive import posterior_predictive


@dataclass
class MotionPredictions:
    """Per-motion summaries of the posterior predictive for N motions.

    Attributes:
        ttc_mean: (N,) mean time to collision, seconds.
        ttc_std: (N,) its standard deviation over the S samples.
        mean_probs: (N, 16) posterior-predictive P(collided by step t).
        diagnostics: Per-motion (N,) diagnostics of the encoder posterior (``r_hat``, ...).
        records: One encoder record per batch (e.g. the MCMC results), when the encoder has one.
        config: The first batch's predictive config (encoder, S, TTC method, ...).
    """

    ttc_mean: np.ndarray
    ttc_std: np.ndarray
    mean_probs: np.ndarray
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)
    records: list = field(default_factory=list)
    config: dict = field(default_factory=dict)

    def arrays(self) -> dict[str, np.ndarray]:
        """``ttc_mean``, ``ttc_std``, ``mean_probs`` and the diagnostics, by name."""
        return {
            "ttc_mean": self.ttc_mean,
            "ttc_std": self.ttc_std,
            "mean_probs": self.mean_probs,
            **self.diagnostics,
        }


def predict_motions(
    vae: Any | None,
    fam: Any,
    images: Tensor,
    actions: Tensor,
    encoder: str = "amortized",
    num_samples: int = 100,
    ttc: str = "expected",
    seed: int = 0,
    batch: int = 32,
    decode: str = "sample",
    encoder_options: dict | None = None,
    batch_options: Callable[[int], dict] | None = None,
    progress: bool = False,
    precision: str = "fp32",
    device: str = "cpu",
) -> MotionPredictions:
    """Posterior-predictive time to collision for every motion, in batches.

    Args:
        vae: The VAE (``None`` for an encoder that needs none).
        fam: The trained family.
        images: (N, 3, 36, 64) floats in [0, 1].
        actions: (N, 16) in [-1, 1].
        encoder: A registered encoder-posterior name.
        num_samples: S per motion.
        ttc: Time-to-collision method.
        seed: Seeds the weight draws (``torch.manual_seed(seed)``) and batch ``k`` (``seed + k``).
        batch: Motions per call of the predictive.
        decode: ``sample`` or ``mean`` decoding of x.
        encoder_options: Options of the encoder.
        batch_options: ``k -> dict`` of extra encoder options for batch ``k`` (e.g. the folder
            where batch ``k``'s MCMC record goes).
        progress: Show a tqdm bar.
        precision: ``fp32`` or ``bf16`` (see
            :func:`~ppl_ood.inference.predictive.posterior_predictive`).
        device: ``cpu``, ``cuda`` or ``auto`` (:mod:`ppl_ood.inference.device`): the models
            and each batch go there; the results come back as CPU arrays.

    Returns:
        The :class:`MotionPredictions`.

    Raises:
        ValueError: On a device that is not available, or the ``mcmc`` encoder off the CPU
            (its HMC runs on the CPU only).
    """
    dev = resolve_device(device, "device")
    if dev.type != "cpu" and encoder == "mcmc":
        raise ValueError("device: the mcmc encoder runs on the CPU only; pass device cpu")
    for model in (vae, fam):
        if model is not None:
            model.to(dev)
    n = images.shape[0]
    torch.manual_seed(seed)
    with torch.no_grad():
        draws = fam.sample_weight_draws(num_samples)  # (S, P)
    cols: dict[str, list] = {"ttc_mean": [], "ttc_std": [], "mean_probs": []}
    diag: dict[str, list] = {}
    records, config = [], {}
    starts = range(0, n, batch)
    for k, s in enumerate(tqdm(starts, desc="predict", disable=not progress)):
        opts = dict(encoder_options or {})
        if batch_options is not None:
            opts |= batch_options(k)
        res = posterior_predictive(
            vae,
            fam,
            images[s : s + batch].to(dev),
            actions[s : s + batch].to(dev),
            encoder=encoder,
            num_samples=num_samples,
            ttc=ttc,
            seed=seed + k,
            decode=decode,
            weight_draws=draws,
            encoder_options=opts,
            precision=precision,
        )
        cols["ttc_mean"].append(res.ttc_mean.cpu().numpy())  # (b,)
        cols["ttc_std"].append(res.ttc_std.cpu().numpy())  # (b,)
        cols["mean_probs"].append(res.mean_probs.cpu().numpy())  # (b, 16)
        for key, v in res.diagnostics.items():
            diag.setdefault(key, []).append(np.asarray(v.cpu() if torch.is_tensor(v) else v))
        if res.mcmc is not None:
            records.append(res.mcmc)
        config = config or res.config
    empty = {"ttc_mean": (0,), "ttc_std": (0,), "mean_probs": (0, 16)}
    out = {
        k: np.concatenate(v) if v else np.zeros(empty[k], dtype=np.float32)
        for k, v in cols.items()
    }
    return MotionPredictions(
        **out,
        diagnostics={k: np.concatenate(v) for k, v in diag.items()},
        records=records,
        config=config,
    )
