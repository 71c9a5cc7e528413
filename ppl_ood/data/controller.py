"""The random controller of the paper [V] and the chain of motions it drives.

A *motion* is one data point: the front-camera image at the motion's start, 16 steering actions
drawn i.i.d. uniform in [-1, 1] (times the steering limit of 30 deg), and 16 cumulative labels
``collided[t]`` (1 if the car has collided at or before step t). Motions are chained: the next
motion starts where the previous one ended, unless it crashed; then the car is put at a fresh
collision-free pose. So motions never overlap and every image is an image the car really saw.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ppl_ood.sim.car import HORIZON, IMAGE_SHAPE


def random_actions(rng: np.random.Generator, horizon: int = HORIZON) -> np.ndarray:
    """Draw one action sequence of the random controller.

    Args:
        rng: The generator (advanced by ``horizon`` uniforms).
        horizon: Number of steps.

    Returns:
        float64 (horizon,) i.i.d. uniform in [-1, 1] (normalised steering).
    """
    return rng.uniform(-1.0, 1.0, size=horizon)


def record_motions(
    world, n: int, rng: np.random.Generator, on_motion: Callable[[], None] | None = None
) -> dict[str, np.ndarray]:
    """Drive the random controller for ``n`` chained motions in ``world``.

    The order of draws from ``rng`` is fixed (start pose, then per motion: 16 actions, and a
    fresh pose after a crash), so the same ``rng`` state and world give the same motions. Each
    motion starts at its stored (float32) pose and uses its stored (float32) actions.

    Args:
        world: A :class:`ppl_ood.sim.world.World` (``sample_free_pose``, ``render``,
            ``rollout``).
        n: Number of motions (>= 0).
        rng: The generator of this chain.
        on_motion: Optional callback after each motion (progress).

    Returns:
        ``images`` uint8 (n, 36, 64, 3), ``actions`` float32 (n, 16), ``collided`` uint8
        (n, 16), ``pose`` float32 (n, 3) (the start pose of each motion), and what each motion
        hit first: ``hit_kind`` uint8 (n,) (codes of :data:`ppl_ood.data.storage.HIT_KINDS`),
        ``hit_index`` int16 (n,) (the object's index, -1 wall, -2 none), ``hit_step`` int8 (n,).
    """
    from ppl_ood.data.storage import HIT_KINDS

    code = {k: i for i, k in enumerate(HIT_KINDS)}
    images = np.zeros((n, *IMAGE_SHAPE), dtype=np.uint8)  # (n, 36, 64, 3)
    actions = np.zeros((n, HORIZON), dtype=np.float32)  # (n, 16)
    collided = np.zeros((n, HORIZON), dtype=np.uint8)  # (n, 16)
    poses = np.zeros((n, 3), dtype=np.float32)  # (n, 3)
    hit_kind = np.zeros(n, dtype=np.uint8)  # (n,) "none"
    hit_index = np.full(n, -2, dtype=np.int16)  # (n,)
    hit_step = np.full(n, -1, dtype=np.int8)  # (n,)
    pose = world.sample_free_pose(rng) if n > 0 else None
    for i in range(n):
        # float32 first: the render and the rollout see exactly the pose and actions stored,
        # so replaying a stored motion gives its stored image and labels
        pose = pose.astype(np.float32).astype(np.float64)  # (3,)
        act = random_actions(rng).astype(np.float32)  # (16,)
        images[i] = world.render(pose)
        res = world.rollout(pose, act)
        actions[i] = act
        collided[i] = res.collided
        poses[i] = pose
        hit_kind[i], hit_index[i], hit_step[i] = code[res.hit_kind], res.hit_index, res.crash_step
        pose = world.sample_free_pose(rng) if res.collided[-1] else np.asarray(res.end_pose)
        if on_motion is not None:
            on_motion()
    return {
        "images": images,
        "actions": actions,
        "collided": collided,
        "pose": poses,
        "hit_kind": hit_kind,
        "hit_index": hit_index,
        "hit_step": hit_step,
    }


def first_crash_step(collided: np.ndarray) -> np.ndarray:
    """Index of the first collided step of each motion, or -1 when it never collides.

    Args:
        collided: (N, 16) cumulative labels.

    Returns:
        int64 (N,).
    """
    collided = np.asarray(collided).astype(bool)  # (N, 16)
    first = np.argmax(collided, axis=1)
    return np.where(collided.any(axis=1), first, -1).astype(np.int64)
