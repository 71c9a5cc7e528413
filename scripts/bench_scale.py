"""Tasks per second of one fixed workload on the local engine and on Ray, as ratios in one run.

The workload is ``--shards`` dataset shards of ``--motions`` motions each (textures/train_a,
seed 0): the same pure tasks :func:`ppl_ood.data.generate.generate_many` runs. In ONE run the
script measures, in this order:

1. ``local_1``: the local engine with 1 worker (in this process);
2. ``local_2``: the local engine with 2 spawned workers;
3. ``ray_1``: a Ray cluster of this machine with 1 node of 1 CPU;
4. ``ray_2``: the same cluster after a second node of 1 CPU joined;

each as tasks per second of the whole call (wall time; the local workers are spawned by the
call, as in real use; the Ray nodes' workers are warmed up first by empty tasks), with the
ratios ``local_2 / local_1``, ``ray_1 / local_1`` and ``ray_2 / ray_1``, and the Ray
overhead per task: the mean wall time of ``--noops`` tasks that do nothing but return (their
files shipped both ways: one small output each) on the one-node cluster. Every engine's data
file must have the same SHA-256 (checked). The cluster is started and stopped by this script
(:class:`ppl_ood.ray_engine.LocalCluster`). On a machine with other load the figures move with
it: report them with that caveat.

Usage::

    python scripts/bench_scale.py --out docs/bench/bench_scale.json
    python scripts/bench_scale.py --tiny       # a smoke test
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path


def _generate(out: Path, shards: int, motions: int, **engine) -> tuple[float, str]:
    from ppl_ood.data.generate import generate_env
    from ppl_ood.sim.scenarios import get_env

    t0 = time.perf_counter()
    rec = generate_env(get_env("textures", "train_a"), shards * motions, 0, out,
                       shard_size=motions, progress=False, **engine)  # fmt: skip
    return time.perf_counter() - t0, rec["sha256"]


def noop_task(index: int, out: str) -> int:
    """A task that writes one tiny file and returns: the engine's own cost per task."""
    Path(out).write_text(str(index))
    return index


def main(argv: list[str] | None = None) -> int:
    """Measure, print and (``--out``) write the figures; 1 if the engines' data differ."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--shards", type=int, default=24, help="tasks of the workload")
    parser.add_argument("--motions", type=int, default=100, help="motions per shard")
    parser.add_argument("--noops", type=int, default=40, help="empty tasks for the overhead")
    parser.add_argument("--tiny", action="store_true", help="a smoke test (4 shards of 5)")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    args = parser.parse_args(argv)
    if args.tiny:
        args.shards, args.motions, args.noops = 4, 5, 4

    from ppl_ood.data.generate import cpu_count
    from ppl_ood.parallel import run_tasks, set_engine
    from ppl_ood.ray_engine import LocalCluster

    tmp = Path(tempfile.mkdtemp(prefix="bench_scale_"))
    n = args.shards
    seconds, shas = {}, {}
    seconds["local_1"], shas["local_1"] = _generate(tmp / "l1" / "a.h5", n, args.motions, workers=1)
    seconds["local_2"], shas["local_2"] = _generate(tmp / "l2" / "a.h5", n, args.motions, workers=2)
    cluster = LocalCluster(nodes=1).start()
    try:
        set_engine("ray", cluster.address)

        def noops(tag: str) -> float:  # also warms the nodes' worker processes up
            t0 = time.perf_counter()
            run_tasks(noop_task, [(i, str(tmp / tag / f"{i}.txt")) for i in range(args.noops)],
                      progress=False)  # fmt: skip
            return (time.perf_counter() - t0) / args.noops

        noops("warm1")
        overhead = noops("noop")
        seconds["ray_1"], shas["ray_1"] = _generate(tmp / "r1" / "a.h5", n, args.motions)
        cluster.add_node()  # a second node joins the running cluster
        noops("warm2")
        seconds["ray_2"], shas["ray_2"] = _generate(tmp / "r2" / "a.h5", n, args.motions)
    finally:
        set_engine("local")
        cluster.stop()
    if len(set(shas.values())) != 1:
        print(f"the engines wrote different data: {shas}", file=sys.stderr)
        return 1
    rate = {k: n / v for k, v in seconds.items()}
    report = {
        "workload": {"tasks": n, "motions_per_task": args.motions, "env": "textures/train_a"},
        "tasks_per_s": rate,
        "ratios": {
            "local_2 / local_1": rate["local_2"] / rate["local_1"],
            "ray_1 / local_1": rate["ray_1"] / rate["local_1"],
            "ray_2 / ray_1": rate["ray_2"] / rate["ray_1"],
        },
        "ray_overhead_s_per_task": overhead,
        "same_sha256": True,
        "machine": {"python": platform.python_version(), "cpus": cpu_count()},
        "date": time.strftime("%Y-%m-%d"),
    }
    print(json.dumps(report, indent=1))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
