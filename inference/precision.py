"""Numerical precision of training and prediction: fp32, or bf16 autocast.

:class:`Precision` names the choice (``--precision`` on ``train``, ``predict`` and
``reproduce``; ``precision`` in an experiment's TOML). Under ``bf16`` the matrix products and
convolutions of the forward and backward passes run in bfloat16 through
``torch.autocast(device, dtype=torch.bfloat16)``; the weights, the optimiser state, the losses
and every validation pass stay in fp32 (so early stopping compares like with like), and outputs
are returned as fp32. Measured on this project's CPU (AMX-BF16, one thread, batch 64): a VAE SVI
step 1.82x faster, the families 1.04-1.08x, the ELBO of one step within 1.3e-4 relative
(``scripts/bench_models.py --part svi``); whole runs are compared in ``docs/models.md``.
"""

from __future__ import annotations

import contextlib
from enum import Enum

from ppl_ood.config import choose


class Precision(str, Enum):
    """Arithmetic of the forward and backward passes."""

    FP32 = "fp32"
    """Default: float32 everywhere (bit-for-bit reproducible on one machine)."""

    BF16 = "bf16"
    """``torch.autocast`` with bfloat16: faster convolutions and matmuls where the CPU has
    bf16 units (AMX, AVX512-BF16) or on a GPU; parameters and losses stay fp32."""


def precision_of(value: str | Precision, arg: str = "precision") -> Precision:
    """``value`` as a :class:`Precision`; an unknown name lists the valid ones."""
    return choose(Precision, value, arg)


def autocast(precision: str | Precision, device_type: str = "cpu"):
    """The context that runs a pass in ``precision`` (a no-op for fp32)."""
    if precision_of(precision) is Precision.FP32:
        return contextlib.nullcontext()
    import torch

    return torch.autocast(device_type, dtype=torch.bfloat16)
