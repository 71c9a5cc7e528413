r"""Which side flips it? Every pairing of two runs' VAEs and predictors, prediction only.

Runs :func:`ppl_ood.experiment.swap.swap_study` (its module docstring says what a pairing is):
two run folders of one experiment and seed that differ only in training length, each labelled;
every VAE with every set of predictors, through the experiment's own prediction stage and
report; ``swap.json`` in ``--out``, one run folder per pairing beside it. Interrupted, it
resumes with finished predictions kept. ``scripts/generative_page.py`` writes the tables.

Usage (after ``ppl-ood reproduce textures --preset quick --out runs/textures-quick`` and the
same with ``--preset converged --out runs/textures-converged``)::

    python scripts/swap_models.py --run quick=runs/textures-quick \
        --run converged=runs/textures-converged --seed 0 --out runs/swap/textures
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ppl_ood.experiment.swap import swap_markdown, swap_study


def _labelled(text: str) -> tuple[str, Path]:
    label, sep, folder = text.partition("=")
    if not sep or not label or not folder:
        raise argparse.ArgumentTypeError(f"expected LABEL=DIR (e.g. quick=runs/q), got {text!r}")
    return label, Path(folder)


def tiny_runs(work: Path) -> dict[str, Path]:
    """Two tiny runs of the tiny experiment on the same motions, 1 and 2 epochs (the smoke test)."""
    import shutil

    from ppl_ood.experiment import load_experiment, reproduce
    from ppl_ood.testing import TINY_EXPERIMENT, TINY_RUN

    runs = {}
    for label, epochs in (("short", 1), ("long", 2)):
        over = {**TINY_RUN, "encoders": ["none", "amortized"], "drive_envs": [],
                "families": ["deterministic", "bbb"], "recon_families": [],
                "predictor_epochs": epochs, "vae": {"epochs": epochs}}  # fmt: skip
        out = work / label
        if runs and not (out / "data").exists():  # the same motions
            shutil.copytree(runs["short"] / "data", out / "data")
        reproduce(load_experiment(TINY_EXPERIMENT, "quick", over), out, workers=1, progress=False)
        runs[label] = out
    return runs


def main(argv: list[str] | None = None) -> int:
    """The command line (``--help``); returns the exit status."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=_labelled, action="append", default=[],
                    help="LABEL=DIR, a finished run folder (twice or more; first = the baseline)")
    ap.add_argument("--tiny", action="store_true",
                    help="study two tiny runs made first under --out/tiny (the smoke test)")
    ap.add_argument("--seed", type=int, default=0, help="the training seed (default 0)")
    ap.add_argument("--out", type=Path, required=True, help="the study folder")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    runs = dict(args.run)
    if len(runs) != len(args.run):
        ap.error("--run: each LABEL once")
    if args.tiny:
        runs = tiny_runs(args.out / "tiny")
    if len(runs) < 2:
        ap.error("--run: give two labelled run folders, e.g. --run quick=DIR --run converged=DIR")
    try:
        study = swap_study(runs, args.out, args.seed, args.workers, not args.no_progress)
    except ValueError as err:
        print(f"swap_models.py: error: {err}", file=sys.stderr)
        return 2
    print("\n".join(swap_markdown(study)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
