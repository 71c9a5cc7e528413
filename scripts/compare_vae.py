r"""Which VAE keeps the scene? Train and compare VAE settings on validation data.

Runs :func:`ppl_ood.experiment.compare_vae.compare_vaes` (see its module docstring for the
criteria): one VAE per setting on an experiment's training environments, with its seeded split
and early stopping; validation NLL and the task fidelity of the reconstructions; a test set for
information; the report (``comparison.md``, ``comparison.json``, ``reconstructions.png``,
``convergence.png``) in ``--out``. Interrupted, it resumes with the finished settings kept.

Usage (after ``ppl-ood reproduce textures --out runs/textures-quick``)::

    python scripts/compare_vae.py --train runs/textures-quick/data/textures/train_{a,b,c}.h5 \
        --judge runs/textures-quick/seed_0/checkpoints/deterministic \
        --test runs/textures-quick/data/textures/test.h5 --out runs/vae-compare/textures
    python scripts/compare_vae.py --train runs/obstacles-quick/data/obstacles/train.h5 \
        --judge runs/obstacles-quick/seed_0/checkpoints/deterministic \
        --test runs/obstacles-quick/data/obstacles/test_cones.h5 --focus-kind cone \
        --out runs/vae-compare/obstacles
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from ppl_ood.experiment.compare_vae import SETTINGS, compare_vaes


def _tiny_inputs(work: Path) -> dict:
    """Tiny obstacles data and a 1-epoch judge, made through the CLI (the smoke test).

    The dense variant of obstacles, so that 48 motions hold crashes.
    """
    cli = [sys.executable, "-m", "ppl_ood.cli"]

    def run(*args: str) -> None:
        subprocess.run([*cli, *args, "--no-progress"], check=True, capture_output=True)

    data = work / "data"
    for env in ("train", "test_cones"):
        run("generate", "--scenario", "obstacles_dense", "--env", env, "--motions", "48", "--out",
            str(data))  # fmt: skip
    train = [str(data / "obstacles_dense" / "train.h5")]
    run("train", "predictor", "--family", "deterministic", "--data", *train, "--epochs", "1",
        "--out", str(work / "judge"))  # fmt: skip
    return {"train": train, "judge": str(work / "judge"),
            "test": [str(data / "obstacles_dense" / "test_cones.h5")]}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, run the comparison, print the table."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--train", nargs="+", help="training motions files")
    p.add_argument("--judge", help="predictor checkpoint trained on raw images")
    p.add_argument("--out", required=True, help="run folder (checkpoints and the report)")
    p.add_argument("--test", nargs="*", default=None, help="a test set's motions files")
    p.add_argument("--focus-kind", default=None, help="also the test crashes into this kind")
    p.add_argument("--settings", nargs="*", default=list(SETTINGS), help="settings compared")
    p.add_argument("--epochs", type=int, default=30, help="most epochs (30)")
    p.add_argument("--patience", type=int, default=3, help="early-stopping patience (3)")
    p.add_argument("--precision", default="fp32", choices=("fp32", "bf16"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--test-motions", type=int, default=1000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--tiny", action="store_true", help="tiny data and VAEs, 1 epoch (seconds)")
    a = p.parse_args(argv)
    if a.tiny:
        tiny = _tiny_inputs(Path(a.out) / "tiny")
        a.train, a.judge, a.test = tiny["train"], tiny["judge"], tiny["test"]
        a.focus_kind, a.epochs, a.settings = "cone", 1, a.settings[:2]
    elif not a.train or not a.judge:
        p.error("--train and --judge are required (or --tiny)")
    unknown = [s for s in a.settings if s not in SETTINGS]
    if unknown:
        p.error(f"--settings: unknown {unknown}; valid: {', '.join(SETTINGS)}")
    report = compare_vaes(
        a.train, a.judge, a.out, test_files=a.test, focus_kind=a.focus_kind,
        settings={s: SETTINGS[s] for s in a.settings}, epochs=a.epochs, patience=a.patience,
        precision=a.precision, seed=a.seed, test_motions=a.test_motions, workers=a.workers,
        extra_options={"channels": [4, 4, 4], "latent_dim": 4} if a.tiny else None,
        nll_samples=4 if a.tiny else 64, samples=4 if a.tiny else 16,
    )  # fmt: skip
    print(open(f"{a.out}/comparison.md").read())
    print(f"chosen: {report['choice']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
