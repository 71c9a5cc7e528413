"""Sub-command ``ppl-ood reproduce``: one of the paper's experiments end to end.

``ppl-ood reproduce EXPERIMENT --preset quick|paper [--seeds N] --out DIR [--workers W]
[--scenarios-dir DIR ...] [--plugin MODULE ...] [--no-progress]`` generates the data, trains the VAE
and every family, predicts, evaluates and writes the run folder (see :mod:`ppl_ood.experiment`),
then prints ``DIR/table.md``. Rerunning the same command resumes: finished stages are skipped.
``EXPERIMENT`` is a builtin name (``ppl-ood reproduce --list``) or a ``.toml`` path.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ppl_ood.cli.common import (
    add_device,
    add_engine,
    add_precision,
    add_scenarios_dir,
    check_device,
)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``reproduce``."""
    p = sub.add_parser(
        "reproduce",
        help="run one of the paper's experiments end to end (resumable)",
        description="Generate -> train -> predict -> evaluate -> report into --out; a rerun "
        "skips finished stages. Prints the Table-I style tables (DIR/table.md).",
    )
    p.add_argument("experiment", nargs="?", help="textures | obstacles | building | FILE.toml")
    p.add_argument(
        "--preset", default="quick", help="quick (<= 15 min) | converged | paper (default quick)"
    )
    p.add_argument("--seeds", type=int, default=1, help="training seeds 0..N-1 (default 1)")
    p.add_argument("--out", type=Path, default=None, help="run folder DIR")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument(
        "--encoders",
        default=None,
        metavar="LIST",
        help="comma-separated encoder posteriors to evaluate instead of the file's (e.g. "
        "none,amortized,mcmc: the rows without the SMC ones)",
    )
    p.add_argument(
        "--report-only",
        action="store_true",
        help="run no stage: rewrite the report of the run in --out from its files",
    )
    p.add_argument("--list", action="store_true", help="list the builtin experiments and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_scenarios_dir(p)
    add_precision(p, default=None)
    add_device(p, default=None)
    add_engine(p, default=None)
    p.set_defaults(handler=_reproduce)


def _reproduce(args: argparse.Namespace) -> int:
    from ppl_ood.cli.guard import check_run_out
    from ppl_ood.experiment import list_experiments, load_experiment, reproduce
    from ppl_ood.lock import output_lock

    if args.list:
        for name in list_experiments():
            cfg = load_experiment(name, "quick")
            print(f"{name:12s} {cfg.description}")
        return 0
    if args.experiment is None or args.out is None:
        raise ValueError("reproduce: pass EXPERIMENT and --out DIR (or --list)")
    cfg = load_experiment(
        args.experiment,
        args.preset,
        scenarios_dirs=args.scenarios_dir,
        plugins=getattr(args, "plugin", []),  # worker processes import them as well
        overrides=_overrides(args),
    )
    if cfg.ray_address and cfg.backend != "ray":
        raise ValueError(
            "--ray-address (or the file's ray_address): only with --backend ray (or the file's "
            'backend = "ray")'
        )
    t0 = time.perf_counter()
    with output_lock(args.out, "--out", "ppl-ood reproduce"):  # checked and written by one writer
        check_run_out(args.out)
        reproduce(cfg, args.out, seeds=args.seeds, workers=args.workers,
                  progress=not args.no_progress, report_only=args.report_only)  # fmt: skip
    print((args.out / "table.md").read_text())
    print(f"ppl-ood reproduce: {cfg.name} ({cfg.preset}) in {time.perf_counter() - t0:.0f} s; "
          f"run folder {args.out}", file=sys.stderr)  # fmt: skip
    return 0


def _overrides(args: argparse.Namespace) -> dict | None:
    """The experiment settings the command line overrides (``--precision``, ``--encoders``, ...)."""
    out = {}
    if args.encoders is not None:
        names = [e.strip() for e in args.encoders.split(",") if e.strip()]
        if not names:
            raise ValueError("--encoders: give a comma-separated list, e.g. none,amortized")
        out["encoders"] = names  # a list: the rows; unknown names are refused by the config
    if args.precision is not None:
        out["precision"] = args.precision
    if args.device is not None:
        check_device(args.device, "ray" if args.backend == "ray" else "local")
        out["device"] = args.device
    if args.backend is not None:  # only what was given; the file's other settings stay
        out["backend"] = args.backend
    if args.ray_address is not None:
        out["ray_address"] = args.ray_address
    return out or None
