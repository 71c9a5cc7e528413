"""The World: labels against geometry, tunnelling, rendering, textures, cones, pybullet check."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ppl_ood.sim.car import (
    CAMERA_OFFSET,
    DT,
    FOOTPRINT_OFFSETS,
    FOOTPRINT_RADIUS,
    HORIZON,
    IMAGE_SHAPE,
    SPEED,
    substep_poses,
)
from ppl_ood.sim.scenarios import EnvSpec, get_env
from ppl_ood.sim.world import World, crash_rates

TEX = {
    "wall": {"kind": "plain", "colors": [[200, 50, 50]]},
    "floor": {"kind": "plain", "colors": [[120, 120, 120]]},
    "ceiling": {"kind": "plain", "colors": [[220, 220, 220]]},
}
FRONT = max(FOOTPRINT_OFFSETS) + FOOTPRINT_RADIUS  # front of the footprint ahead of the pose


def make_spec(walls, objects=(), spawn=None) -> EnvSpec:
    cfg = {"walls": list(walls), "objects": list(objects), "textures": TEX}
    if spawn is not None:
        cfg["spawn"] = spawn
    return EnvSpec.from_dict({"scenario": "unit", "name": "t", "index": 0, "config": cfg})


@pytest.fixture(scope="module")
def box_world():
    """A 6 m x 4 m room with 0.1 m walls (inner faces at x = 0.05 and x = 5.95)."""
    spec = make_spec([{"points": [[0, 0], [6, 0], [6, 4], [0, 4]], "closed": True}])
    with World(spec) as w:
        yield w


@pytest.mark.parametrize("x0", [0.5, 1.3, 2.0, 3.1, 4.4, 5.2])
def test_straight_at_wall_crash_step(box_world, x0):
    gap = 5.95 - (x0 + FRONT)  # distance the car drives before touching the wall
    expected = math.ceil(gap / (SPEED * DT)) - 1  # step whose end passes the contact point
    res = box_world.rollout(np.array([x0, 2.0, 0.0]), np.zeros(HORIZON))
    assert abs(res.crash_step - expected) <= 1
    assert res.crash_step == expected  # exact here: contact is never on a step boundary
    assert res.collided.dtype == np.uint8 and res.collided.shape == (HORIZON,)
    assert (res.collided[:expected] == 0).all() and (res.collided[expected:] == 1).all()
    # frozen at the last free substep, just short of the wall
    assert (res.poses[expected + 1 :] == res.poses[-1]).all()
    assert 0 < 5.95 - (res.poses[-1, 0] + FRONT) <= SPEED * DT / 10 + 1e-9
    np.testing.assert_array_equal(res.end_pose, res.poses[-1])


def test_free_motion_and_labels_monotone(box_world):
    res = box_world.rollout(np.array([3.0, 2.0, math.pi / 2]), np.ones(HORIZON))  # tight circle
    assert res.crash_step == -1 and not res.collided.any()
    assert res.poses.shape == (HORIZON + 1, 3) and res.poses.dtype == np.float64
    np.testing.assert_allclose(
        res.poses[1:, :2], substep_poses(res.poses[0], np.ones(16))[:, -1, :2]
    )
    rng = np.random.default_rng(0)
    for _ in range(300):
        r = box_world.rollout(box_world.sample_free_pose(rng), rng.uniform(-1, 1, HORIZON))
        assert (np.diff(r.collided.astype(int)) >= 0).all()
        if r.crash_step >= 0:
            assert r.collided[r.crash_step] == 1 and r.collided[: r.crash_step].sum() == 0
            assert (r.poses[r.crash_step + 1 :] == r.poses[-1]).all()
            assert not box_world.collides(r.poses[-1][None])[0]


def test_colliding_start_pose_is_all_ones(box_world):
    res = box_world.rollout(np.array([0.1, 2.0, 0.0]), np.zeros(HORIZON))
    assert res.crash_step == 0 and res.collided.all()


def test_bad_actions_shape(box_world):
    with pytest.raises(ValueError, match="actions"):
        box_world.rollout(np.zeros(3), np.zeros(5))


def test_no_tunnelling_thin_wall_shallow_angle():
    """A 5 cm wall crossed at 3 degrees is hit; random curvy motions match a dense reference."""
    thin = {"points": [[0.5, 1.0], [19.5, 1.0]], "thickness": 0.05}
    spec = make_spec(
        [{"points": [[0, -3], [20, -3], [20, 5], [0, 5]], "closed": True}, thin],
        spawn=[[0.5, -2.5, 19.5, 4.5]],
    )
    with World(spec) as w:
        res = w.rollout(np.array([1.0, 0.5, math.radians(3.0)]), np.zeros(HORIZON))
        assert res.crash_step >= 0
        assert res.poses[-1, 1] < 1.0  # stopped before crossing the wall
        rng = np.random.default_rng(1)
        fine = 200  # a multiple of SUBSTEPS: the coarse poses are a subset of the fine ones
        mismatches = 0
        for _ in range(300):
            pose = w.sample_free_pose(rng)
            act = rng.uniform(-1, 1, HORIZON)
            r = w.rollout(pose, act)
            ref = substep_poses(pose, act, fine)  # (H, fine, 3)
            hit = w.collides(ref.reshape(-1, 3)).reshape(HORIZON, fine).any(axis=1)
            ref_step = int(np.argmax(hit)) if hit.any() else -1
            if ref_step != r.crash_step:
                mismatches += 1
                # only a graze shallower than the substep sagitta may slip between substeps
                k = ref_step
                depth = -min(w.analytic_distance(q) for q in ref[k])
                assert depth < 0.005, (pose, act, depth)
        assert mismatches <= 3


def test_render_shape_dtype_determinism():
    spec = get_env("textures", "train_a")
    pose = np.array([3.0, 3.0, 0.4])
    with World(spec) as a, World(spec) as b:
        ia, ib = a.render(pose), b.render(pose)
        assert ia.shape == IMAGE_SHAPE and ia.dtype == np.uint8
        np.testing.assert_array_equal(ia, ib)
        np.testing.assert_array_equal(ia, a.render(pose))
        assert ia.std() > 5  # not a blank image
        p1 = a.sample_free_pose(np.random.default_rng(5))
        p2 = b.sample_free_pose(np.random.default_rng(5))
        np.testing.assert_array_equal(p1, p2)


def test_textures_differ_between_train_and_test():
    rng = np.random.default_rng(2)
    with World(get_env("textures", "train_a")) as wa, World(get_env("textures", "test")) as wt:
        poses = [wa.sample_free_pose(rng) for _ in range(8)]
        for q in poses:  # same geometry: a pose free in one is free in the other
            assert not wt.collides(q[None])[0]
        ma = np.stack([wa.render(q) for q in poses]).astype(float)
        mt = np.stack([wt.render(q) for q in poses]).astype(float)
    per_pixel = np.linalg.norm(ma - mt, axis=-1).mean()  # mean RGB distance
    assert per_pixel > 60, per_pixel


def _orange(img: np.ndarray) -> int:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return int(((r > 150) & (g > 0.2 * r) & (g < 0.6 * r) & (b < 0.25 * r)).sum())


def test_cones_visible_orange():
    spec = get_env("obstacles", "test_cones")
    cone = next(o for o in spec.config["objects"] if o["kind"] == "cone")
    cx, cy = cone["pose"][:2]
    with World(spec) as w, World(get_env("obstacles", "train")) as wtrain:
        # stand 1 m from the cone, facing it, along a free direction
        for ang in np.linspace(0, 2 * math.pi, 16, endpoint=False):
            pose = np.array(
                [
                    cx - (1.0 + CAMERA_OFFSET) * math.cos(ang),
                    cy - (1.0 + CAMERA_OFFSET) * math.sin(ang),
                    ang,
                ]
            )
            if not w.collides(pose[None], 0.05)[0]:
                break
        img = w.render(pose)
        n = _orange(img)
        assert n > 30, n
        cols = np.flatnonzero([_orange(img[:, j : j + 1]) for j in range(img.shape[1])])
        rows = np.flatnonzero([_orange(img[i : i + 1]) for i in range(img.shape[0])])
        band = img[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1].astype(int)
        white = (band.min(axis=-1) > 150) & (band.max(axis=-1) - band.min(axis=-1) < 25)
        assert white.sum() > 5  # the white bands
        assert _orange(wtrain.render(pose)) < n // 4


def test_pybullet_agreement():
    """Analytic 2-D distances against pybullet getClosestPoints on poses near obstacles."""
    with World(get_env("obstacles", "test_cones")) as w:
        rng = np.random.default_rng(3)
        x0, y0, x1, y1 = w.cfg["spawn"][0]
        das, dps = [], []
        while len(das) < 300:
            q = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(-math.pi, math.pi)])
            d = w.analytic_distance(q)
            if abs(d) < 0.15:  # near some obstacle: about half of them collide
                das.append(d)
                dps.append(w.pybullet_distance(q, 0.5))
        da, dp = np.array(das), np.array(dps)
        assert w.collides(np.zeros((0, 3))).shape == (0,)
    assert 0.2 < (da < 0).mean() < 0.8
    margin = np.abs(da) > 0.002  # poses within 2 mm of contact are not counted
    agreement = ((da < 0) == (dp < 0))[margin].mean()
    assert agreement == 1.0
    assert np.abs(da - dp).max() < 0.002


def test_close_removes_temp_files():
    w = World(get_env("obstacles", "test_cones"))
    tmp = w._tmp
    assert any(tmp.glob("*.png")) and any(tmp.glob("*.obj"))
    w.close()
    assert not tmp.exists()
    w.close()  # idempotent


def test_sample_free_pose_has_clearance():
    with World(get_env("obstacles", "train")) as w:
        rng = np.random.default_rng(4)
        for _ in range(50):
            q = w.sample_free_pose(rng)
            assert q.shape == (3,) and q.dtype == np.float64
            assert w.analytic_distance(q) >= w.clearance


def test_crash_rates_and_top_down():
    r = crash_rates(get_env("textures", "train_a"), motions=200, seed=0)
    assert 0.0 < r["crash_rate_2s"] <= r["crash_rate_4s"] < 1.0
    with pytest.raises(ValueError, match="motions"):
        crash_rates(get_env("textures", "train_a"), motions=0)
    with World(get_env("building", "train")) as w:
        img, ext = w.top_down(0.1, trajectories=[np.zeros((1, 3)) + 5])
        assert img.dtype == np.uint8 and img.ndim == 3 and ext[1] > ext[0]


def test_report_main(capsys):
    from ppl_ood.sim.report import main, motion_timing

    assert main(["--motions", "40", "--scenario", "building"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert [d["env"] for d in lines] == ["test", "train"]
    assert all(0 <= d["crash_rate_2s"] <= d["crash_rate_4s"] <= 1 for d in lines)
    t = motion_timing(get_env("textures", "train_a"), motions=20, rounds=1)
    assert t["render_ms"] > 0 and t["ratio"] > 0


# ----------------------------------------------------------------------------- crash attribution
def test_attribution_names_the_object_driven_at():
    """Drive straight at each of three objects: its kind and index come back; at the far wall:
    "wall"; along a free lane: "none"."""
    objects = [
        {"kind": "box", "pose": [3.0, 1.0, 0], "size": [0.4, 0.4, 0.5]},
        {"kind": "cone", "pose": [3.0, 2.0, 0]},
        {"kind": "cylinder", "pose": [3.0, 3.0, 0], "radius": 0.2, "height": 0.6},
    ]
    spec = make_spec([{"points": [[0, 0], [20, 0], [20, 4], [0, 4]], "closed": True}], objects)
    with World(spec) as w:
        for k, o in enumerate(objects):
            res = w.rollout(np.array([2.0, o["pose"][1], 0.0]), np.zeros(HORIZON))
            assert res.crash_step >= 0
            assert (res.hit_index, res.hit_kind) == (k, o["kind"])
        free = w.rollout(np.array([4.5, 1.5, 0.0]), np.zeros(HORIZON))  # 8 m of free floor
        assert (free.crash_step, free.hit_index, free.hit_kind) == (-1, -2, "none")
        res = w.rollout(np.array([12.5, 1.5, 0.0]), np.zeros(HORIZON))  # the wall at x = 20
        assert (res.hit_index, res.hit_kind) == (-1, "wall") and res.crash_step >= 0


def test_crash_rates_share_by_cause():
    spec = get_env("obstacles", "test_cones")
    r = crash_rates(spec, motions=300, seed=1)
    shares = r["crash_share_2s"]
    assert abs(sum(shares.values()) - 1.0) < 1e-9 and set(shares) <= {
        "wall", "box", "cylinder", "table", "shelf", "cone"
    }  # fmt: skip


# ----------------------------------------------------------------------------- the regime's tools
def test_report_scale_and_fresh_poses_and_scaled_spec(capsys):
    from ppl_ood.sim.report import main

    dense = get_env("textures_dense", "train_a")
    # the default textures plan is the dense one drawn 2.25 times larger
    assert dense.scaled(2.25).config == get_env("textures", "train_a").config
    assert main(["--motions", "300", "--scenario", "textures_dense", "--env", "train_a",
                 "--scale", "2.25", "--fresh-poses"]) == 0  # fmt: skip
    rec = json.loads(capsys.readouterr().out)
    assert (rec["scale"], rec["fresh_poses"]) == (2.25, True)
    fresh = crash_rates(dense.scaled(2.25), motions=300, seed=0, chained=False)
    assert rec["crash_rate_2s"] == round(fresh["crash_rate_2s"], 4)  # the report rounds
    with pytest.raises(SystemExit):
        main(["--scale", "0"])


def test_place_cones_stops_at_the_share_and_keeps_cones_apart():
    from ppl_ood.sim.report import CONE_GAP, place_cones, with_cones

    spec = get_env("obstacles_dense", "test_cones_sparse")
    out = place_cones(spec, target_share=0.15, motions=400, seed=0)
    assert out["cone_share_2s"] > 0.15 and out["cones"]
    again = crash_rates(with_cones(spec, out["cones"]), 400, 0)
    assert again["crash_share_2s"]["cone"] == pytest.approx(out["cone_share_2s"])
    xy = np.array([c[:2] for c in out["cones"]])
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy)) * 99
    assert d.min() >= CONE_GAP - 1e-9  # each cone's cell is >= 1 m from the cones before it
    with pytest.raises(ValueError, match="target_share"):
        place_cones(spec, target_share=1.5)
