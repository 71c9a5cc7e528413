"""Benchmark: the sampled encoder posteriors p(z | x*), SMC against HMC, on the same images.

For a batch of images (64 by default) of a trained VAE, one thread:

* ``smc`` (``ppl_ood.inference.smc``): 100 draws per image, R independent runs (4 by default,
  seeds 0..R-1). Figures: seconds per image of one run, gradient evaluations per particle,
  temperatures, acceptance, and the rank-normalised R-hat per image with the runs as chains
  (arviz; target: below 1.05 on 95 % of the images), beside the same R-hat of independent
  Gaussian draws of the same shape (the statistic's floor at this many draws), and the spread of
  log p(x*) between runs;
* the same under bf16 autocast: seconds, and how far its draws and log p(x*) are from fp32's
  (R-hat with the fp32 runs as the other chains);
* ``hmc`` (``ppl_ood.inference.mcmc``, the settings of ``--part mcmc``: 4 chains x 50 draws, 100
  kept) on the first 16 of the same images (``PPL_OOD_BENCH_ENCODER_HMC_IMAGES``; it takes about
  20 s per image, and its batched time per image is flat from 16 images up): seconds per image
  and its R-hat: the baseline of the ratio.
* log p(x*) from SMC against the importance-sampled (IWAE, K = 100) estimate of the VAE.

Models: ``PPL_OOD_BENCH_VAE`` and ``PPL_OOD_BENCH_DATA`` (or ``--vae``/``--data`` of
``bench_models.py``); ``PPL_OOD_BENCH_ENCODER_IMAGES`` and ``_RUNS`` change the image count and
the number of runs; ``PPL_OOD_BENCH_ENCODER_HMC=0`` skips the HMC baseline.
"""

from __future__ import annotations

import os
import time

import torch
from _bench_common import on_one_thread  # sibling module: scripts/ is on sys.path
from _bench_mcmc import _setup

from ppl_ood.inference.mcmc import mcmc_encoder_posterior
from ppl_ood.inference.smc import smc_encoder_posterior, smc_r_hat


def run(tiny: bool) -> dict:
    """The figures above; ``tiny`` finishes in seconds (random tiny VAE, noise images)."""
    return on_one_thread(_run, tiny)


def _share(r: torch.Tensor, below: float = 1.05) -> float:
    return float((r < below).float().mean())


def _run(tiny: bool) -> dict:
    env = os.environ.get
    num_images = 4 if tiny else int(env("PPL_OOD_BENCH_ENCODER_IMAGES", "64"))
    num_runs = 2 if tiny else int(env("PPL_OOD_BENCH_ENCODER_RUNS", "4"))
    draws = 10 if tiny else 100
    vae, images, source, image_source = _setup(tiny, num_images)
    opts = {"mode_steps": 10} if tiny else {}
    runs, records = [], []
    for seed in range(num_runs):
        res = smc_encoder_posterior(vae, images, num_samples=draws, seed=seed, **opts)
        runs.append(res.samples)
        records.append(res)
    r_hat = smc_r_hat(runs)
    g = torch.Generator().manual_seed(0)
    floor = smc_r_hat(torch.randn((num_runs, *runs[0].shape), generator=g))
    log_z = torch.stack([r.log_evidence for r in records])  # (R, B)
    first = records[0]
    out = {
        "models": source,
        "images": image_source,
        "threads": 1,
        "num_images": num_images,
        "draws_per_image": draws,
        "smc": {
            "config": first.config,
            "seconds_per_image": sum(r.seconds_per_image for r in records) / num_runs,
            "evaluations_per_particle": max(r.evaluations for r in records),
            "temperatures_median": float(first.num_temperatures.float().median()),
            "temperatures_max": int(first.num_temperatures.max()),
            "accept_rate_mean": float(first.accept_rate.mean()),
            "unique_share_mean": float(first.unique.mean()),
            "runs": num_runs,
            "r_hat_median": float(r_hat.median()),
            "r_hat_max": float(r_hat.max()),
            "share_images_r_hat_below_1_05": _share(r_hat),
            "iid_floor_share_below_1_05": _share(floor),
            "iid_floor_r_hat_median": float(floor.median()),
            "log_evidence_sd_between_runs_median": float(log_z.std(0).median()),
            "r_hat_method": "rank-normalised split R-hat (arviz), runs as chains, max over dims",
        },
        "target_seconds_per_image": 1.0,
    }
    with torch.no_grad():
        iwae = -vae.nll(images, num_samples=10 if tiny else 100)  # (B,)
    out["smc"]["log_evidence_minus_iwae_median"] = float((log_z.mean(0) - iwae).median())
    # bf16 autocast of the decoder passes: speed, and agreement with the fp32 runs
    bf = smc_encoder_posterior(
        vae, images, num_samples=draws, seed=100, precision="bf16", **opts
    )
    mixed = smc_r_hat([*runs[:num_runs - 1], bf.samples])
    out["smc_bf16"] = {
        "seconds_per_image": bf.seconds_per_image,
        "speedup_over_fp32": out["smc"]["seconds_per_image"] / bf.seconds_per_image,
        "r_hat_with_fp32_runs_median": float(mixed.median()),
        "share_images_r_hat_below_1_05_with_fp32_runs": _share(mixed),
        "log_evidence_minus_fp32_median": float((bf.log_evidence - log_z.mean(0)).median()),
    }
    if env("PPL_OOD_BENCH_ENCODER_HMC", "1") != "0":
        k = min(num_images, int(env("PPL_OOD_BENCH_ENCODER_HMC_IMAGES", "16")))
        t0 = time.perf_counter()
        hmc = mcmc_encoder_posterior(
            vae, images[:k], num_samples=draws, num_chains=4, draws_per_chain=5 if tiny else 50,
            warmup_steps=20 if tiny else 100, mode_steps=10 if tiny else 300,
            num_starts=2 if tiny else 6, trajectory_length=1.5, target_accept=0.7, seed=0,
        )  # fmt: skip
        hmc_seconds = (time.perf_counter() - t0) / k
        out["hmc"] = {
            "config": hmc.config,
            "num_images": k,
            "seconds_per_image": hmc_seconds,
            "r_hat_median": float(hmc.r_hat.median()),
            "share_images_r_hat_below_1_05": _share(hmc.r_hat),
            "r_hat_method": "rank-normalised split R-hat (arviz), 4 chains, max over dims",
        }
        out["smc_speedup_over_hmc"] = hmc_seconds / out["smc"]["seconds_per_image"]
        # Do the two samplers agree? R-hat with the HMC chains' draws as one more chain.
        out["smc_vs_hmc_r_hat_median"] = float(
            smc_r_hat([*(r[:k] for r in runs), hmc.samples]).median()
        )
    return out


if __name__ == "__main__":  # pragma: no cover
    import json
    import sys

    print(json.dumps(run(tiny="--tiny" in sys.argv), indent=2))
