r"""A generative model with its own uncertainty: the record of a run's ensemble-of-VAEs rows.

Reads a finished run of ``ppl-ood reproduce`` that has the encoder ``ensemble`` (the VAE of
each seed joined with those of the run's other seeds; :mod:`ppl_ood.experiment.vae_ensemble`
says what is measured) and writes its record (sealed JSON) and the members' reconstructions;
``scripts/generative_page.py --ensemble RECORD`` puts them on docs/generative.md. Prints the
tables.

Usage (a converged run extended with the ensemble rows: only the new predictions run; a run
folder is extended only with the settings it was made with, so a run made before the textures
preset's ``kl_weight = 2`` is extended from a TOML file of its own settings)::

    ppl-ood reproduce textures --preset converged --seeds 3 \
        --encoders none,amortized,mcmc,ensemble --out runs/textures-converged
    python scripts/vae_ensemble.py --run runs/textures-converged \
        --out docs/generative/records/textures_ensemble.json \
        --figure docs/generative/textures/ensemble/members.png
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ppl_ood.experiment.vae_ensemble import ensemble_markdown, ensemble_record


def tiny_run(out: Path, progress: bool) -> Path:
    """A tiny run of the tiny experiment with two seeds and the ensemble rows."""
    from ppl_ood.experiment import load_experiment, reproduce
    from ppl_ood.testing import TINY_EXPERIMENT, TINY_RUN

    over = {**TINY_RUN, "encoders": ["none", "amortized", "ensemble"], "drive_envs": [],
            "families": ["deterministic"], "recon_families": []}  # fmt: skip
    reproduce(load_experiment(TINY_EXPERIMENT, "quick", over), out, seeds=2, workers=1,
              progress=progress)  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    """The command line (``--help``); returns the exit status."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, default=None,
                    help="a finished run folder with the encoder 'ensemble' and >= 2 seeds")
    ap.add_argument("--out", type=Path, required=True, help="the record to write (JSON)")
    ap.add_argument("--figure", type=Path, default=None,
                    help="where to draw the members' reconstructions (PNG; optional)")
    ap.add_argument("--tiny", action="store_true",
                    help="a tiny run of two seeds made first beside --out (the smoke test)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    from ppl_ood.atomic import write_json_atomic

    if args.tiny and args.run is None:
        args.run = tiny_run(args.out.parent / "tiny-ensemble-run", not args.no_progress)
    if args.run is None:
        ap.error("--run: give a finished run folder with the encoder 'ensemble', or --tiny")

    try:
        record = ensemble_record(args.run, args.figure)
    except ValueError as err:
        print(f"vae_ensemble.py: error: {err}", file=sys.stderr)
        return 2
    if args.figure is not None:  # the figure relative to the record, not this machine's path
        record["figure"] = os.path.relpath(record["figure"], args.out.parent)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out, record, seal=True)
    print("\n".join(ensemble_markdown(record)))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
