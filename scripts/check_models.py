r"""Do the trained models behave as the paper expects on data they have and have not seen?

McAllister et al. (2019, Sec. II-III) start from two observations that this script measures on
checkpoints trained by ``ppl-ood train``:

* a VAE trained on the training environments gives out-of-distribution images (unseen wall and
  floor textures) a higher negative log-likelihood, but the two histograms can overlap;
* a predictor trained on the training environments is confident and wrong on unseen inputs: its
  predictive NLL of the 16 collision labels can be worse than the constant base-rate predictor.

It reports, for the training split, the validation split (the same seeded split the CLI uses)
and a test file: the VAE's importance-sampled NLL (nats per image, and bits per dimension), the
share of test images above the validation 99th percentile, and each predictor's
posterior-predictive NLL per motion beside the base rate's. No threshold or model is tuned here.

Usage::

    python scripts/check_models.py --train data/textures/train_a.h5 data/textures/train_b.h5 \
        data/textures/train_c.h5 --test data/textures/test.h5 --vae ck/vae \
        --predictor ck/deterministic ck/bbb --out check_models.json
    python scripts/check_models.py --tiny --out o.json   # makes tiny data and models (seconds)
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path


def _tiny_setup(work: Path) -> dict:
    """Generate a tiny dataset and train tiny models through the CLI (the smoke test)."""
    cli = [sys.executable, "-m", "ppl_ood.cli"]

    def run(*args: str) -> None:
        subprocess.run([*cli, *args, "--no-progress"], check=True, capture_output=True)

    data = work / "data"
    run("generate", "--scenario", "textures", "--env", "all", "--motions", "40", "--out", str(data))
    train = [str(data / "textures" / f"train_{e}.h5") for e in "abc"]
    run("train", "vae", "--data", *train, "--epochs", "1", "--out", str(work / "vae"))
    run("train", "predictor", "--family", "deterministic", "--data", *train, "--epochs", "1",
        "--out", str(work / "deterministic"))  # fmt: skip
    return {
        "train": train,
        "test": str(data / "textures" / "test.h5"),
        "vae": str(work / "vae"),
        "predictor": [str(work / "deterministic")],
        "nll_images": 16,
        "nll_samples": 4,
    }


def _base_rate_nll(p, y) -> float:
    """NLL per motion (nats, 16 labels) of the constant per-step rate ``p`` (16,)."""
    return float(-(y * p.log() + (1 - y) * (1 - p).log()).sum(1).mean())


def check(args: dict) -> dict:
    """Measure the figures described in the module docstring; return them as a dict."""
    import pyro
    import torch

    from ppl_ood.data.loader import load_motions
    from ppl_ood.inference.svi import predictive_nll
    from ppl_ood.models.io import load_family, load_vae

    torch.set_num_threads(1)
    train, val = load_motions(args["train"]).split(val_fraction=0.1, seed=0)  # the CLI's split
    test = load_motions(args["test"])
    splits = {"train": train, "validation": val, "test": test}
    out: dict = {"inputs": {k: v for k, v in args.items() if k != "out"}}

    if args.get("vae"):
        vae = load_vae(args["vae"])
        gen = torch.Generator().manual_seed(0)
        dims = 3 * 36 * 64
        nll = {}
        with torch.no_grad():
            torch.manual_seed(1)
            for name, m in splits.items():  # a seeded random subset: splits are env-sorted
                idx = torch.randperm(len(m), generator=gen)[: args["nll_images"]]
                nll[name] = vae.nll(m.images[idx], num_samples=args["nll_samples"])  # (n,)
        out["vae_nll"] = {
            name: {
                "mean_nats_per_image": float(v.mean()),
                "bits_per_dim": float(v.mean()) / dims / math.log(2),
                "median_nats_per_image": float(v.median()),
            }
            for name, v in nll.items()
        }
        q99 = nll["validation"].quantile(0.99)
        out["test_share_above_val_q99"] = float((nll["test"] > q99).float().mean())

    rate = train.collided.mean(0).clamp(1e-6, 1 - 1e-6)  # (16,)
    out["predictors"] = {}
    for path in args.get("predictor") or []:
        fam = load_family(path)
        pyro.set_rng_seed(1)
        s = 16 if fam.stochastic else 1
        with torch.no_grad():
            row = {
                name: {
                    "nll_per_motion": predictive_nll(fam, m.images, m.actions, m.collided, s),
                    "base_rate_nll_per_motion": _base_rate_nll(rate, m.collided),
                }
                for name, m in (("validation", val), ("test", test))
            }
        out["predictors"][f"{fam.family_name} ({path})"] = row
    return out


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments, run the check and print (and write) its figures."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train", nargs="+", help="training motions files (the CLI's inputs)")
    parser.add_argument("--test", help="a test motions file (e.g. unseen textures)")
    parser.add_argument("--vae", help="VAE checkpoint folder")
    parser.add_argument("--predictor", nargs="*", default=[], help="family checkpoint folders")
    parser.add_argument("--nll-images", type=int, default=500, help="images per split (500)")
    parser.add_argument("--nll-samples", type=int, default=16, help="importance samples K (16)")
    parser.add_argument("--tiny", action="store_true", help="make tiny data and models first")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    ns = parser.parse_args(argv)
    if ns.tiny:
        work = (ns.out.parent if ns.out else Path.cwd()) / "check_models_tiny"
        args = _tiny_setup(work)
    else:
        if not ns.train or not ns.test:
            parser.error("--train and --test are required (or pass --tiny)")
        args = {
            "train": ns.train,
            "test": ns.test,
            "vae": ns.vae,
            "predictor": ns.predictor,
            "nll_images": ns.nll_images,
            "nll_samples": ns.nll_samples,
        }
    result = check(args)
    print(json.dumps(result, indent=2))
    if ns.out is not None:
        ns.out.parent.mkdir(parents=True, exist_ok=True)
        ns.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
