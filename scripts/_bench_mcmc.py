"""Benchmark: MCMC for the encoder posterior p(z | x*), many images at once.

The paper (McAllister et al., ICRA 2019, section III-B) encodes a test image with the VAE's
recognition network q(z | x*) and remarks that "alternative approximate inference methods, such
as sampling" could avoid its errors on out-of-distribution inputs. This script times that
alternative: Hamiltonian Monte Carlo on p(z) p_theta(x* | z) (``ppl_ood.inference.mcmc``: batched
chains, per-chain step sizes, a Laplace (dense) preconditioner per image), and reports the
seconds per image for 100 posterior samples after warm-up together with the diagnostics that
make those samples trustworthy: rank-normalised split-chain R-hat (target < 1.05), bulk ESS and
divergent transitions (target 0). Four chains per image run as one tensor dimension; R-hat and
ESS use all 4 x 50 post-warm-up draws and the 100 samples kept are every other draw of each
chain (with only 100 draws the max over 32 latent dims of split R-hat exceeds 1.05 for about
half of the images even for independent draws: the diagnostic needs more draws than are kept,
and the time counts all of them). The baseline in the same run is the same kernel on a single
image, so the ratio shows what batching buys. ``PPL_OOD_BENCH_MCMC_IMAGES``, ``_DRAWS``,
``_WARMUP`` and ``_TRAJECTORY`` change the image count, draws per chain, warm-up and
integration time.

It also measures how far the amortized encoder is from the sampled posterior (its std relative
to the posterior std, and the distance of its mean in posterior stds), the "amortization gap"
that motivates the MCMC option.

Models: ``PPL_OOD_BENCH_VAE`` (a VAE checkpoint folder) and ``PPL_OOD_BENCH_DATA`` (a motions
file) select a trained VAE and real images; otherwise a random-initialised VAE on noise images
(timings are then indicative only; the result says which).
"""

from __future__ import annotations

import os

import torch
from _bench_common import on_one_thread  # sibling module: scripts/ is on sys.path

from ppl_ood.inference.mcmc import mcmc_encoder_posterior


def _setup(tiny: bool, num_images: int):
    from ppl_ood.models.vae import VAE

    vae_dir = os.environ.get("PPL_OOD_BENCH_VAE")
    data = os.environ.get("PPL_OOD_BENCH_DATA")
    if vae_dir and not tiny:
        from ppl_ood.models.io import load_vae

        vae, source = load_vae(vae_dir), "trained checkpoint"
    else:
        torch.manual_seed(0)
        vae = VAE(latent_dim=4, channels=(4, 8, 8)) if tiny else VAE()
        source = "tiny random init" if tiny else "random init (paper sizes)"
    if data and not tiny:
        from ppl_ood.data.loader import load_motions

        images, image_source = load_motions(data).images[:num_images], "data file"
    else:
        g = torch.Generator().manual_seed(0)
        images = torch.randint(0, 256, (num_images, 3, 36, 64), generator=g).float() / 255
        image_source = "noise"
    for p in vae.parameters():
        p.requires_grad_(False)
    return vae.eval(), images, source, image_source


def run(tiny: bool) -> dict:
    """Seconds per image for 100 post-warm-up samples; ``tiny`` finishes in a few seconds."""
    return on_one_thread(_run, tiny)


def _run(tiny: bool) -> dict:
    num_images = 4 if tiny else int(os.environ.get("PPL_OOD_BENCH_MCMC_IMAGES", "16"))
    # 4 chains x 50 draws, R-hat and ESS on all 200 draws, 100 kept (every other draw): with
    # 100 draws in all, split R-hat's max over 32 dims exceeds 1.05 for about half of the images
    # even for independent draws, so the diagnostic needs more draws than are kept.
    opts = {
        "num_samples": 10 if tiny else 100,
        "draws_per_chain": 5 if tiny else int(os.environ.get("PPL_OOD_BENCH_MCMC_DRAWS", "50")),
        "warmup_steps": 20 if tiny else int(os.environ.get("PPL_OOD_BENCH_MCMC_WARMUP", "100")),
        "num_chains": 4,
        "mode_steps": 20 if tiny else 300,
        "num_starts": 2 if tiny else 6,
        "trajectory_length": float(os.environ.get("PPL_OOD_BENCH_MCMC_TRAJECTORY", "1.5")),
        "target_accept": 0.7,
        "seed": 0,
    }
    vae, images, source, image_source = _setup(tiny, num_images)
    res = mcmc_encoder_posterior(vae, images, **opts)
    single_seconds = mcmc_encoder_posterior(vae, images[:1], **opts).seconds
    with torch.no_grad():
        loc, scale = vae.encode(images)  # (B, D)
    post_mean, post_std = res.samples.mean(1), res.samples.std(1)  # (B, D)
    d = res.to_dict()
    return {
        "models": source,
        "images": image_source,
        "threads": 1,
        "num_images": num_images,
        "config": d["config"],
        "kept_samples_per_image": opts["num_samples"],
        "diagnosed_draws_per_image": opts["num_chains"] * opts["draws_per_chain"],
        "seconds_per_image_batched": res.seconds_per_image,
        "seconds_per_image_single": single_seconds,
        "batching_speedup": single_seconds / res.seconds_per_image,
        "target_seconds_per_image": 5.0,
        "r_hat_max": d["r_hat_max"],
        "r_hat_median": float(res.r_hat.median()),
        "fraction_images_r_hat_below_1_05": float((res.r_hat < 1.05).float().mean()),
        "ess_bulk_min": d["ess_min"],
        "ess_bulk_median_of_image_minima": float(res.ess.median()),
        "divergences_total": d["divergences_total"],
        "step_size_median": float(res.step_size.median()),
        "accept_rate_mean": float(res.accept_rate.mean()),
        "encoder_std_over_posterior_std_median": float((scale / post_std).median()),
        "encoder_mean_offset_in_posterior_stds_median": float(
            ((loc - post_mean).abs() / post_std).median()
        ),
        "r_hat_method": d["r_hat_method"],
    }


if __name__ == "__main__":  # pragma: no cover
    import json
    import sys

    print(json.dumps(run(tiny="--tiny" in sys.argv), indent=2))
