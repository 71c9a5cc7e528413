"""Sub-commands of ``ppl-ood`` for the simulator and the datasets.

- ``ppl-ood scenarios [--scenarios-dir DIR]``: list scenarios and their environments, each with
  its one-line description (and the file of a user's scenario).
- ``ppl-ood generate [--scenario S|all] [--env E|all] --motions N [--seed K] [--workers W]
  --out DIR [--shard-size M] [--resume | --overwrite] [--drop-shards]``: write ``DIR/S/E.h5``
  for every chosen environment (shards in ``DIR/S/E.shards/``, kept for ``--resume``); an
  existing ``E.h5`` is replaced only with ``--overwrite``. Both names default to
  ``all``; ``--scenario all --env E`` takes environment E of every scenario that has one.
- ``ppl-ood show PATH --out OUT``: a PNG grid of sample images of ``PATH`` (a ``.h5`` file, OUT a
  ``.png``), or of every motions file in the folder ``PATH`` (``DIR``: its ``S/E.h5``;
  ``DIR/S``: its ``E.h5``), then ``OUT/<scenario>_<env>.png``.

Heavy imports happen inside the handlers.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

from ppl_ood.cli.common import add_engine, add_scenarios_dir, engine_of, extra_dirs

#: The largest ``show --rows`` / ``--cols``.
MAX_GRID = 16

ALL = "all"
CHANGED_NAMES = {"config_sha256": "the environment config", "code_sha256": "the simulator code"}


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``scenarios``, ``generate`` and ``show`` to ``sub``."""
    p = sub.add_parser(
        "scenarios",
        help="list scenarios and their environments, with descriptions",
        description="List every scenario (built-in, from --scenarios-dir and from "
        "$PPL_OOD_SCENARIOS) with its environments and their one-line descriptions.",
    )
    add_scenarios_dir(p)
    p.set_defaults(handler=_scenarios)

    p = sub.add_parser(
        "generate",
        help="record motions of the random controller into DIR/<scenario>/<env>.h5",
        description="Record motions of the random controller (docs/architecture.md) into "
        "DIR/<scenario>/<env>.h5. Work is cut into shards of --shard-size motions, each with its "
        "own seed; shards are kept in DIR/<scenario>/<env>.shards/ so that an interrupted run "
        "continues with --resume. The same --seed and --shard-size give the same data whatever "
        "--workers. List the names with `ppl-ood scenarios`.",
    )
    p.add_argument(
        "--scenario", default=ALL, help=f"scenario name or '{ALL}' (default: every scenario)"
    )
    p.add_argument(
        "--env",
        default=ALL,
        help=f"environment name or '{ALL}' (default); with --scenario {ALL}, that environment "
        "of every scenario that has it",
    )
    p.add_argument("--motions", type=int, required=True, help="motions per environment (>= 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the run, >= 0 (default 0)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--out", type=Path, required=True, help="output folder DIR")
    p.add_argument("--shard-size", type=int, default=500, help="motions per shard (default 500)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep finished shards of an earlier run with the same settings; redo the rest",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="generate existing E.h5 files again (without it, or --resume, they are refused)",
    )
    p.add_argument(
        "--drop-shards",
        action="store_true",
        help="delete the shard folders after assembly (no --resume afterwards)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_scenarios_dir(p)
    add_engine(p)
    p.set_defaults(handler=_generate)

    p = sub.add_parser(
        "show",
        help="PNG grid of sample images of a motions file (or of every */*.h5 in a folder); "
        "of a checkpoint folder, its learning curves",
    )
    p.add_argument(
        "path",
        type=Path,
        help="a FILE.h5, a folder: DIR (holding S/E.h5) or DIR/S (E.h5), or a checkpoint folder",
    )
    p.add_argument(
        "--out", type=Path, required=True, help="a .png (PATH a file) or a folder (PATH a folder)"
    )
    p.add_argument(
        "--rows", type=int, default=4, help=f"rows of the grid (default 4, at most {MAX_GRID})"
    )
    p.add_argument(
        "--cols", type=int, default=6, help=f"columns of the grid (default 6, at most {MAX_GRID})"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the choice of images")
    p.set_defaults(handler=_show)


def _scenarios(args: argparse.Namespace) -> int:
    from ppl_ood.sim.scenarios import BUILTIN_DIR, describe_scenarios

    table = describe_scenarios(extra_dirs=extra_dirs(args))
    for scenario, info in table.items():
        user = Path(info["source"]).parent != BUILTIN_DIR
        where = f"  [{info['source']}]" if user else ""
        print(f"{scenario}: {info['description'] or '(no description)'}{where}")
        width = max(len(e) for e in info["envs"])
        for env, text in info["envs"].items():
            print(f"  {env:<{width}}  {text}".rstrip())
    print(
        f"\n{sum(len(i['envs']) for i in table.values())} environments in {len(table)} "
        "scenarios; generate with `ppl-ood generate --scenario S --env E|all --motions N "
        "--out DIR` (writes DIR/S/E.h5)"
    )
    return 0


def resolve_specs(scenario: str, env: str, extra_dirs=None) -> list:
    """The EnvSpecs chosen by ``--scenario`` and ``--env`` (either may be ``all``).

    Args:
        scenario: A scenario name or ``"all"``.
        env: An environment name or ``"all"``; with ``scenario="all"``, that environment of
            every scenario that has one.
        extra_dirs: More folders of scenario files (``--scenarios-dir``).

    Returns:
        The :class:`~ppl_ood.sim.scenarios.EnvSpec` of each chosen environment, scenarios and
        environments in sorted order.

    Raises:
        UnknownNameError: If a name is unknown; the message lists the valid names.
    """
    from ppl_ood.config import unknown_name
    from ppl_ood.sim.scenarios import get_env, list_scenarios

    table = list_scenarios(extra_dirs=extra_dirs)
    if scenario != ALL and scenario not in table:
        raise unknown_name("--scenario", scenario, [*table, ALL])
    scenarios = list(table) if scenario == ALL else [scenario]
    pairs = [(s, e) for s in scenarios for e in table[s] if env in (ALL, e)]
    if not pairs:
        valid = sorted({e for s in scenarios for e in table[s]} | {ALL})
        where = "any scenario" if scenario == ALL else f"scenario {scenario!r}"
        raise unknown_name(f"--env (of {where})", env, valid)
    return [get_env(s, e, extra_dirs=extra_dirs) for s, e in pairs]


def _generate(args: argparse.Namespace) -> int:
    from ppl_ood.cli.guard import check_data_out
    from ppl_ood.data.generate import check_positive, check_seed, check_writable, generate_many
    from ppl_ood.lock import output_lock
    from ppl_ood.parallel import engine, set_engine

    chosen_engine = engine_of(args)  # before anything is made
    check_positive(args.motions, "--motions")
    check_positive(args.workers, "--workers")
    check_positive(args.shard_size, "--shard-size")
    check_seed(args.seed)
    specs = resolve_specs(args.scenario, args.env, extra_dirs=extra_dirs(args))
    if args.overwrite and args.resume:
        raise ValueError("--overwrite and --resume: pass one (replace, or keep finished work)")
    jobs = [(spec, args.out / spec.scenario / f"{spec.name}.h5") for spec in specs]
    finals = [out for _, out in jobs]
    check_data_out(args.out, finals, args.overwrite, args.resume, args.motions)  # before
    check_writable(args.out)  # any folder is made; again below, under the locks
    for _, out in jobs:
        check_writable(out.parent)
    with contextlib.ExitStack() as locks:  # checked and written by one writer
        for _, out in jobs:
            locks.enter_context(output_lock(out, "--out", "ppl-ood generate"))
        check_data_out(args.out, finals, args.overwrite, args.resume, args.motions)
        print(
            f"generating {args.motions} motions x {len(jobs)} environment(s), seed {args.seed}, "
            f"shard size {args.shard_size}, {args.workers} worker(s) -> {args.out}",
            file=sys.stderr,
        )
        before = engine()
        set_engine(*chosen_engine)  # the shards' engine (--backend)
        try:
            results = generate_many(
                jobs,
                args.motions,
                args.seed,
                workers=args.workers,
                resume=args.resume,
                shard_size=args.shard_size,
                progress=not args.no_progress,
                keep_shards=not args.drop_shards,
            )
        finally:
            set_engine(*before)
    if args.resume:
        for res in results:
            name = f"{res['scenario']}/{res['env']}"
            for key, (before, now) in res["changed_settings"].items():
                what = CHANGED_NAMES.get(key, key)
                if key in CHANGED_NAMES:  # hashes: show their start
                    before, now = str(before)[:12], str(now)[:12]
                print(
                    f"resume {name}: {what} differs from the earlier run ({before} -> {now}), "
                    "so its shards are generated again",
                    file=sys.stderr,
                )
            state = "" if res["assembled"] else "; the final file was already complete"
            print(
                f"resume {name}: kept {len(res['reused_shards'])} of {res['shards']} shards{state}",
                file=sys.stderr,
            )
        print(
            "resume: a shard is kept only if its seed, size, environment config, simulator code "
            "and checksum match",
            file=sys.stderr,
        )
    print(f"{'environment':<28} {'motions':>7} {'crash<=2s':>9} {'crash<=4s':>9} {'mot/s/wkr':>9}")
    for res in results:
        rate = res["motions_per_worker_s"]
        rate_txt = f"{rate:9.0f}" if rate else f"{'reused':>9}"
        print(
            f"{res['scenario'] + '/' + res['env']:<28} {res['motions']:>7} "
            f"{res['crash_rate_2s']:>9.1%} {res['crash_rate_4s']:>9.1%} {rate_txt}   "
            f"{res['path']}"
        )
    total = sum(
        rec["motions"]
        for r in results
        for rec in r["shard_records"]
        if rec["id"] in r["generated_shards"]
    )
    wall = results[0]["generate_seconds"] if results else 0.0
    print(
        "crash<=2s / crash<=4s: fraction of motions with collided[7] / collided[15]; "
        "mot/s/wkr: new motions per second of one worker's time on that environment"
    )
    if total and wall > 0:
        print(
            f"{total} new motions in {wall:.1f} s wall ({total / wall:.0f} motions/s with "
            f"{args.workers} worker(s), incl. process start-up)"
        )
    return 0


def _show_checkpoint(path: Path, out: Path) -> int:
    from ppl_ood.atomic import refuse_link
    from ppl_ood.checkpoint import read_metadata
    from ppl_ood.figures import learning_curves_figure, save_figure

    if out.suffix.lower() != ".png":
        raise ValueError(f"--out: PATH is a checkpoint, so --out must end in .png (got {out})")
    refuse_link(out, "--out")
    if out.resolve().is_relative_to(path.resolve()):
        raise ValueError(f"--out: {out} lies inside the checkpoint {path}; choose another --out")
    rec = read_metadata(path).get("record") or {}
    if not rec.get("val_losses"):
        raise ValueError(
            f"PATH: the checkpoint {path} holds no training record (made before records were "
            "kept, or not trained by ppl-ood); there is no learning curve to show"
        )
    save_figure(learning_curves_figure({path.name: rec}, title=f"{path}: learning curves"), out)
    best = int(rec.get("best_epoch", -1)) + 1
    how = "stopped early" if rec.get("stopped_early") else "ran to its epoch cap"
    print(f"{out}  (kept epoch {best} of {rec.get('epochs_run')}; {how})")
    return 0


def _show(args: argparse.Namespace) -> int:
    from ppl_ood.data.figures import plot_grid
    from ppl_ood.data.generate import check_positive

    for arg, value in (("--rows", args.rows), ("--cols", args.cols)):
        check_positive(value, arg)
        if value > MAX_GRID:
            raise ValueError(
                f"{arg}: at most {MAX_GRID} (a grid of {MAX_GRID} x {MAX_GRID} images is already "
                f"{MAX_GRID * 64} x {MAX_GRID * 36} pixels), got {value}"
            )
    path, out = args.path, args.out
    if path.is_dir() and (path / "meta.json").is_file():  # a checkpoint: its learning curves
        return _show_checkpoint(path, out)
    if path.is_dir():
        # DIR (holding S/E.h5) or DIR/S (holding E.h5); never the shards in E.shards/
        files = sorted(path.glob("*.h5")) or sorted(path.glob("*/*.h5"))
        files = [f for f in files if not f.parent.name.endswith(".shards")]
        if not files:
            raise FileNotFoundError(
                f"PATH: no *.h5 or */*.h5 motions files in {path}; write some with "
                f"`ppl-ood generate --out {path}`"
            )
        if out.suffix.lower() == ".png":
            raise ValueError(
                f"--out: PATH {path} is a folder, so --out must be a folder, not {out}"
            )
        targets = [(f, out / f"{f.parent.name}_{f.stem}.png") for f in files]
    elif path.is_file():
        if out.suffix.lower() != ".png":
            raise ValueError(f"--out: PATH is a file, so --out must end in .png (got {out})")
        targets = [(path, out)]
    else:
        raise FileNotFoundError(f"PATH: {path} does not exist; pass a FILE.h5 or a folder")
    from ppl_ood.atomic import refuse_link
    from ppl_ood.data.storage import crash_shares, num_motions

    inputs = {src.resolve() for src, _ in targets}
    for src, dst in targets:  # all checked before any figure is written
        refuse_link(dst, "--out")
        if dst.resolve() in inputs:
            raise ValueError(
                f"--out: {dst} is an input of this command ({dst.resolve()}); choose another "
                "--out (nothing was written)"
            )
        if num_motions(src) == 0:
            raise ValueError(
                f"PATH: {src} holds no motions, so there is nothing to show; generate some with "
                "`ppl-ood generate --motions N` (N >= 1)"
            )
    for src, dst in targets:
        plot_grid(src, dst, rows=args.rows, cols=args.cols, seed=args.seed)
        shares = crash_shares(src)
        if shares is None:
            what = "no crash attribution (schema_version 1; regenerate for it)"
        else:
            what = ", ".join(f"{k} {100 * v:.1f} %" for k, v in shares.items()) or "no crashes"
        print(f"{dst}  (2-s crashes by cause: {what})")
    return 0
