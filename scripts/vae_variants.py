r"""Which generative model? VAE variants of one finished run, through the experiment's stages.

Runs :func:`ppl_ood.experiment.variants.variant_study` (its module docstring says what a
variant is): one finished run folder of ``ppl-ood reproduce`` (the base run), its ``[vae]``
table changed per variant (:data:`~ppl_ood.experiment.variants.VARIANTS`), its predictors
copied, each variant's VAE trained by the run's own training stage (or reused where its
training settings equal another's), then the run's own prediction stage and report;
``variants.json`` (sealed) in ``--out``, one run folder per variant beside it, the choice of
the fixed selection rule (validation columns only). Interrupted, it resumes with finished
files kept. ``scripts/generative_page.py --variants STUDY`` writes the tables.

Usage (after ``ppl-ood reproduce textures --preset converged --out runs/textures-converged``)::

    python scripts/vae_variants.py --base runs/textures-converged --seed 0 \
        --out runs/variants/textures
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ppl_ood.experiment.variants import VARIANTS, variant_study, variants_markdown

#: The variants of ``--tiny`` unless ``--variants`` names others: one trained VAE, two reused.
TINY_VARIANTS = "default,gaussian-fixed,decode-mean"


def tiny_base(work: Path) -> Path:
    """A tiny finished run of the tiny experiment (the smoke test's base run)."""
    from ppl_ood.experiment import load_experiment, reproduce
    from ppl_ood.testing import TINY_EXPERIMENT, TINY_RUN

    over = {**TINY_RUN, "encoders": ["none", "amortized"], "drive_envs": [],
            "families": ["deterministic", "bbb"], "recon_families": [],
            "vae": {"epochs": 1}}  # fmt: skip
    reproduce(load_experiment(TINY_EXPERIMENT, "quick", over), work, workers=1, progress=False)
    return work


def main(argv: list[str] | None = None) -> int:
    """The command line (``--help``); returns the exit status."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, default=None, help="a finished run folder (the base run)")
    ap.add_argument("--out", type=Path, required=True, help="the study folder")
    ap.add_argument("--seed", type=int, default=0, help="the training seed (default 0)")
    ap.add_argument("--variants", default=None,
                    help=f"comma-separated variants (default all: {','.join(VARIANTS)})")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--tiny", action="store_true",
                    help="study a tiny base run made first under --out/tiny-base (smoke test)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    names = None if args.variants is None else [v for v in args.variants.split(",") if v]
    if args.tiny:
        if args.base is None:
            args.base = tiny_base(args.out / "tiny-base")
        names = names or TINY_VARIANTS.split(",")
    if args.base is None:
        ap.error("--base: give a finished run folder of `ppl-ood reproduce`, or --tiny")
    try:
        study = variant_study(args.base, args.out, names, args.seed, args.workers,
                              not args.no_progress)  # fmt: skip
    except ValueError as err:
        print(f"vae_variants.py: error: {err}", file=sys.stderr)
        return 2
    print("\n".join(variants_markdown(study)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
