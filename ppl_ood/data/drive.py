"""A closed-loop drive through a :class:`~ppl_ood.sim.world.World` (the paper's Fig. 5).

At each decision the car renders its front camera, draws ``candidates`` smoothed random plans,
rolls each out, keeps the plan whose first crash is latest and drives ONE control step of it
(receding horizon). The record (poses, images, plans, labels) is what a model later scores to
colour a top-down map of the drive by predicted uncertainty.

Smoothing: i.i.d. steering (the random controller) makes a jittery drive, so a candidate is one
steering ``c ~ U(-1, 1)`` held for the whole plan plus small i.i.d. noise
``STEER_NOISE * random_actions(rng)``, clipped to [-1, 1]: a near-constant-curvature arc.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ppl_ood.data.controller import random_actions
from ppl_ood.sim.car import HORIZON, IMAGE_SHAPE
from ppl_ood.sim.world import World

STEER_NOISE = 0.1
"""Half-width of the uniform per-step noise added to a candidate's constant steering."""


@dataclass(frozen=True)
class DriveRecord:
    """One closed-loop drive of ``T`` decisions.

    Attributes:
        poses: float64 (T, 3): ``(x, y, yaw)`` at each decision (float32-representable, so
            ``World.render(poses[t])`` gives ``images[t]`` and ``World.rollout(poses[t],
            plans[t])`` gives ``collided[t]``).
        images: uint8 (T, 36, 64, 3): the front camera image at each pose.
        plans: float32 (T, 16): the steering sequence chosen at each pose, in [-1, 1].
        collided: uint8 (T, 16): the cumulative labels of that plan from ``World.rollout``.
        resets: bool (T,): True where the car was put at a fresh free pose because the best plan
            of the previous decision crashed at step 0 or 1 (``resets[0]`` is False).
    """

    poses: np.ndarray
    images: np.ndarray
    plans: np.ndarray
    collided: np.ndarray
    resets: np.ndarray


def candidate_plans(rng: np.random.Generator, candidates: int) -> np.ndarray:
    """Draw smoothed random plans: a constant steering each, plus small noise.

    Args:
        rng: The generator (advanced by ``candidates * (1 + HORIZON)`` uniforms, in order).
        candidates: Number of plans.

    Returns:
        float32 (candidates, 16) in [-1, 1].
    """
    plans = np.empty((candidates, HORIZON), dtype=np.float32)  # (C, 16)
    for k in range(candidates):
        steer = rng.uniform(-1.0, 1.0)
        noise = STEER_NOISE * random_actions(rng)  # (16,)
        plans[k] = np.clip(steer + noise, -1.0, 1.0)
    return plans


def _crash_key(crash_step: int) -> int:
    """Sort key of a rollout: its first crash step, ``HORIZON`` when it never crashes."""
    return HORIZON if crash_step < 0 else crash_step


def drive(world: World, steps: int, seed: int = 0, candidates: int = 16) -> DriveRecord:
    """Drive ``steps`` receding-horizon decisions from a random free pose.

    The order of draws from ``np.random.default_rng(seed)`` is fixed (start pose, then per
    decision: the candidates, and a fresh pose after a crash), so a seed gives one record.

    Args:
        world: The :class:`~ppl_ood.sim.world.World` to drive in.
        steps: Number of decisions (>= 1).
        seed: Seed of the drive's generator.
        candidates: Plans drawn per decision (>= 1); the one whose first crash step is latest
            is kept (a free plan is best; ties go to the first drawn).

    Returns:
        The :class:`DriveRecord`.

    Raises:
        ValueError: If ``steps`` or ``candidates`` is below 1.
    """
    if steps < 1:
        raise ValueError(f"steps: expected an integer >= 1, got {steps!r}")
    if candidates < 1:
        raise ValueError(f"candidates: expected an integer >= 1, got {candidates!r}")
    rng = np.random.default_rng(seed)
    poses = np.zeros((steps, 3), dtype=np.float64)  # (T, 3)
    images = np.zeros((steps, *IMAGE_SHAPE), dtype=np.uint8)  # (T, 36, 64, 3)
    plans = np.zeros((steps, HORIZON), dtype=np.float32)  # (T, 16)
    collided = np.zeros((steps, HORIZON), dtype=np.uint8)  # (T, 16)
    resets = np.zeros(steps, dtype=bool)  # (T,)
    pose = world.sample_free_pose(rng)
    for t in range(steps):
        # float32 first, like record_motions: the stored pose reproduces image and labels
        pose = np.asarray(pose).astype(np.float32).astype(np.float64)  # (3,)
        images[t] = world.render(pose)
        cands = candidate_plans(rng, candidates)  # (C, 16)
        results = [world.rollout(pose, a) for a in cands]
        keys = [_crash_key(r.crash_step) for r in results]
        best = int(np.argmax(keys))  # the first of the latest crashes
        res = results[best]
        poses[t] = pose
        plans[t] = cands[best]
        collided[t] = res.collided
        if 0 <= res.crash_step <= 1:
            pose = world.sample_free_pose(rng)
            if t + 1 < steps:
                resets[t + 1] = True
        else:
            pose = res.poses[1]  # one control step along the chosen plan
    return DriveRecord(poses, images, plans, collided, resets)
