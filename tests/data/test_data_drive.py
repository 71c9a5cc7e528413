"""The closed-loop drive: record contract, determinism, one step per decision, plan choice."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ppl_ood.data.controller import first_crash_step, random_actions
from ppl_ood.data.drive import DriveRecord, candidate_plans, drive
from ppl_ood.sim.car import DT, HORIZON, IMAGE_SHAPE, MAX_STEER_DEG, SPEED, WHEELBASE
from ppl_ood.sim.scenarios import get_env
from ppl_ood.sim.world import RolloutResult, World

STEPS = 20
STEP = SPEED * DT  # 0.5 m of arc per control step
_R_MIN = WHEELBASE / math.tan(math.radians(MAX_STEER_DEG))
MIN_CHORD = 2 * _R_MIN * math.sin(STEP / (2 * _R_MIN))  # chord of a full-lock step (~0.47 m)


@pytest.fixture(scope="module")
def world():
    with World(get_env("obstacles", "train")) as w:
        yield w


@pytest.fixture(scope="module")
def record(world):
    return drive(world, STEPS, seed=3)


def test_shapes_and_dtypes(record):
    assert isinstance(record, DriveRecord)
    assert record.poses.shape == (STEPS, 3) and record.poses.dtype == np.float64
    assert record.images.shape == (STEPS, *IMAGE_SHAPE) and record.images.dtype == np.uint8
    assert record.plans.shape == (STEPS, HORIZON) and record.plans.dtype == np.float32
    assert record.collided.shape == (STEPS, HORIZON) and record.collided.dtype == np.uint8
    assert record.resets.shape == (STEPS,) and record.resets.dtype == bool
    assert np.abs(record.plans).max() <= 1.0 and not record.resets[0]
    assert set(np.unique(record.collided)) <= {0, 1}
    assert record.images.std() > 0  # a real image, not a blank buffer
    # float32-representable poses reproduce the stored images and labels
    np.testing.assert_array_equal(record.poses.astype(np.float32), record.poses)


def test_stored_poses_replay(world, record):
    for t in (0, STEPS // 2, STEPS - 1):
        np.testing.assert_array_equal(world.render(record.poses[t]), record.images[t])
        res = world.rollout(record.poses[t], record.plans[t])
        np.testing.assert_array_equal(res.collided, record.collided[t])


def test_same_seed_same_record(world, record):
    again = drive(world, STEPS, seed=3)
    for name in ("poses", "images", "plans", "collided", "resets"):
        np.testing.assert_array_equal(getattr(again, name), getattr(record, name), err_msg=name)
    other = drive(world, 2, seed=4)
    assert not np.array_equal(other.poses[0], record.poses[0])


def test_consecutive_poses_one_control_step_apart(world, record):
    d = np.linalg.norm(np.diff(record.poses[:, :2], axis=0), axis=1)  # (T - 1,)
    moved = ~record.resets[1:]
    assert moved.sum() >= STEPS // 2
    assert (d[moved] <= STEP + 1e-5).all() and (d[moved] >= MIN_CHORD - 1e-5).all()
    # the next pose is the chosen plan's pose after one step (up to the float32 rounding)
    for t in np.flatnonzero(moved):
        nxt = world.rollout(record.poses[t], record.plans[t]).poses[1]
        np.testing.assert_allclose(record.poses[t + 1], nxt, atol=1e-5)


def test_chosen_plan_crashes_later_than_random(world, record):
    rng = np.random.default_rng(123)
    key = np.where((f := first_crash_step(record.collided)) < 0, HORIZON, f)  # (T,)
    rand = []
    for pose in record.poses:
        for a in (random_actions(rng), candidate_plans(rng, 1)[0]):
            c = world.rollout(pose, a.astype(np.float32)).crash_step
            rand.append(HORIZON if c < 0 else c)
    assert key.mean() >= np.mean(rand)


class _CrashWorld:
    """A stub world whose every motion crashes at step 0 (exercises the resets)."""

    def __init__(self) -> None:
        self.draws = 0

    def sample_free_pose(self, rng):
        self.draws += 1
        return rng.uniform(0.0, 5.0, size=3)

    def render(self, pose):
        return np.zeros(IMAGE_SHAPE, dtype=np.uint8)

    def rollout(self, pose, actions):
        poses = np.repeat(np.asarray(pose, dtype=np.float64)[None], HORIZON + 1, axis=0)
        return RolloutResult(np.ones(HORIZON, np.uint8), poses, poses[-1].copy(), 0)


def test_crash_resets_to_fresh_pose():
    w = _CrashWorld()
    rec = drive(w, 5, seed=0, candidates=3)
    assert rec.resets.tolist() == [False, True, True, True, True]
    assert w.draws == 1 + 5  # the start, then a fresh pose after every decision
    assert len({tuple(p) for p in rec.poses}) == 5
    assert (rec.collided == 1).all()


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [({"steps": 0}, "steps"), ({"steps": 3, "candidates": 0}, "candidates")],
)
def test_bad_arguments_raise(kwargs, name):
    with pytest.raises(ValueError, match=f"^{name}:"):
        drive(_CrashWorld(), **kwargs)
