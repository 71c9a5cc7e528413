# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 4. The VAE: z -> x*, z -> x
#
# The paper's idea (Sec. III-A, III-C): learn a generative model of the *training* images,
# a VAE with latents z ~ N(0, I) and a decoder p(x | z), so that an unfamiliar test image x*
# can be explained by latents and then *decoded* into images x meant to resemble training
# images: in-distribution analogues of x*. The predictor only ever reads those analogues.
#
# The VAE is trained on the training images x only, by maximising the ELBO,
#
#     log p(x) >= E_q(z|x)[log p(x | z)] - KL(q(z | x) || p(z)),
#
# averaged over the training images, with an encoder q(z | x) (a Gaussian) amortised over
# images. In Pyro the VAE's `model` samples z and observes a training image x; its `guide` is
# the encoder; SVI maximises the ELBO. At test time the same encoder is applied to an image x*
# it never saw, q(z | x*), and the decoder turns those z into analogues x. The VAE's negative
# log-likelihood -log p(x*) of a test image (estimated by importance sampling with K draws
# from q(z | x*), the IWAE bound) is the "NLL" baseline of the paper: how unlikely an image is
# under the training distribution, a task-unaware novelty score.
#
# **Learning goals.** After this chapter you can
# * train a VAE with an explicit Pyro SVI loop and read its ELBO curve;
# * tell sampled decodings (per-pixel noise) from mean decodings, and measure the noise's share of
#   the TTC spread;
# * read the VAE's NLL as a novelty score.

# %%
import inspect
import time
from pathlib import Path

import numpy as np
import pyro
import torch
from pyro.infer import SVI

from ppl_ood.data.loader import split_indices
from ppl_ood.data.storage import num_motions
from ppl_ood.experiment import TRAIN_SET
from ppl_ood.figures import nll_histogram_figure, reconstructions_figure
from ppl_ood.figures.common import new_figure
from ppl_ood.inference.batched import predict_motions
from ppl_ood.inference.predictive import images_from_uint8
from ppl_ood.models.elbo import MeanField_ELBO
from ppl_ood.models.io import load_family, load_vae
from ppl_ood.models.vae import VAE
from ppl_ood.tutorial import chapter
from ppl_ood.workflow import read_rows

tut = chapter("04_vae")
run = tut.run()
vae = load_vae(tut.checkpoint("vae"))
print(inspect.getsource(VAE.model))
print(inspect.getsource(VAE.guide))

# %% [markdown]
# ## Training a VAE on screen
#
# The run's VAE was trained by `ppl_ood.inference.svi.train_vae`; here is the same training, on
# screen and small: a VAE of the same class (the `model` and `guide` printed above, the run's
# pixel likelihood), with fewer latents and filters, trained for a few epochs on a few hundred
# training images by an explicit Pyro SVI loop. Each `svi.step` takes a minibatch, runs the
# guide (the encoder draws z), replays the model with those z (the decoder scores the images),
# estimates the negative ELBO and takes one Adam step on encoder and decoder together. The
# objective is the run's, `TraceMeanField_ELBO` (`MeanField_ELBO`, a lean copy): Pyro's
# `Trace_ELBO` with the Gaussian KL of z computed in closed form. `num_data` scales a minibatch to
# the whole training set (the plate's subsampling), so the loss is of the whole set. After each
# epoch the negative ELBO per image of held-out training images (the run's validation motions,
# which neither VAE trained on) is recorded.

# %%
files = run.train_files()
train_pool, val_pool = split_indices(sum(num_motions(Path(f)) for f in files),
                                     run.cfg.val_fraction, tut.seed)  # the run's own split
rng = np.random.default_rng(0)
pick = {"train": tut.pick(600, 32), "held_out": tut.pick(100, 8)}
x_small = {name: images_from_uint8(read_rows(files, np.sort(rng.choice(
    pool, min(k, len(pool)), replace=False)))["images"])
    for (name, k), pool in zip(pick.items(), (train_pool, val_pool), strict=True)}
torch.manual_seed(tut.seed)
pyro.set_rng_seed(tut.seed)
small = VAE(**(run.cfg.vae_config() | {"latent_dim": 8, "channels": (8, 16, 32),
                                       "pyro_name": "small_vae"}))
elbo = MeanField_ELBO()
svi = SVI(small.model, small.guide, pyro.optim.Adam({"lr": 2e-3}), elbo)


def held_out_loss(v, x):
    """The negative ELBO per image of ``x`` under VAE ``v`` (one draw of z per image)."""
    with torch.no_grad():
        return float(elbo.loss(v.model, v.guide, x)) / len(x)


n_train, epochs, batch = len(x_small["train"]), tut.pick(6, 1), 32
history = {"train": [], "held_out": [held_out_loss(small, x_small["held_out"])]}
t0 = time.perf_counter()
for epoch in range(epochs):
    total, steps = 0.0, 0
    for rows in torch.randperm(n_train).split(batch):
        total += svi.step(x_small["train"][rows], num_data=n_train)  # the whole set's loss
        steps += 1
    history["train"].append(total / steps / n_train)  # per image
    history["held_out"].append(held_out_loss(small, x_small["held_out"]))
    tut.say(f"epoch {epoch + 1}: negative ELBO per image {history['train'][-1]:.0f} nats "
            f"(training, mean over the epoch's steps), {history['held_out'][-1]:.0f} held out")
seconds_small = time.perf_counter() - t0
n_params = sum(p.numel() for p in small.parameters())
n_params_run = sum(p.numel() for p in vae.parameters())
tut.say(f"{n_params:,} parameters (the run's VAE: {n_params_run:,}), {n_train} training "
        f"images, {epochs} epochs, {seconds_small:.1f} s")
fig = new_figure(4.0, 2.6, layout="constrained")
ax = fig.add_subplot(1, 1, 1)
ax.plot(range(1, epochs + 1), history["train"], "o-", label="training (over the epoch)")
ax.plot(range(epochs + 1), history["held_out"], "s-", label="held out (after the epoch)")
ax.set_xlabel("epoch (0: untrained)", fontsize=8)
ax.set_ylabel("negative ELBO per image (nats)", fontsize=8)
ax.legend(fontsize=7)
tut.show(fig, "small_vae_elbo")
run_loss = held_out_loss(vae, x_small["held_out"])
tut.say(f"the run's VAE on the same held-out images: {run_loss:.0f} nats per image")
tut.claim("the on-screen VAE's held-out negative ELBO is lower after the last epoch than after "
          "the first", history["held_out"][-1] < history["held_out"][1],
          held_out=history["held_out"])
tut.claim("the run's VAE (more images, latents and epochs) has a lower held-out negative ELBO "
          "than the on-screen one", run_loss < history["held_out"][-1],
          run_vae=run_loss, on_screen=history["held_out"][-1])

# %% [markdown]
# What the on-screen VAE has learnt in those seconds: held-out images (top) and the mean
# decoding at the encoder's mean (below), beside the run's VAE's mean decoding of the same.

# %%
n_show = 6
x_show = x_small["held_out"][:n_show]
with torch.no_grad():
    dec = [v.decode_mean(v.encode(x_show)[0]) for v in (small, vae)]  # (n, 3, 36, 64) each
fig = reconstructions_figure(x_show.permute(0, 2, 3, 1).numpy(),
                             torch.stack(dec, 1).permute(0, 1, 3, 4, 2).numpy(),
                             [f"held out {k + 1}" for k in range(len(x_show))])
for ax in fig.axes:
    label = {"recon. 1": "on screen", "recon. 2": "run's VAE"}.get(ax.get_ylabel())
    if label:
        ax.set_ylabel(label, fontsize=8)
tut.show(fig, "small_vae_reconstructions")

# %% [markdown]
# ## Reconstructions
#
# Each column: an image x* on top, then decoded samples x ~ p(x | z), z ~ q(z | x*), and in
# the last row the *mean decoding*, the mean of p(x | z) at z = the encoder's mean. The
# sampled decodings carry independent per-pixel colour noise: the pixel likelihood p(x | z)
# treats every pixel as independent given z, and a sample draws each one. The mean decoding
# is the smooth analogue, and it is where the scene the VAE reconstructs can be seen: training
# images come back much as they were; under the unseen dark ceiling the mean decoding gets a
# lighter ceiling, nearer the training ones (measured below). The predictor reads the *sampled*
# decodings, noise included.

# %%
sets = [TRAIN_SET, "test_dark_ceiling", "test_all"]
n_img, n_rec = 3, 3
images, recons, labels = [], [], []
for s in sets:
    files, idx = tut.eval_indices(s)
    x = images_from_uint8(read_rows(files, idx[:n_img])["images"])  # (n, 3, 36, 64)
    with torch.no_grad():
        torch.manual_seed(tut.seed)
        loc, scale = vae.encode(x)
        z = loc + scale * torch.randn(n_rec, *loc.shape)  # (K, n, D)
        rec = vae.sample_x(z.reshape(-1, z.shape[-1])).clamp(0, 1).reshape(n_rec, *x.shape)
        mean_dec = vae.decode_mean(loc)[None]  # (1, n, 3, 36, 64): the mean decoding
    images.append(x.permute(0, 2, 3, 1).numpy())
    recons.append(torch.cat([rec, mean_dec]).permute(1, 0, 3, 4, 2).numpy())  # (n, K+1, ...)
    labels += [f"{s} {k + 1}" for k in range(n_img)]
fig = reconstructions_figure(np.concatenate(images), np.concatenate(recons), labels,
                             groups=[s for s in sets for _ in range(n_img)])
for ax in fig.axes:  # the last row is the mean decoding, not a sample
    if ax.get_ylabel() == f"recon. {n_rec + 1}":
        ax.set_ylabel("mean dec.", fontsize=8)
tut.show(fig, "reconstructions")

# %% [markdown]
# How noisy the samples are, in a number: the mean absolute difference between a sampled
# decoding and the mean decoding of the same z, per pixel channel (0 to 1), against the mean
# absolute difference between neighbouring pixels of x* itself.

# %%
files, idx = tut.eval_indices(TRAIN_SET)
x = images_from_uint8(read_rows(files, idx[: tut.pick(100, 8)])["images"])
with torch.no_grad():
    torch.manual_seed(tut.seed)
    loc, _ = vae.encode(x)
    noise = float((vae.sample_x(loc) - vae.decode_mean(loc)).abs().mean())
texture = float((x[..., 1:] - x[..., :-1]).abs().mean())
tut.say(f"sampled minus mean decoding: {noise:.3f} per pixel channel on average; neighbouring "
        f"pixels of x* differ by {texture:.3f}")
tut.claim("a sampled decoding differs from its mean decoding by more, per pixel, than "
          "neighbouring pixels of x* differ from each other (the samples are noisier than "
          "the images)", noise > texture, sample_noise=noise, x_star_neighbours=texture)

# %% [markdown]
# The ceiling is the top rows of the image. A number for the picture above: the mean
# brightness of the top rows of x* and of its mean decoding (z = the encoder's mean), in the
# training environments and under the dark ceiling.

# %%
top = slice(0, 6)  # the top 6 of 36 rows: ceiling in every environment


def ceiling(x):
    """Mean brightness of the top rows, per image: (N, 3, 36, 64) -> (N,)."""
    return x[:, :, top, :].mean(dim=(1, 2, 3))


bright = {}
for s in (TRAIN_SET, "test_dark_ceiling"):
    files, idx = tut.eval_indices(s)
    x = images_from_uint8(read_rows(files, idx[: tut.pick(100, 8)])["images"])
    with torch.no_grad():
        x_dec = vae.decode_mean(vae.encode(x)[0]).clamp(0, 1)
    bright[s] = {"x*": float(ceiling(x).mean()), "decoded": float(ceiling(x_dec).mean())}
    tut.say(f"{s:>18}: ceiling brightness of x* {bright[s]['x*']:.3f}, of its decoding "
            f"{bright[s]['decoded']:.3f}")
gap_in = abs(bright["test_dark_ceiling"]["x*"] - bright[TRAIN_SET]["x*"])
gap_out = abs(bright["test_dark_ceiling"]["decoded"] - bright[TRAIN_SET]["x*"])
tut.claim("decoded dark-ceiling images have a ceiling closer to the training ceilings than x*",
          gap_out < gap_in, x_star_gap=gap_in, decoded_gap=gap_out)

# %% [markdown]
# ## The NLL of x*
#
# The run computed the NLL (IWAE, K importance samples) of every evaluated image. Unfamiliar
# images are less likely under the VAE. But the NLL is task-unaware: it flags the dark
# ceiling too, a change that does not move a single wall (less strongly than the changed walls
# and floor, the medians below).

# %%
nll = {s: tut.nll(s)["nll"] for s in run.cfg.eval_sets}
tut.show(nll_histogram_figure(nll, unit="bits/dim", title="VAE NLL of x* per set"), "nll")
med = {s: float(np.median(v)) for s, v in nll.items()}
for s, m in med.items():
    tut.say(f"{s:>18}: median NLL {m:.0f} nats ({m / (36 * 64 * 3 * np.log(2)):.3f} bits/dim)")
tut.claim("every test set's median NLL is above the training environments'",
          all(med[s] > med[TRAIN_SET] for s in run.cfg.test_envs), medians=med)

# %% [markdown]
# ## How much of the predictor's spread is pixel noise
#
# With the VAE in the graph even the deterministic predictor gets a TTC spread (chapter 5):
# its one weight vector reads S different analogues. Two things make the analogues differ:
# the latents z ~ q(z | x*) and the per-pixel noise of the sampled decoding. Reading the mean
# decoding instead (`decode="mean"`) removes the second, so the share of the TTC variance that
# is pixel noise is 1 - var(mean decoding) / var(sampled decoding), averaged over motions
# (chapter 10, exercise 2, asks what this does to crashes averted). On this run it is most of
# the spread: much of what looks like the VAE's uncertainty about the scene is the noise of
# the pixel likelihood.

# %%
det = load_family(tut.checkpoint("deterministic"))
pixel_share = {}
for s in (TRAIN_SET, "test_dark_ceiling"):
    files, idx = tut.eval_indices(s)
    r = read_rows(files, idx[: tut.pick(150, 12)])
    x, a = images_from_uint8(r["images"]), torch.as_tensor(r["actions"])
    var = {d: float(np.mean(predict_motions(vae, det, x, a, num_samples=run.cfg.samples,
                                            decode=d, seed=tut.seed).ttc_std ** 2))
           for d in ("sample", "mean")}
    pixel_share[s] = 1 - var["mean"] / var["sample"]
    tut.say(f"{s:>18}: deterministic + VAE, mean TTC variance {var['sample']:.3g} s^2 with "
            f"sampled decodings, {var['mean']:.3g} s^2 with the mean decoding: pixel noise is "
            f"{100 * pixel_share[s]:.0f} % of the spread")
tut.claim("pixel noise is a large share of the deterministic + VAE spread but not all of it "
          "(between 40 and 100 % of the TTC variance on both sets; how large varies with the "
          "training seed)",
          all(0.4 < v < 1 for v in pixel_share.values()), share=pixel_share)
