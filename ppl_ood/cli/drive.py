"""Sub-command ``ppl-ood drive``: the risk-averse planner driving closed loop, with an animation.

``ppl-ood drive --scenario S --env E [--env E2 ...] --vae DIR --predictor DIR --out DIR`` drives
each environment with and without the VAE (``--encoder``, repeatable; default ``amortized`` and
``none``) from the same seed (:func:`ppl_ood.closed_loop.risk_averse_drive`), and writes per
drive ``E_ENCODER.gif`` (camera, map coloured by uncertainty, TTC histogram) and
``E_ENCODER.png`` (its last frame), and ``summary.json`` (crashes, interventions, distance per
drive, rewritten after each drive). A rerun skips the drives whose summary entry has the same
settings and whose animation exists. The settings name the checkpoints and the environment by
content (``predictor_sha256``, ``vae_sha256``: :func:`ppl_ood.checkpoint.checkpoint_sha256`;
``env_sha256`` of its resolved config), so a replaced checkpoint or an edited scenario drives
again, and a moved one does not. ``summary.json`` is sealed (``content_sha256``,
:func:`ppl_ood.atomic.read_sealed_json`) and strict JSON (a rate per 100 m of a drive that drove
no metre is ``null``); one that is edited, unreadable or unsealed (written before the seal) is
not trusted: the command says so on stderr and drives every environment again. ``--out`` may
not be, lie inside or contain the ``--predictor`` or ``--vae`` folder.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from ppl_ood.cli.common import add_scenarios_dir, extra_dirs, positive


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``drive``."""
    p = sub.add_parser(
        "drive",
        help="drive closed loop with the risk-averse rule; write an animation and a summary",
        description="At each decision: the plan of lowest predicted collision probability among "
        "--candidates; if its mean - beta * std of the time to collision is below --threshold "
        "the car stops and asks for help (counted, then moved to a free pose), else it drives "
        "one control step. Reports crashes, interventions and distance per drive.",
    )
    p.add_argument("--scenario", required=True, help="scenario (textures | obstacles | ...)")
    p.add_argument("--env", action="append", required=True, help="environment (repeatable)")
    p.add_argument("--vae", type=Path, required=True, help="VAE checkpoint folder")
    p.add_argument("--predictor", type=Path, required=True, help="family checkpoint folder")
    p.add_argument(
        "--encoder", action="append", default=None,
        help="encoder posterior (repeatable; default: amortized and none)",
    )  # fmt: skip
    p.add_argument("--steps", type=int, default=200, help="decisions per drive (200)")
    p.add_argument("--candidates", type=int, default=8, help="plans per decision (8)")
    p.add_argument("--beta", type=float, default=1.0, help="risk aversion beta (1.0)")
    p.add_argument("--threshold", type=float, default=2.0, help="seconds (2.0)")
    p.add_argument("--samples", type=int, default=16, help="Monte Carlo samples S (16)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--every", type=int, default=2, help="animate every K-th decision (2)")
    p.add_argument("--out", type=Path, required=True, help="output folder DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_scenarios_dir(p)
    p.set_defaults(handler=_drive)


def _drive(args: argparse.Namespace) -> int:
    import torch

    from ppl_ood.atomic import read_sealed_json, write_json_atomic
    from ppl_ood.checkpoint import checkpoint_sha256
    from ppl_ood.cli.guard import refuse_overlap
    from ppl_ood.closed_loop import risk_averse_drive
    from ppl_ood.config import json_sha256
    from ppl_ood.figures import save_figure
    from ppl_ood.figures.closed_loop import DriveFrames, drive_animation, drive_frame
    from ppl_ood.inference.encoders import get_encoder
    from ppl_ood.lock import output_lock
    from ppl_ood.models.io import load_family, load_vae
    from ppl_ood.sim.scenarios import get_env
    from ppl_ood.sim.world import World

    for name in ("steps", "candidates", "samples", "every"):
        positive(getattr(args, name), f"--{name}")
    if args.samples < 2:
        raise ValueError("--samples: expected an integer >= 2 (the rule needs a std)")
    if not (args.beta >= 0 and math.isfinite(args.beta)):
        raise ValueError(f"--beta: expected a finite number >= 0, got {args.beta}")
    if not (math.isfinite(args.threshold) and args.threshold > 0):
        raise ValueError(f"--threshold: expected finite seconds > 0, got {args.threshold}")
    encoders = args.encoder or ["amortized", "none"]
    for e in encoders:
        get_encoder(e, "--encoder")  # an unknown name lists the registered ones
    dirs = extra_dirs(args)
    specs = {env: get_env(args.scenario, env, dirs) for env in args.env}  # names checked first
    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out: {args.out} is a file, where a folder must be")
    refuse_overlap(args.out, "--out", [("--predictor", args.predictor), ("--vae", args.vae)])
    torch.set_num_threads(1)
    fam = load_family(args.predictor)
    needs_vae = any(get_encoder(e).needs_vae for e in encoders)
    vae = load_vae(args.vae) if needs_vae else None
    settings = {k: getattr(args, k) for k in ("steps", "candidates", "beta", "threshold",
                                              "samples", "seed")}  # fmt: skip
    settings |= {  # the models by content: a replaced checkpoint drives again
        "scenario": args.scenario,
        "predictor_sha256": checkpoint_sha256(args.predictor),
        "vae_sha256": checkpoint_sha256(args.vae) if needs_vae else None,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    summary_path = args.out / "summary.json"
    with output_lock(args.out, "--out"):
        done = []
        if summary_path.is_file():
            old, problem = read_sealed_json(summary_path)
            drives_of = None if old is None else old.get("drives")
            if old is not None and not (
                isinstance(drives_of, list)
                and all(isinstance(d, dict) and {"env", "encoder"} <= set(d) for d in drives_of)
            ):
                problem = "is not a summary of `ppl-ood drive` (no list of drives)"
            if problem is None:
                done = drives_of
            else:
                print(f"ppl-ood drive: {summary_path}: {problem}; not trusted: driving every "
                      "environment again and rewriting it", file=sys.stderr)  # fmt: skip
        drives = []

        def save() -> None:  # this run's drives, and the earlier ones of other env/encoder
            mine = {(d["env"], d["encoder"]) for d in drives}
            kept = [d for d in done if (d["env"], d["encoder"]) not in mine]
            write_json_atomic(summary_path, {"drives": drives + kept}, seal=True)

        for env, spec in specs.items():
            with World(spec) as world:
                top, extent = world.top_down()
                for enc in encoders:
                    stem = f"{env}_{enc}"
                    mine = settings | {"env_sha256": json_sha256(spec.config)}
                    old = [d for d in done if d["env"] == env and d["encoder"] == enc
                           and d.get("settings") == mine]  # fmt: skip
                    if old and (args.out / f"{stem}.gif").is_file():
                        drives.append(old[0])
                        continue
                    rec = risk_averse_drive(
                        world, vae, fam, env=env, encoder=enc, steps=args.steps,
                        candidates=args.candidates, beta=args.beta, threshold=args.threshold,
                        samples=args.samples, seed=args.seed, progress=not args.no_progress,
                    )  # fmt: skip
                    title = f"{args.scenario}/{env}, {fam.family_name}, encoder {enc}"
                    frames = DriveFrames(rec.poses, rec.images, rec.ttc, rec.events, top, extent,
                                         args.beta, args.threshold, title)  # fmt: skip
                    drive_animation(frames, args.out / f"{stem}.gif", every=args.every,
                                    progress=not args.no_progress)  # fmt: skip
                    last = drive_frame(frames, len(rec.poses) - 1)
                    save_figure(last, args.out / f"{stem}.png")
                    drives.append(rec.summary.to_dict() | {"settings": mine,
                                                           "animation": f"{stem}.gif"})
                    save()  # after each drive: a killed run keeps the drives it finished
    print("env | encoder | crashes | interventions | metres | crashes/100 m | interventions/100 m")
    for d in drives:
        print(f"{d['env']} | {d['encoder']} | {d['crashes']} | {d['interventions']} | "
              f"{d['distance_m']:.1f} | {_rate(d['crashes_per_100m'])} | "
              f"{_rate(d['interventions_per_100m'])}")  # fmt: skip
    return 0


def _rate(value: float | None) -> str:
    """A rate per 100 m for the table: ``-`` where it is missing (no metre driven)."""
    return "-" if value is None or not math.isfinite(value) else f"{value:.2f}"
