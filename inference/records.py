"""The settings of an SVI training run and the record of what it did.

:class:`TrainConfig` is what a caller chooses (epochs, batch size, learning rate, patience, seed,
...); :class:`TrainRecord` is the same small record for every trained model (loss curves, the
epoch kept by early stopping, wall time, ensemble members). Both round-trip through JSON
(``to_dict`` / ``from_dict``) and are stored in every checkpoint's ``meta.json``.
"""

from __future__ import annotations

import dataclasses
import math
import operator
from dataclasses import dataclass, field

from ppl_ood.inference.device import is_device_name
from ppl_ood.inference.precision import resolve_precision


@dataclass
class TrainConfig:
    """Settings of one SVI training run.

    Attributes:
        epochs: Maximum number of passes over the training data.
        batch_size: Minibatch size ``B`` (the likelihood is scaled by ``N / B``).
        lr: Adam learning rate.
        patience: Stop after this many epochs without a better validation loss (``None``: never).
        seed: Seed of the minibatch order and of Pyro's sampling.
        num_particles: ELBO particles per step.
        val_samples: Posterior samples per validation prediction (stochastic families).
        val_batch_size: Batch size of the validation pass.
        nll_samples: VAE only: importance samples ``K`` of the validation NLL reported once
            training ends (:attr:`TrainRecord.val_nll`).
        pyro_validation: Keep Pyro's distribution checks on in the hot loop (slower).
        precision: ``"fp32"`` (default) or ``"bf16"``: the arithmetic of the training steps
            (:class:`~ppl_ood.inference.precision.Precision`; validation passes stay fp32).
        device: ``"cpu"`` (default), ``"cuda"`` (``"cuda:K"``) or ``"auto"``: where the model
            and the data are put for training (:mod:`ppl_ood.inference.device`); not part of
            a checkpoint's identity.
        progress: Show tqdm progress bars.

    Raises:
        ValueError: On a non-positive count, a non-positive or non-finite ``lr``, or a bad
            ``patience`` (the message names the field).
    """

    epochs: int = 20
    batch_size: int = 64
    lr: float = 1e-3
    patience: int | None = 5
    seed: int = 0
    num_particles: int = 1
    val_samples: int = 8
    val_batch_size: int = 512
    nll_samples: int = 16
    pyro_validation: bool = False
    precision: str = "fp32"
    device: str = "cpu"
    progress: bool = True

    def __post_init__(self) -> None:
        counts = ("epochs", "batch_size", "num_particles", "val_samples", "val_batch_size")
        for name in (*counts, "nll_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: must be a positive integer, got {v!r}")
        lr_ok = isinstance(self.lr, (int, float)) and not isinstance(self.lr, bool)
        if not (lr_ok and self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr: must be a positive number, got {self.lr!r}")
        p = self.patience
        if p is not None and (isinstance(p, bool) or not isinstance(p, int) or p < 1):
            raise ValueError(f"patience: must be a positive integer or None, got {p!r}")
        self.precision = resolve_precision(self.precision, training=True).value
        if not is_device_name(self.device):  # the whole name (cuda:abc is not one)
            raise ValueError(f"device: must be cpu, cuda, cuda:K or auto, got {self.device!r}")
        try:
            self.seed = operator.index(self.seed)  # int or numpy integer
        except TypeError:
            raise ValueError(f"seed: must be an integer, got {self.seed!r}") from None

    def to_dict(self) -> dict:
        """JSON-able dict."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        """Inverse of :meth:`to_dict` (unknown keys are an error)."""
        names = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(d) - names)
        if bad:
            raise ValueError(f"train config: unknown keys {bad}; valid keys are {sorted(names)}")
        return cls(**d)


@dataclass
class TrainRecord:
    """What happened in a training run (the same small record for every model).

    Attributes:
        kind: ``"vae"`` or ``"family:<name>"``.
        losses: Mean training loss per data point for each epoch (negative ELBO / N, nats).
        val_losses: Validation loss per epoch (VAE: negative ELBO per image; families: the
            predictive negative log-likelihood of the 16 labels per motion), nats.
        best_epoch: Epoch (0-based) whose weights were kept.
        best_val_loss: Its validation loss.
        stopped_early: Whether patience ran out before ``epochs``.
        epochs_run: Epochs completed.
        seconds: Wall time of training (summed over resumed runs).
        resumed_from: Epochs already done when this run resumed, else ``None``.
        num_train: Training set size ``N``; ``num_val``: validation set size.
        members: Records of the ensemble members (bootstrap only).
        val_nll: VAE only: mean importance-sampled NLL of the validation images with the kept
            weights (``TrainConfig.nll_samples`` samples), nats per image; else ``None``.
    """

    kind: str = ""
    losses: list[float] = field(default_factory=list)
    val_losses: list[float] = field(default_factory=list)
    best_epoch: int = -1
    best_val_loss: float = math.inf
    stopped_early: bool = False
    epochs_run: int = 0
    seconds: float = 0.0
    resumed_from: int | None = None
    num_train: int = 0
    num_val: int = 0
    members: list[dict] = field(default_factory=list)
    val_nll: float | None = None

    def to_dict(self) -> dict:
        """JSON-able dict (``inf`` becomes ``None``)."""
        d = dataclasses.asdict(self)
        if not math.isfinite(d["best_val_loss"]):
            d["best_val_loss"] = None
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainRecord:
        """Inverse of :meth:`to_dict` (keys this version does not know are dropped)."""
        d = dict(d)
        if d.get("best_val_loss") is None:
            d["best_val_loss"] = math.inf
        return cls(**{k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(cls)}})
