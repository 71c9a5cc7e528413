"""Shared input checks for the models, their families and the posterior predictive.

Every public entry point that takes images or action sequences from a user calls these, so a
wrong shape, dtype, NaN or out-of-range value fails early with an error that names the argument,
says what was wrong and how to fix it.

The constants below mirror ``ppl_ood.sim.car`` (``IMAGE_SHAPE = (36, 64, 3)``, ``HORIZON = 16``)
in the channels-first layout the networks use. ``models/`` must not import the simulator, so they
are stated here once and a test checks that they agree with ``ppl_ood.sim.car``.
"""

from __future__ import annotations

import math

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


# ----------------------------------------------------------------------------- config sizes
# Every size a model config may ask for is bounded here, before any module is built: a config
# read back from a checkpoint or an experiment TOML (edited by hand, or resealed) cannot make
# ppl-ood allocate gigabytes before it is refused. Each bound is far above what the paper and the
# presets use (32 latents, filters 32/64/128, 5 members, 100 samples).

#: Largest VAE latent dimension.
MAX_LATENT_DIM = 1024
#: Largest filter count of a VAE convolution.
MAX_CHANNELS = 1024
#: Most members of an ensemble (``num_members`` of ``bootstrap``).
MAX_MEMBERS = 100
#: Most Monte Carlo / importance samples per call.
MAX_SAMPLES = 100_000
#: Most parameters of one VAE (200 MB of float32; the paper's VAE has about 1.1 million).
MAX_PARAMETERS = 50_000_000


def check_count(value: object, arg: str, lo: int = 1, hi: int | None = None) -> int:
    """Return ``value`` as an int in ``[lo, hi]`` (a size or a count of a model config).

    Raises:
        ValueError: Naming ``arg``, the value and the bounds.
    """
    ok = not isinstance(value, bool) and isinstance(value, int)
    if not ok or value < lo or (hi is not None and value > hi):
        what = "a positive integer" if lo == 1 else f"an integer >= {lo}"
        if hi is not None:
            what += f" (at most {hi:,})"
        raise ValueError(f"{arg}: must be {what}, got {value!r}")
    return int(value)


def check_number(
    value: object, arg: str, lo: float | None = None, hi: float | None = None, *,
    positive: bool = False,
) -> float:  # fmt: skip
    """Return ``value`` as a finite float (``> 0`` with ``positive``; in ``[lo, hi]`` if given).

    Raises:
        ValueError: Naming ``arg``, the value and what it must be.
    """
    ok = not isinstance(value, bool) and isinstance(value, int | float)
    if ok:
        v = float(value)
        ok = math.isfinite(v) and not (positive and v <= 0)
        ok = ok and (lo is None or v >= lo) and (hi is None or v <= hi)
    if not ok:
        need = "a finite number" + (" > 0" if positive else "")
        if lo is not None or hi is not None:
            need += f" in [{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]"
        raise ValueError(f"{arg}: must be {need}, got {value!r}")
    return float(value)


def vae_parameters(latent_dim: int, channels: tuple[int, int, int], out_channels: int) -> int:
    """The number of parameters of :class:`~ppl_ood.models.vae.VAE` (computed, nothing built).

    Args:
        latent_dim: Latents ``L``.
        channels: The three encoder filter counts (the decoder mirrors them).
        out_channels: The decoder's output channels (3, or 6 with a per-pixel scale).
    """
    c0 = IMAGE_CHW[0]
    c1, c2, c3 = channels
    flat = c3 * 5 * 8
    conv = lambda i, o: i * o * 25 + o  # noqa: E731 - a 5x5 (transposed) conv and its bias
    encoder = conv(c0, c1) + conv(c1, c2) + conv(c2, c3) + flat * 2 * latent_dim + 2 * latent_dim
    decoder = latent_dim * flat + flat + conv(c3, c2) + conv(c2, c1) + conv(c1, out_channels)
    return encoder + decoder + c0  # + the per-channel log-scale


def validate_vae_config(
    latent_dim: object, channels: object, kl_weight: object, init_log_scale: object
) -> None:
    """Bound the sizes of a VAE config and check its numbers, before any module is built.

    ``latent_dim`` in [1, :data:`MAX_LATENT_DIM`], three ``channels`` in [1, :data:`MAX_CHANNELS`],
    at most :data:`MAX_PARAMETERS` parameters, ``kl_weight`` finite and > 0, ``init_log_scale``
    finite.

    Raises:
        ValueError: Naming the key, the value and the bounds.
    """
    latent = check_count(latent_dim, "latent_dim", 1, MAX_LATENT_DIM)
    ok = isinstance(channels, list | tuple) and len(channels) == 3
    if not ok or not all(not isinstance(c, bool) and isinstance(c, int) for c in channels):
        ok = False
    if not ok or not all(1 <= c <= MAX_CHANNELS for c in channels):
        raise ValueError(
            f"channels: expected three positive filter counts (each at most {MAX_CHANNELS}), "
            f"got {channels!r}"
        )
    chans = tuple(int(c) for c in channels)
    check_number(kl_weight, "kl_weight", positive=True)
    check_number(init_log_scale, "init_log_scale", -20.0, 20.0)
    n = vae_parameters(latent, chans, 2 * IMAGE_CHW[0])
    if n > MAX_PARAMETERS:
        raise ValueError(
            f"latent_dim, channels: {latent} latents and filters {list(chans)} make a VAE of up "
            f"to {n:,} parameters, more than the {MAX_PARAMETERS:,} allowed; use fewer"
        )


def validate_num_samples(num_samples: int, arg: str = "num_samples") -> int:
    """Check a sample count in [1, :data:`MAX_SAMPLES`] and return it."""
    if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
        raise ValueError(f"{arg}: must be a positive integer, got {num_samples!r}")
    if num_samples > MAX_SAMPLES:
        raise ValueError(f"{arg}: must be at most {MAX_SAMPLES:,}, got {num_samples:,}")
    return num_samples
