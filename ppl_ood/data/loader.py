"""Load motions files as torch tensors for training and evaluation.

This is the only module of :mod:`ppl_ood.data` that imports torch (generation workers stay
light). Images become float32 in [0, 1], channels first: uint8 (N, 36, 64, 3) -> (N, 3, 36, 64).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ppl_ood.data.storage import (
    ROW_BYTES,
    DataFileError,
    check_memory,
    check_values,
    num_motions,
    read_motions,
)
from ppl_ood.sim.car import HORIZON, IMAGE_SHAPE


@dataclass
class Motions:
    """A set of motions as tensors.

    Attributes:
        images: float32 (N, 3, 36, 64) in [0, 1], channels first.
        actions: float32 (N, 16), normalised steering in [-1, 1].
        collided: float32 (N, 16), cumulative labels in {0, 1}.
        env: int64 (N,), the environment index of each motion in its scenario.
    """

    images: torch.Tensor
    actions: torch.Tensor
    collided: torch.Tensor
    env: torch.Tensor

    def __post_init__(self) -> None:
        n = self.images.shape[0]
        h, w, c = IMAGE_SHAPE
        expected = {
            "images": (n, c, h, w),
            "actions": (n, HORIZON),
            "collided": (n, HORIZON),
            "env": (n,),
        }
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValueError(f"Motions.{name}: shape {got}, expected {shape}")

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @classmethod
    def from_arrays(
        cls,
        images: np.ndarray | torch.Tensor,
        actions: np.ndarray | torch.Tensor,
        collided: np.ndarray | torch.Tensor,
        env: np.ndarray | torch.Tensor | None = None,
    ) -> Motions:
        """Build motions from stored-layout arrays (for synthetic data and tests).

        Args:
            images: uint8 (N, 36, 64, 3), height-width-channel.
            actions: (N, 16) in [-1, 1].
            collided: (N, 16) in {0, 1}.
            env: (N,) integers; zeros when omitted.

        Returns:
            The :class:`Motions`, images as float32 (N, 3, 36, 64) in [0, 1].

        Raises:
            ValueError: If ``images`` is not uint8 (N, 36, 64, 3), the shapes differ, an action
                is outside [-1, 1] or not finite, or labels are not cumulative 0/1.
        """
        images = torch.as_tensor(np.asarray(images))
        if images.dtype != torch.uint8 or tuple(images.shape[1:]) != tuple(IMAGE_SHAPE):
            raise ValueError(
                f"images: expected uint8 (N, {', '.join(map(str, IMAGE_SHAPE))}) "
                f"(height, width, channel), got {images.dtype} {tuple(images.shape)}; "
                "convert with np.asarray(x, dtype=np.uint8)"
            )
        n = images.shape[0]
        for name, value in (("actions", actions), ("collided", collided)):
            shape = tuple(np.shape(value))
            if shape != (n, HORIZON):
                raise ValueError(
                    f"{name}: expected shape (N, {HORIZON}) with N = {n} (the images), got {shape}"
                )
        actions, collided = np.asarray(actions), np.asarray(collided)
        check_values(actions, collided, "from_arrays", fix="pass actions in [-1, 1] and "
                     "cumulative 0/1 labels (once 1, always 1)")  # fmt: skip
        x = images.permute(0, 3, 1, 2).to(torch.float32).div_(255.0).contiguous()  # (N, 3, 36, 64)
        a = torch.as_tensor(actions, dtype=torch.float32)  # (N, 16)
        y = torch.as_tensor(collided, dtype=torch.float32)  # (N, 16)
        if env is None:
            e = torch.zeros(n, dtype=torch.int64)
        else:
            e = torch.as_tensor(np.asarray(env), dtype=torch.int64)  # (N,)
        return cls(images=x, actions=a, collided=y, env=e)

    def subset(self, idx: Sequence[int] | np.ndarray | torch.Tensor) -> Motions:
        """Return the motions at the given indices or boolean mask (a copy).

        Args:
            idx: (K,) integer indices, or an (N,) boolean mask.

        Returns:
            :class:`Motions` of length K (the mask's number of ``True``).
        """
        idx = np.asarray(idx.cpu() if isinstance(idx, torch.Tensor) else idx)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        idx = torch.as_tensor(idx, dtype=torch.int64)
        return Motions(
            images=self.images[idx],
            actions=self.actions[idx],
            collided=self.collided[idx],
            env=self.env[idx],
        )

    def split(self, val_fraction: float = 0.1, seed: int = 0) -> tuple[Motions, Motions]:
        """Split into training and validation motions by a seeded random permutation.

        Args:
            val_fraction: Fraction of motions for validation, in [0, 1); rounded to the
                nearest count, and at least 1 when positive and there are at least 2 motions.
            seed: Seed of the permutation (numpy ``default_rng``); the same seed and N give the
                same split.

        Returns:
            ``(train, val)``.

        Raises:
            ValueError: If ``val_fraction`` is outside [0, 1).
        """
        train_idx, val_idx = split_indices(len(self), val_fraction, seed)
        return self.subset(train_idx), self.subset(val_idx)


def split_indices(
    n: int, val_fraction: float = 0.1, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """The indices of :meth:`Motions.split` for N motions, without loading them.

    Args:
        n: Number of motions.
        val_fraction: As :meth:`Motions.split`.
        seed: As :meth:`Motions.split`.

    Returns:
        ``(train_idx, val_idx)``, sorted int64 arrays that partition ``range(n)``.

    Raises:
        ValueError: If ``val_fraction`` is outside [0, 1).
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction: must be in [0, 1), got {val_fraction!r}; use e.g. 0.1")
    n_val = int(round(n * val_fraction))
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def _as_paths(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    if isinstance(paths, (str, Path)):
        return [Path(paths)]
    out = [Path(p) for p in paths]
    if not out:
        raise ValueError("paths: no motions files given; pass one or more DIR/<scenario>/<env>.h5")
    return out


def load_motions(paths: str | Path | Sequence[str | Path]) -> Motions:
    """Load one or several motions files (concatenated in the given order).

    Args:
        paths: A ``.h5`` file written by ``ppl-ood generate`` or a list of them.

    Returns:
        The :class:`Motions`; ``env`` keeps each file's environment index.

    Raises:
        FileNotFoundError: If a file does not exist.
        DataFileError: If a file is truncated or corrupt, has another ``schema_version``, or
            breaks the data contract (the message names the file and the fix).
    """
    files = _as_paths(paths)
    # each file fits on its own (read_motions checks it); together they must too
    total = sum(num_motions(p) for p in files) * ROW_BYTES
    check_memory(total, ", ".join(map(str, files)), f"together their {len(files)} files")
    parts = [read_motions(p) for p in files]
    if not parts:  # pragma: no cover - _as_paths guarantees one
        raise DataFileError("no motions")
    return Motions.from_arrays(
        np.concatenate([p.images for p in parts]),
        np.concatenate([p.actions for p in parts]),
        np.concatenate([p.collided for p in parts]),
        np.concatenate([p.env for p in parts]),
    )
