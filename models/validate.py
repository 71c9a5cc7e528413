"""Shared input checks for the models, their families and the posterior predictive.

Every public entry point that takes images or action sequences from a user calls these, so a
wrong shape, dtype, NaN or out-of-range value fails early with an error that names the argument,
says what was wrong and how to fix it.

The constants below mirror ``ppl_ood.sim.car`` (``IMAGE_SHAPE = (36, 64, 3)``, ``HORIZON = 16``)
in the channels-first layout the networks use. ``models/`` must not import the simulator, so they
are stated here once and a test checks that they agree with ``ppl_ood.sim.car``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ppl_ood.task import HORIZON, IMAGE_CHW  # noqa: F401 (re-exported for the models)


def _require_tensor(x: object, arg: str) -> Tensor:
    if not isinstance(x, Tensor):
        raise ValueError(
            f"{arg}: expected a torch.Tensor, got {type(x).__name__}; convert it with "
            "torch.as_tensor(...)"
        )
    return x


def _per_step(x: object, arg: str, batch: int | None, horizon: int, what: str, noun: str) -> Tensor:
    """Check a float ``(B, horizon)`` tensor with one value per step (and its batch size)."""
    x = _require_tensor(x, arg)
    if not x.is_floating_point():
        raise ValueError(
            f"{arg}: expected a floating-point tensor, got dtype {x.dtype}; use {arg}.float()"
        )
    if x.dim() != 2 or x.shape[1] != horizon:
        raise ValueError(f"{arg}: expected shape (B, {horizon}) ({what}), got {tuple(x.shape)}")
    if batch is not None and x.shape[0] != batch:
        raise ValueError(
            f"{arg}: batch size {x.shape[0]} does not match the images' batch size {batch}; "
            f"pass one {noun} per image"
        )
    return x


def validate_images(images: Tensor, arg: str = "images", image_shape=IMAGE_CHW) -> Tensor:
    """Check a batch of images.

    Args:
        images: Float tensor ``(B, 3, 36, 64)`` with values in ``[0, 1]`` (channels first).
        arg: The argument's name, used in error messages.
        image_shape: The expected ``(C, H, W)``.

    Returns:
        ``images`` unchanged.

    Raises:
        ValueError: If it is not a floating-point tensor.
        ValueError: On a wrong shape, non-finite values or values outside ``[0, 1]``.
    """
    images = _require_tensor(images, arg)
    if not images.is_floating_point():
        raise ValueError(
            f"{arg}: expected a floating-point tensor in [0, 1], got dtype "
            f"{images.dtype}; for uint8 images use images.float() / 255"
        )
    if images.dim() != 4 or tuple(images.shape[1:]) != tuple(image_shape):
        raise ValueError(
            f"{arg}: expected shape (B, {', '.join(map(str, image_shape))}) "
            f"(batch, channels, height, width), got {tuple(images.shape)}; "
            "channels-last (B, H, W, C) images need .permute(0, 3, 1, 2)"
        )
    if images.numel() == 0:
        return images
    if not torch.isfinite(images).all():
        raise ValueError(f"{arg}: contains NaN or infinite values; clean the input")
    lo, hi = float(images.min()), float(images.max())
    if lo < 0.0 or hi > 1.0:
        raise ValueError(
            f"{arg}: values must lie in [0, 1], got range [{lo:.4g}, {hi:.4g}]; "
            "divide 8-bit images by 255"
        )
    return images


def validate_actions(
    actions: Tensor, batch: int | None = None, arg: str = "actions", horizon: int = HORIZON
) -> Tensor:
    """Check a batch of steering sequences.

    Args:
        actions: Float tensor ``(B, 16)`` of normalised steering in ``[-1, 1]``.
        batch: If given, the required batch size ``B`` (to match the images).
        arg: The argument's name, used in error messages.
        horizon: The required sequence length.

    Returns:
        ``actions`` unchanged.

    Raises:
        ValueError: If it is not a floating-point tensor.
        ValueError: On a wrong shape or length, a batch-size mismatch, non-finite values or
            values outside ``[-1, 1]``.
    """
    actions = _per_step(
        actions, arg, batch, horizon, "one steering value per step", "action sequence"
    )
    if actions.numel() == 0:
        return actions
    if not torch.isfinite(actions).all():
        raise ValueError(f"{arg}: contains NaN or infinite values; clean the input")
    lo, hi = float(actions.min()), float(actions.max())
    if lo < -1.0 or hi > 1.0:
        raise ValueError(
            f"{arg}: steering must be normalised to [-1, 1], got range "
            f"[{lo:.4g}, {hi:.4g}]; divide by the steering limit"
        )
    return actions


def validate_collided(
    collided: Tensor, batch: int | None = None, arg: str = "collided", horizon: int = HORIZON
) -> Tensor:
    """Check a batch of cumulative collision labels.

    Args:
        collided: Float tensor ``(B, 16)`` of 0/1 labels.
        batch: If given, the required batch size ``B``.
        arg: The argument's name, used in error messages.
        horizon: The required sequence length.

    Returns:
        ``collided`` unchanged.

    Raises:
        ValueError: If it is not a floating-point tensor.
        ValueError: On a wrong shape or values other than 0 and 1.
    """
    collided = _per_step(collided, arg, batch, horizon, "one 0/1 label per step", "label sequence")
    if collided.numel() and not ((collided == 0) | (collided == 1)).all():
        raise ValueError(f"{arg}: labels must be 0 or 1 (collided by step t); got other values")
    return collided


def validate_batch(
    images: Tensor, actions: Tensor | None = None, collided: Tensor | None = None
) -> None:
    """Check images and, when given, matching actions and labels (see the functions above)."""
    validate_images(images)
    b = images.shape[0]
    if actions is not None:
        validate_actions(actions, batch=b)
    if collided is not None:
        validate_collided(collided, batch=b)


def validate_num_samples(num_samples: int, arg: str = "num_samples") -> int:
    """Check a positive integer sample count and return it."""
    if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
        raise ValueError(f"{arg}: must be a positive integer, got {num_samples!r}")
    return num_samples
