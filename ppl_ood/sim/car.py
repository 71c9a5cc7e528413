r"""The car: constants of the task and the kinematic bicycle model (docs/architecture.md).

The car drives at a fixed speed ``SPEED`` and is steered once per control step of ``DT`` seconds;
a motion is ``HORIZON`` steps. An action :math:`a \in [-1, 1]` is the steering angle
:math:`\delta = a \cdot` ``MAX_STEER_DEG`` (paper, section V-A).

Kinematic bicycle model about the rear-axle midpoint (the pose ``(x, y, yaw)`` is that point and
the heading), with wheelbase :math:`L`:

.. math::
    \dot x = v \cos\theta, \quad \dot y = v \sin\theta, \quad
    \dot\theta = \omega = v \tan(\delta) / L .

The steering is constant within a step, so each step is an exact circular arc and the pose at any
time :math:`t` into a step is closed form (:func:`substep_poses`):

.. math::
    \theta(t) = \theta_k + \omega t, \quad
    x(t) = x_k + v t \, \mathrm{sinc}(\omega t / 2) \cos(\theta_k + \omega t / 2)

and likewise for :math:`y` with :math:`\sin`. No numerical integration error accumulates.

**Substeps and tunnelling.** Collisions are checked at ``SUBSTEPS`` poses per step (the end of
each substep). The footprint is the union of ``FOOTPRINT_RADIUS`` discs centred at
``FOOTPRINT_OFFSETS`` along the heading. A disc centre moves at most
:math:`d = v \, \Delta t_{sub} \sqrt{1 + (x_{max}/R_{min})^2}` per substep, where
:math:`R_{min} = L / \tan(30^\circ)` is the smallest turning radius and :math:`x_{max}` the
largest disc offset: here :math:`d \le` ``MAX_SUBSTEP_TRAVEL`` = 0.055 m. Crossing an obstacle
whose thinnest extent is :math:`t` keeps a disc centre inside the obstacle grown by the disc
radius :math:`r` over a path of length at least :math:`t + 2r` (= 0.23 m for the thinnest
obstacle we allow, ``MIN_OBSTACLE_THICKNESS`` = 0.05 m), far more than :math:`d`, so no obstacle
can be tunnelled through at any angle. Only a graze can fall between two substeps: past a
corner, a contact shallower than the sagitta :math:`d^2 / (8 r)` (4.2 mm); along a flat face,
one shallower than the path's own sagitta :math:`d^2 / (8 R_{min})` (0.9 mm). The tests check
this against a 20x denser reference.
"""

from __future__ import annotations

import math

import numpy as np

from ppl_ood.task import (  # noqa: F401 (the task constants, re-exported for the simulator)
    CRASH_STEP_2S,
    DT,
    HORIZON,
    IMAGE_SHAPE,
    MAX_STEER_DEG,
    SPEED,
)

WHEELBASE = 0.25
"""Distance rear axle - front axle (m)."""
SUBSTEPS = 10
"""Collision-checked poses per control step (see the module docstring for the bound)."""
FOOTPRINT_RADIUS = 0.09
"""Radius of each footprint disc (m): car width 0.18 m."""
FOOTPRINT_OFFSETS = (0.03, 0.20)
"""Disc centres along the heading from the rear axle (m): the car spans -0.06 .. 0.29 m."""
CAR_HEIGHT = 0.12
"""Height of the car body (m); tabletops higher than this are driven under."""
CAMERA_OFFSET = 0.22
"""Camera position ahead of the rear axle (m)."""
CAMERA_HEIGHT = 0.15
"""Camera height above the floor (m)."""
CAMERA_PITCH_DEG = -8.0
"""Camera pitch (degrees, negative looks down)."""
CAMERA_VFOV_DEG = 60.0
"""Vertical field of view (degrees); the horizontal one is about 91 degrees at 64x36."""
CAMERA_NEAR = 0.02
"""Near clipping plane (m)."""
CAMERA_FAR = 30.0
"""Far clipping plane (m)."""
MIN_OBSTACLE_THICKNESS = 0.05
"""Smallest wall thickness / object extent the scenario validator accepts (m)."""

_R_MIN = WHEELBASE / math.tan(math.radians(MAX_STEER_DEG))
MAX_SUBSTEP_TRAVEL = SPEED * DT / SUBSTEPS * math.sqrt(1.0 + (max(FOOTPRINT_OFFSETS) / _R_MIN) ** 2)
"""Bound on how far any footprint disc centre moves in one substep (m)."""


def yaw_rates(actions: np.ndarray) -> np.ndarray:
    r"""Yaw rate for each action.

    Args:
        actions: Steering actions in [-1, 1], shape (..., H).

    Returns:
        :math:`\omega = v \tan(a \cdot 30^\circ) / L` in rad/s, same shape.
    """
    a = np.minimum(np.maximum(np.asarray(actions, dtype=np.float64), -1.0), 1.0)
    return np.tan(a * math.radians(MAX_STEER_DEG)) * (SPEED / WHEELBASE)


_T_SUB = DT * np.arange(1, SUBSTEPS + 1) / SUBSTEPS  # (S,) time into a step of each substep
_OFFSETS = np.asarray(FOOTPRINT_OFFSETS, dtype=np.float64)  # (D,)


def substep_states(
    pose: np.ndarray, actions: np.ndarray, substeps: int = SUBSTEPS
) -> tuple[np.ndarray, np.ndarray]:
    r"""Closed-form positions (as complex numbers) and headings at the end of every substep.

    Positions are :math:`z = x + i y`; within step :math:`k` (start :math:`z_k`, heading
    :math:`\theta_k`, yaw rate :math:`\omega_k`) the rear axle follows the exact arc
    :math:`z(t) = z_k + e^{i\theta_k} v t \, \mathrm{sinc}(\omega t / 2) e^{i \omega t / 2}`.

    Args:
        pose: Start pose ``(x, y, yaw)``, shape (3,).
        actions: Steering actions in [-1, 1], shape (H,).
        substeps: Poses per step (``SUBSTEPS``).

    Returns:
        ``(z, theta)``: complex128 (1 + H * substeps,) positions and float64 (1 + H * substeps,)
        headings: entry 0 is the start pose, entry ``1 + k * substeps + j`` the pose after
        ``j + 1`` substeps of step ``k``.
    """
    w = yaw_rates(actions)  # (H,)
    h = w.shape[0]
    t = _T_SUB if substeps == SUBSTEPS else DT * np.arange(1, substeps + 1) / substeps  # (S,)
    half = np.multiply.outer(0.5 * w, t)  # (H, S): half the heading change so far
    sinc = np.divide(np.sin(half), half, out=np.ones_like(half), where=half != 0.0)
    local = (SPEED * t) * sinc * np.exp(1j * half)  # (H, S) arc in the step's frame
    theta = np.empty(h * substeps + 1)  # (1 + H*S,) start heading, then every substep
    theta[0] = pose[2]
    np.add.accumulate(np.repeat(w * (DT / substeps), substeps), out=theta[1:])
    theta[1:] += pose[2]
    th_start = theta[0 : h * substeps : substeps]  # (H,) heading at each step's start
    rot = np.exp(1j * th_start)  # (H,)
    z_start = np.empty(h, dtype=np.complex128)  # (H,)
    z_start[0] = complex(pose[0], pose[1])
    np.add.accumulate(rot[:-1] * local[:-1, -1], out=z_start[1:])
    z_start[1:] += z_start[0]
    z = np.empty(h * substeps + 1, dtype=np.complex128)  # (1 + H*S,)
    z[0] = z_start[0]
    z[1:] = (z_start[:, None] + rot[:, None] * local).reshape(-1)
    return z, theta


def substep_poses(pose: np.ndarray, actions: np.ndarray, substeps: int = SUBSTEPS) -> np.ndarray:
    """Closed-form poses at the end of every substep of a motion (exact arcs).

    Args:
        pose: Start pose ``(x, y, yaw)``, shape (3,).
        actions: Steering actions in [-1, 1], shape (H,).
        substeps: Poses per step (``SUBSTEPS``).

    Returns:
        float64 array (H, substeps, 3): entry ``[k, j]`` is the pose after ``j + 1`` substeps of
        step ``k``; ``[k, -1]`` is the pose at the end of step ``k``.
    """
    z, theta = substep_states(np.asarray(pose, dtype=np.float64), actions, substeps)
    out = np.stack([z.real, z.imag, theta], axis=-1)[1:]  # (H * S, 3)
    return out.reshape(-1, substeps, 3)


def footprint_centres(poses: np.ndarray) -> np.ndarray:
    """Centres of the footprint discs for many poses.

    Args:
        poses: Poses ``(x, y, yaw)``, shape (..., 3).

    Returns:
        Disc centres, shape (..., D, 2) with D = len(FOOTPRINT_OFFSETS).
    """
    c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    x = poses[..., 0, None] + c[..., None] * _OFFSETS
    y = poses[..., 1, None] + s[..., None] * _OFFSETS
    return np.stack([x, y], axis=-1)


def footprint_centres_complex(z: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Disc centres from complex positions and headings.

    Args:
        z: complex positions, shape (...).
        theta: headings, shape (...).

    Returns:
        float64 (N, 2) centres, N = z.size * D, ordered pose-major (D consecutive rows per pose).
    """
    c = z[..., None] + np.exp(1j * theta)[..., None] * _OFFSETS  # (..., D)
    return c.reshape(-1).view(np.float64).reshape(-1, 2)


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
