"""Numerical precision of training and prediction: fp32, or bf16 autocast.

:class:`Precision` names the choice (``--precision`` on ``train``, ``predict`` and
``reproduce``; ``precision`` in an experiment's TOML). Under ``bf16`` the matrix products and
convolutions of the forward and backward passes run in bfloat16 through
``torch.autocast(device, dtype=torch.bfloat16)``; the weights, the optimiser state, the losses
and every validation pass stay in fp32 (so early stopping compares like with like), and outputs
are returned as fp32. Measured on this project's CPU (AMX-BF16, one thread, batch 64): a VAE SVI
step 1.82x faster, the families 1.04-1.08x, the ELBO of one step within 1.3e-4 relative
(``scripts/bench_models.py --part svi``); whole runs are compared in ``docs/models.md``.

``auto`` is bf16 only where the hardware does bf16 arithmetic natively (a CPU with AMX-BF16 or
AVX512-BF16, :func:`native_bf16`; a CUDA GPU that supports it) and fp32 elsewhere, so that no
machine gets slower: on a CPU without those units bf16 is emulated and several times slower
than fp32. Training under ``auto`` is fp32 everywhere (a whole VAE training run under bf16
diverged; docs/models.md). :func:`resolve_precision` turns ``auto`` into what it means here;
every record stores that, never ``auto``.
"""

from __future__ import annotations

import contextlib
import functools
from enum import Enum
from pathlib import Path

from ppl_ood.config import choose


class Precision(str, Enum):
    """Arithmetic of the forward and backward passes."""

    FP32 = "fp32"
    """Default: float32 everywhere (bit-for-bit reproducible on one machine)."""

    BF16 = "bf16"
    """``torch.autocast`` with bfloat16: faster convolutions and matmuls where the CPU has
    bf16 units (AMX, AVX512-BF16) or on a GPU; parameters and losses stay fp32."""

    AUTO = "auto"
    """bf16 prediction where the hardware has native bf16 (:func:`native_bf16`), else fp32;
    training fp32 (:func:`resolve_precision`)."""


#: CPU flags (``/proc/cpuinfo``) of native bf16 arithmetic.
BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags from ``/proc/cpuinfo`` (empty where there is no such file)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags") and ":" in line:
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or the platform's processor string."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and ":" in line:
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_record() -> dict:
    """What a result's numerics depend on besides the code: the CPU, its bf16 units, torch.

    Floating-point results are byte-identical run to run on one kind of CPU, not across kinds
    (an AMX Intel and an AVX2 AMD order their sums differently), so every run folder and
    results page names the machine it ran on.
    """
    import os

    import torch

    flags = cpu_flags()
    return {
        "cpu": cpu_name(),
        "cpus": os.cpu_count(),
        "amx_bf16": "amx_bf16" in flags,
        "avx512_bf16": "avx512_bf16" in flags,
        "avx2": "avx2" in flags,
        # the kernels torch dispatches to (ATEN_CPU_CAPABILITY lowers it) and the oneDNN build
        "isa": torch.backends.cpu.get_cpu_capability(),
        "torch": torch.__version__,
        "mkldnn": bool(torch.backends.mkldnn.is_available()),
        "onednn": onednn_version(),
        "threads": torch.get_num_threads(),
    }


def onednn_version() -> str | None:
    """The oneDNN (MKL-DNN) version torch was built with, e.g. ``"3.12.0"`` (None if absent)."""
    import re

    import torch

    found = re.search(r"MKL-DNN v(\d+(?:\.\d+)*)", torch.__config__.show())
    return found.group(1) if found else None


def numerics_key(record: dict | None = None) -> tuple:
    """What makes two machines' floating-point results byte-identical: CPU, kernels, builds.

    Two records with equal keys ran the same code paths (the same CPU model, the same torch
    dispatch and oneDNN build, the same thread count); results differ across keys.
    """
    r = machine_record() if record is None else record
    return tuple(r.get(k) for k in ("cpu", "isa", "torch", "onednn", "threads"))


def native_bf16(device_type: str = "cpu") -> bool:
    """Whether ``device_type`` does bf16 arithmetic natively (not emulated).

    On the CPU: AMX-BF16 or AVX512-BF16 among the flags (:data:`BF16_FLAGS`). On CUDA:
    ``torch.cuda.is_bf16_supported()``.
    """
    if device_type == "cuda":
        import torch

        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    return any(f in cpu_flags() for f in BF16_FLAGS)


def resolve_precision(
    value: str | Precision, arg: str = "precision", device_type: str = "cpu",
    training: bool = False,
) -> Precision:  # fmt: skip
    """``value`` as FP32 or BF16: ``auto`` becomes what it means on this hardware.

    Args:
        value: ``fp32``, ``bf16`` or ``auto``.
        arg: The argument's name for the error message.
        device_type: ``cpu`` or ``cuda``.
        training: ``auto`` is fp32 for training (bf16 training is not proven; module doc).
    """
    p = precision_of(value, arg)
    if p is not Precision.AUTO:
        return p
    if training:
        return Precision.FP32
    return Precision.BF16 if native_bf16(device_type) else Precision.FP32


def precision_of(value: str | Precision, arg: str = "precision") -> Precision:
    """``value`` as a :class:`Precision`; an unknown name lists the valid ones."""
    return choose(Precision, value, arg)


def autocast(precision: str | Precision, device_type: str = "cpu"):
    """The context that runs a pass in ``precision`` (a no-op for fp32; ``auto`` resolved)."""
    if resolve_precision(precision, device_type=device_type) is Precision.FP32:
        return contextlib.nullcontext()
    import torch

    return torch.autocast(device_type, dtype=torch.bfloat16)
