"""Crash rates and per-motion timing of every environment (``python -m ppl_ood.sim.report``).

The random controller must give a workable dataset (issue 2): per environment this prints the
fraction of motions that crash within 2 s (``collided[CRASH_STEP_2S]``) and within 4 s
(``collided[-1]``), measured by :func:`ppl_ood.sim.world.crash_rates`, and optionally the cost of
one whole motion (free pose when needed, one render, the rollout) against a bare render.

Example (``--scenario``, ``--env`` and ``--scenarios-dir DIR`` choose environments; a user's
own scenario files are measured the same way)::

    python -m ppl_ood.sim.report --motions 10000 --seed 0 --timing 1000

``--scale S`` measures the environments with their plans drawn ``S`` times larger, and
``--fresh-poses`` with a fresh pose for every motion instead of chained motions: how the scale
of each built-in scenario was chosen from its ``*_dense`` plan (docs/data.md)::

    python -m ppl_ood.sim.report --scenario textures_dense --env train_a --scale 2.25

``--place-cones SHARE`` instead prints the cone layout that :func:`place_cones` chooses for one
environment from the random controller's statistics alone (how ``obstacles/test_cones`` was
made)::

    python -m ppl_ood.sim.report --scenario obstacles --env test_cones --place-cones 0.3
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from ppl_ood.config import unknown_name
from ppl_ood.sim.car import CRASH_STEP_2S, HORIZON
from ppl_ood.sim.scenarios import EnvSpec, get_env, list_scenarios
from ppl_ood.sim.world import World, crash_rates

#: Side of the floor cells that :func:`place_cones` counts (m).
CONE_CELL = 0.5
#: Least distance from a placed cone's cell centre to every obstacle (m), so the car can pass.
CONE_GAP = 1.0


def with_cones(spec: EnvSpec, cones: list[list[float]]) -> EnvSpec:
    """``spec`` with its traffic cones replaced by cones at ``cones`` (``[x, y, yaw_deg]``)."""
    d = spec.to_dict()
    d["config"]["objects"] = [o for o in d["config"]["objects"] if o["kind"] != "cone"] + [
        {"kind": "cone", "pose": c} for c in cones
    ]
    return EnvSpec.from_dict(d)


def place_cones(
    spec: EnvSpec,
    target_share: float = 0.3,
    max_cones: int = 60,
    motions: int = 3000,
    seed: int = 0,
) -> dict:
    """Cones where the random controller drives, until they cause ``target_share`` of crashes.

    Starting from ``spec`` without its cones, one cone at a time goes on the free
    :data:`CONE_CELL` cell (centre at least :data:`CONE_GAP` from every obstacle, cones
    included) that the controller's motions crossed most within 2 s (the poses of steps
    0..``CRASH_STEP_2S`` of ``motions`` chained motions, counted again after each cone), with a
    seeded random yaw; it stops once cones cause more than ``target_share`` of the 2-s crashes
    (:func:`crash_rates`, same motions and seed). Only the controller's data decide: no model
    is involved.

    Args:
        spec: The environment; its other objects stay, its cones are replaced.
        target_share: Stop when the cones' share of 2-s crashes exceeds this.
        max_cones: Give up after this many cones.
        motions: Motions per count and per crash-rate measurement.
        seed: Seed of the controller and of the yaws.

    Returns:
        ``{"cones": [[x, y, yaw_deg], ...] (metres), "crash_rate_2s", "cone_share_2s"}``.

    Raises:
        ValueError: If ``target_share`` is not in (0, 1), or ``max_cones`` cones do not reach it.
    """
    if not 0.0 < target_share < 1.0:
        raise ValueError(f"target_share: must be in (0, 1), got {target_share}")
    rng = np.random.default_rng(seed)
    cones: list[list[float]] = []
    while len(cones) < max_cones:
        cur = with_cones(spec, cones)
        with World(cur) as w:
            lo, hi = (
                np.asarray(cur.config["spawn"]).min(0)[:2],
                np.asarray(cur.config["spawn"]).max(0)[2:],
            )
            nx, ny = (np.ceil((hi - lo) / CONE_CELL)).astype(int)
            counts = np.zeros((nx, ny))
            crng = np.random.default_rng(seed)
            pose = None
            for _ in range(motions):
                if pose is None:
                    pose = w.sample_free_pose(crng)
                res = w.rollout(pose, crng.uniform(-1.0, 1.0, HORIZON))
                ij = ((res.poses[: CRASH_STEP_2S + 1, :2] - lo) // CONE_CELL).astype(int)
                ij = np.unique(ij[(ij >= 0).all(1) & (ij < [nx, ny]).all(1)], axis=0)
                counts[ij[:, 0], ij[:, 1]] += 1
                pose = None if res.crash_step >= 0 else res.end_pose
            gx, gy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
            centres = lo + CONE_CELL * (np.stack([gx, gy], -1).reshape(-1, 2) + 0.5)
            free = w.obstacles.exact_distance(centres) >= CONE_GAP
        flat = np.where(free, counts.reshape(-1), -1.0)
        k = int(np.argmax(flat))
        if flat[k] <= 0:
            break
        yaw = float(rng.integers(-90, 91))
        cones.append([round(float(centres[k, 0]), 3), round(float(centres[k, 1]), 3), yaw])
        rates = crash_rates(with_cones(spec, cones), motions, seed)
        share = rates["crash_share_2s"].get("cone", 0.0)
        if share > target_share:
            return {"cones": cones, "crash_rate_2s": rates["crash_rate_2s"], "cone_share_2s": share}
    raise ValueError(
        f"max_cones: {len(cones)} cones did not cause {target_share:.0%} of the 2-s crashes; "
        "raise --max-cones or lower the share"
    )


def motion_timing(spec: EnvSpec, motions: int = 1000, seed: int = 0, rounds: int = 3) -> dict:
    """Seconds per bare render and per whole motion, in the same World, interleaved.

    A motion is what the data generator does per data point: a free pose when the last motion
    crashed, one render, one rollout (random actions). The bare render is ``World.render`` at
    pre-sampled poses. Each is the best (smallest) of ``rounds`` interleaved rounds, which
    is the least disturbed by other processes on a shared machine; medians are given too.

    Args:
        spec: The environment.
        motions: Motions (and renders) per round.
        seed: Seed of the generator.
        rounds: Rounds; each measures both.

    Returns:
        ``{"render_ms", "motion_ms", "ratio", "render_ms_median", "motion_ms_median",
        "ratio_median"}``: ratio = motion rate / bare render rate.
    """
    with World(spec) as w:
        rng = np.random.default_rng(seed)
        poses = [w.sample_free_pose(rng) for _ in range(motions)]
        w.render(poses[0])  # warm-up
        bare, full = [], []
        for _ in range(rounds):
            t0 = time.perf_counter()
            for q in poses:
                w.render(q)
            bare.append((time.perf_counter() - t0) / motions)
            pose = None
            t0 = time.perf_counter()
            for _ in range(motions):
                if pose is None:
                    pose = w.sample_free_pose(rng)
                w.render(pose)
                res = w.rollout(pose, rng.uniform(-1.0, 1.0, HORIZON))
                pose = None if res.crash_step >= 0 else res.end_pose
            full.append((time.perf_counter() - t0) / motions)
    r, m = min(bare), min(full)
    rm, mm = float(np.median(bare)), float(np.median(full))
    return {
        "render_ms": 1e3 * r,
        "motion_ms": 1e3 * m,
        "ratio": r / m,
        "render_ms_median": 1e3 * rm,
        "motion_ms_median": 1e3 * mm,
        "ratio_median": rm / mm,
    }


def main(argv: list[str] | None = None) -> int:
    """Print a JSON line per environment with its crash rates (and timing)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", type=int, default=10000, help="motions per environment")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random controller")
    ap.add_argument("--timing", type=int, default=0, help="also time N motions (0: skip)")
    ap.add_argument("--scenario", default=None, help="only this scenario")
    ap.add_argument("--env", default=None, help="only this environment")
    ap.add_argument(
        "--scenarios-dir",
        action="append",
        default=None,
        metavar="DIR",
        help="extra folder of scenario *.toml files (repeatable)",
    )
    ap.add_argument("--scale", type=float, default=1.0, help="draw the plans S times larger")
    ap.add_argument(
        "--fresh-poses", action="store_true", help="a fresh pose for every motion (no chaining)"
    )
    ap.add_argument(
        "--place-cones",
        type=float,
        default=None,
        metavar="SHARE",
        help="print the cone layout place_cones chooses for --scenario/--env (one environment)",
    )
    args = ap.parse_args(argv)
    if args.motions < 1:
        ap.error(f"--motions: must be a positive integer, got {args.motions}")
    if not 0.1 <= args.scale <= 10.0:
        ap.error(f"--scale: must be in [0.1, 10], got {args.scale}")
    table = list_scenarios(extra_dirs=args.scenarios_dir)
    if args.scenario is not None and args.scenario not in table:
        ap.error(str(unknown_name("--scenario", args.scenario, table)))
    chosen = [
        (sc, e)
        for sc, envs in table.items()
        if args.scenario in (None, sc)
        for e in envs
        if args.env in (None, e)
    ]
    if not chosen:
        valid = {e for sc, envs in table.items() if args.scenario in (None, sc) for e in envs}
        ap.error(str(unknown_name("--env", args.env, valid)))
    if args.place_cones is not None:
        if len(chosen) != 1:
            ap.error("--place-cones: give one environment with --scenario and --env")
        spec = get_env(*chosen[0], extra_dirs=args.scenarios_dir).scaled(args.scale)
        try:
            out = place_cones(spec, args.place_cones, motions=args.motions, seed=args.seed)
        except ValueError as e:
            ap.error(f"--place-cones: {e}")
        print(json.dumps(out), flush=True)
        return 0
    for sc, e in chosen:
        spec = get_env(sc, e, extra_dirs=args.scenarios_dir).scaled(args.scale)
        rates = crash_rates(spec, args.motions, args.seed, chained=not args.fresh_poses)
        rec = {"scenario": sc, "env": e, **rates}
        if args.scale != 1.0 or args.fresh_poses:
            rec |= {"scale": args.scale, "fresh_poses": args.fresh_poses}
        if args.timing:
            rec.update(motion_timing(spec, args.timing, args.seed))
        print(
            json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in rec.items()}),
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
