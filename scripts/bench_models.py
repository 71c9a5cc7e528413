"""Benchmarks of the probabilistic core (issue 3, item 11): speed as ratios, not seconds.

Three questions, each answered by a ratio measured against a baseline *in the same run*:

* ``svi``: is one Pyro SVI step of each Bayesian family about as fast as the same step written
  in plain PyTorch? (target: at most 1.2x).
* ``decision``: one decision as the paper makes it (encode x*, 100 latent samples, decode,
  predictor with its weight samples, mean and std of the time to collision; McAllister et al.
  2019, Sec. III-D) on one thread, against the time its floating-point operations need at this
  machine's measured fp32 matmul rate (target: at least 50 % of that rate); and a bf16 mode.
* ``mcmc``: seconds per image for 100 NUTS/HMC posterior samples of the encoder posterior
  p(z | x*) after warm-up, with R-hat below 1.05 and no divergences, many images at once
  (target: at most 5 s per image).
* ``encoder``: the SMC encoder posterior against that HMC on the same 64 images: seconds per
  image for 100 draws (target: at most 1 s), R-hat over 4 independent runs (target: below
  1.05 on 95 % of the images), its bf16 mode, and log p(x*) against the IWAE estimate.

Usage::

    python scripts/bench_models.py --part all --out runs/bench_models.json
    python scripts/bench_models.py --part svi --tiny     # seconds, for the test suite
    python scripts/bench_models.py --part decision --vae runs/vae \
        --predictor runs/bbb runs/bootstrap --data runs/data/textures/test.h5

The parts live in ``scripts/_bench_svi.py``, ``scripts/_bench_decision.py``,
``scripts/_bench_mcmc.py`` and ``scripts/_bench_encoder.py``; each exposes
``run(tiny: bool) -> dict``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from pathlib import Path

PARTS = {
    "svi": "_bench_svi",
    "decision": "_bench_decision",
    "mcmc": "_bench_mcmc",
    "encoder": "_bench_encoder",
}


def main(argv: list[str] | None = None) -> int:
    """Run the chosen benchmark parts and print (and optionally write) their figures."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--part", default="all", choices=[*PARTS, "all"])
    parser.add_argument("--tiny", action="store_true", help="tiny sizes (smoke test, seconds)")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    parser.add_argument("--vae", help="trained VAE checkpoint folder (decision, mcmc)")
    parser.add_argument(
        "--predictor", nargs="+", default=[], help="trained family checkpoint folders (decision)"
    )
    parser.add_argument("--data", help="motions file FILE.h5 whose images are used")
    parser.add_argument("--mcmc-images", type=int, help="images processed together (mcmc)")
    args = parser.parse_args(argv)
    # The part modules read these (without them they use randomly initialised models).
    for value, var in [
        (args.vae, "PPL_OOD_BENCH_VAE"),
        (os.pathsep.join(args.predictor), "PPL_OOD_BENCH_PREDICTOR"),
        (args.data, "PPL_OOD_BENCH_DATA"),
        (args.mcmc_images, "PPL_OOD_BENCH_MCMC_IMAGES"),
    ]:
        if value:
            os.environ[var] = str(value)

    import torch

    torch.set_num_threads(1)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    names = list(PARTS) if args.part == "all" else [args.part]
    results = {}
    for name in names:
        module = importlib.import_module(PARTS[name])
        results[name] = module.run(tiny=args.tiny)
        print(f"== {name}\n{json.dumps(results[name], indent=2)}", flush=True)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
