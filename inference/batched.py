"""The prediction loop over many motions, shared by ``ppl-ood predict`` and the experiments.

:func:`predict_families` draws one set of S weight draws per family for the whole run (as a
deployed robot would: each motion's estimate is still an S-sample Monte Carlo estimate; each
family's draws are seeded by ``seed`` alone), then for batch ``k`` of the motions draws the
encoder's z and the decoded analogues x once with seed ``seed + k``
(:func:`~ppl_ood.inference.predictive.draw_analogues`) and runs every family on them
(:func:`~ppl_ood.inference.predictive.posterior_predictive`): common random numbers, and one VAE
pass per batch for all families. The IWAE NLL of x* can come from the same draws. A family's
predictions are the same whichever families run beside it. :func:`predict_motions` is the loop
for one family.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from ppl_ood.inference.device import resolve_device
from ppl_ood.inference.precision import Precision, resolve_precision
from ppl_ood.inference.predictive import draw_analogues, posterior_predictive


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
    """Posterior-predictive time to collision for every motion, in batches (one family).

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
        The :class:`MotionPredictions` (those :func:`predict_families` gives this family).

    Raises:
        ValueError: On a device that is not available, or the ``mcmc`` encoder off the CPU
            (its HMC runs on the CPU only).
    """
    preds, _ = predict_families(
        vae, {"_": fam}, images, actions, encoder, num_samples, ttc, seed, batch, decode,
        encoder_options, batch_options, progress, precision, device,
    )  # fmt: skip
    return preds["_"]


def predict_families(
    vae: Any | None,
    families: Mapping[str, Any],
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
    nll_samples: int | None = None,
) -> tuple[dict[str, MotionPredictions], np.ndarray | None]:
    """Every family's posterior predictive on the same analogues, and optionally the NLL of x*.

    Args:
        vae: The VAE (``None`` for an encoder that needs none).
        families: ``{name: trained family}``; each family's S weight draws are made after
            ``torch.manual_seed(seed)``, whatever the other families.
        images: (N, 3, 36, 64) floats in [0, 1].
        actions: (N, 16) in [-1, 1].
        encoder: A registered encoder-posterior name.
        num_samples: S per motion.
        ttc: Time-to-collision method.
        seed: Seeds the weight draws and batch ``k``'s analogues (``seed + k``).
        batch: Motions per batch (one :func:`draw_analogues` each).
        decode: ``sample`` or ``mean`` decoding of x.
        encoder_options: Options of the encoder.
        batch_options: ``k -> dict`` of extra encoder options for batch ``k``.
        progress: Show a tqdm bar.
        precision: ``fp32`` or ``bf16``.
        device: ``cpu``, ``cuda`` or ``auto``.
        nll_samples: K: also return the IWAE estimate of -log p(x*) per motion (N,) in nats
            from the first K of the S latents each batch draws (amortized encoder, fp32, K <= S).

    Returns:
        ``({name: MotionPredictions}, nll or None)``.

    Raises:
        ValueError: As :func:`predict_motions`; for no family and no ``nll_samples``; for
            ``nll_samples`` with another encoder, bf16 or K > S.
    """
    dev = resolve_device(device, "device")
    if dev.type != "cpu" and encoder == "mcmc":
        raise ValueError("device: the mcmc encoder runs on the CPU only; pass device cpu")
    if not families and nll_samples is None:
        raise ValueError("families: pass at least one trained family (or nll_samples)")
    precision = resolve_precision(precision, device_type=dev.type).value
    if nll_samples is not None and precision != Precision.FP32.value:
        raise ValueError("nll_samples: the NLL is computed in fp32; pass precision fp32")
    for model in (vae, *families.values()):
        if model is not None:
            model.to(dev)
    n = images.shape[0]
    draws = {}
    for name, fam in families.items():
        torch.manual_seed(seed)
        with torch.no_grad():
            draws[name] = fam.sample_weight_draws(num_samples)  # (S, P)
    cols = {name: {"ttc_mean": [], "ttc_std": [], "mean_probs": []} for name in families}
    diag: dict[str, list] = {}
    records, config, nll = [], {name: {} for name in families}, []
    starts = range(0, n, batch)
    for k, s in enumerate(tqdm(starts, desc="predict", disable=not progress)):
        opts = dict(encoder_options or {})
        if batch_options is not None:
            opts |= batch_options(k)
        xb, ab = images[s : s + batch].to(dev), actions[s : s + batch].to(dev)
        shared = draw_analogues(
            vae, xb, encoder, num_samples, seed + k, decode, opts, precision=precision,
            log_weights=nll_samples is not None,
        )  # fmt: skip
        if nll_samples is not None:
            nll.append(shared.nll(nll_samples).cpu().numpy())  # (b,)
        for name, fam in families.items():
            res = posterior_predictive(
                vae, fam, xb, ab, num_samples=num_samples, ttc=ttc, seed=seed + k,
                weight_draws=draws[name], precision=precision, analogues=shared,
            )  # fmt: skip
            cols[name]["ttc_mean"].append(res.ttc_mean.cpu().numpy())  # (b,)
            cols[name]["ttc_std"].append(res.ttc_std.cpu().numpy())  # (b,)
            cols[name]["mean_probs"].append(res.mean_probs.cpu().numpy())  # (b, 16)
            config[name] = config[name] or res.config
        for key, v in shared.diagnostics.items():
            diag.setdefault(key, []).append(np.asarray(v.cpu() if torch.is_tensor(v) else v))
        if shared.record is not None:
            records.append(shared.record)
    empty = {"ttc_mean": (0,), "ttc_std": (0,), "mean_probs": (0, 16)}
    diagnostics = {k: np.concatenate(v) for k, v in diag.items()}
    out = {}
    for name in families:
        arrays = {
            k: np.concatenate(v) if v else np.zeros(empty[k], dtype=np.float32)
            for k, v in cols[name].items()
        }
        out[name] = MotionPredictions(
            **arrays, diagnostics=diagnostics, records=records, config=config[name]
        )
    if nll_samples is None:
        return out, None
    return out, np.concatenate(nll) if nll else np.zeros(0, dtype=np.float32)
