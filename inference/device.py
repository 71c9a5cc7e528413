"""Where the networks run: ``cpu``, ``cuda`` or ``auto`` (``--device``).

Training (:class:`~ppl_ood.inference.records.TrainConfig` ``device``) moves the model and its
data to the device before the first step; prediction moves the models and each batch, and
brings the results back to the CPU. Checkpoints always hold CPU tensors, so a model trained on
one device loads on any other. Every tensor of a family follows ``.to()`` (the weight prior
included). The device is not part of a checkpoint's identity; it changes the random streams
(CUDA has its own generator), so results on CUDA equal those on the CPU only in distribution,
and a resumed CUDA run continues the CPU stream only.
"""

from __future__ import annotations

import re

import torch

#: The values of ``--device``.
DEVICES = ("cpu", "cuda", "auto")


#: A device name: one of :data:`DEVICES`, or ``cuda:K`` with ``K`` a GPU index (digits only).
_NAME = re.compile(r"(cpu|cuda|auto|cuda:[0-9]{1,4})")


def is_device_name(name: object) -> bool:
    """Whether ``name`` is a whole device name: ``cpu``, ``cuda``, ``cuda:K`` or ``auto``."""
    return isinstance(name, str) and _NAME.fullmatch(name) is not None


def check_device_name(name: object, arg: str = "--device") -> str:
    """Return ``name`` if it names a device (``cpu``, ``cuda``, ``cuda:K``, ``auto``), else raise.

    The whole name is checked (``cuda:abc`` or ``cuda:-1`` is not one), so a bad name is refused
    before any work, also where the device is another machine's (a Ray cluster). Only the name:
    whether the device is here is :func:`resolve_device`'s question.
    """
    if not is_device_name(name):
        raise ValueError(
            f"{arg}: must be one of {list(DEVICES)} or cuda:K (K a GPU index: 0, 1, ...), "
            f"got {name!r}"
        )
    return name


def resolve_device(name: str | torch.device = "cpu", arg: str = "--device") -> torch.device:
    """The :class:`torch.device` of ``name``: ``cpu``, ``cuda`` (``cuda:K``) or ``auto``.

    ``auto`` is CUDA when it is available, else the CPU.

    Raises:
        ValueError: Naming ``arg``, for another name or for CUDA where none is available.
    """
    if isinstance(name, torch.device):
        name = str(name)
    check_device_name(name, arg)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(
            f"{arg}: {name} is not available here (torch.cuda.is_available() is False: no GPU, "
            f"or a CPU build of torch); pass {arg} cpu or {arg} auto"
        )
    device = torch.device(name)
    count = torch.cuda.device_count() if device.type == "cuda" else 0
    if device.index is not None and device.index >= count:
        raise ValueError(
            f"{arg}: {name} is not here (this machine has {count} GPU(s): cuda:0 to "
            f"cuda:{count - 1}); pass {arg} cuda or {arg} cuda:K with K < {count}"
        )
    return device


def to_device(device: torch.device, *tensors: torch.Tensor | None) -> tuple:
    """``tensors`` moved to ``device`` (``None`` stays ``None``)."""
    return tuple(None if t is None else t.to(device) for t in tensors)


def rng_devices(*tensors: torch.Tensor) -> list[torch.device]:
    """The CUDA devices of ``tensors``, for ``torch.random.fork_rng(devices=...)``.

    A seeded validation pass then restores the CUDA generator too, not only the CPU one.
    """
    return sorted({t.device for t in tensors if t.device.type == "cuda"}, key=str)
