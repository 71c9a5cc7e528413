"""Fixtures of the data tests: synthetic motions arrays in the stored layout."""

from __future__ import annotations

import numpy as np
import pytest


def _motion_arrays(n: int = 10, env: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    """Random arrays that follow the data contract: cumulative labels, actions in [-1, 1]."""
    rng = np.random.default_rng(seed)
    crash = rng.integers(0, 20, size=n)  # first collided step; >= 16: no crash
    return {
        "images": rng.integers(0, 256, size=(n, 36, 64, 3), dtype=np.uint8),
        "actions": rng.uniform(-1, 1, size=(n, 16)).astype(np.float32),
        "collided": (np.arange(16)[None, :] >= crash[:, None]).astype(np.uint8),
        "pose": rng.normal(size=(n, 3)).astype(np.float32),
        "env": np.full(n, env, dtype=np.int64),
        # attribution: every crash hit a wall (code 1, index -1) at its first collided step
        "hit_kind": np.where(crash < 16, 1, 0).astype(np.uint8),
        "hit_index": np.where(crash < 16, -1, -2).astype(np.int16),
        "hit_step": np.where(crash < 16, crash, -1).astype(np.int8),
    }


@pytest.fixture
def motion_arrays():
    """``motion_arrays(n=10, env=2, seed=0)`` -> name -> array, the same for the same args."""
    return _motion_arrays
