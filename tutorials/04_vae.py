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
# can be explained by latents and then *decoded* into images x that look like training
# images: in-distribution analogues of x*. The predictor only ever reads those analogues.
#
# The VAE is trained by maximising the ELBO over the training images,
#
#     log p(x*) >= E_q(z|x*)[log p(x* | z)] - KL(q(z | x*) || p(z)),
#
# with an encoder q(z | x*) (a Gaussian) amortised over images. In Pyro the VAE's `model`
# samples z and observes x*; its `guide` is the encoder; SVI maximises the ELBO. Its negative
# log-likelihood -log p(x*) (estimated by importance sampling with K draws from q, the IWAE
# bound) is the "NLL" baseline of the paper: how unlikely an image is under the training
# distribution, a task-unaware novelty score.

# %%
import inspect

import numpy as np
import torch

from ppl_ood.experiment import TRAIN_SET
from ppl_ood.figures import nll_histogram_figure, reconstructions_figure
from ppl_ood.inference.predictive import images_from_uint8
from ppl_ood.models.io import load_vae
from ppl_ood.models.vae import VAE
from ppl_ood.tutorial import chapter
from ppl_ood.workflow import read_rows

tut = chapter("04_vae")
run = tut.run()
vae = load_vae(run.checkpoint(0, "vae"))
print(inspect.getsource(VAE.model))
print(inspect.getsource(VAE.guide))

# %% [markdown]
# ## Reconstructions
#
# Each column: an image x* on top, then decoded samples x ~ p(x | z), z ~ q(z | x*). Training
# images come back much as they were. Under the unseen dark ceiling the decoded images get a
# ceiling like the training ones: the VAE explains the image by the familiar scenes it knows.

# %%
sets = [TRAIN_SET, "test_dark_ceiling", "test_all"]
n_img, n_rec = 3, 3
images, recons, labels = [], [], []
for s in sets:
    files, idx = run.eval_indices(s, 0)
    x = images_from_uint8(read_rows(files, idx[:n_img])["images"])  # (n, 3, 36, 64)
    with torch.no_grad():
        torch.manual_seed(0)
        loc, scale = vae.encode(x)
        z = loc + scale * torch.randn(n_rec, *loc.shape)  # (K, n, D)
        rec = vae.sample_x(z.reshape(-1, z.shape[-1])).clamp(0, 1).reshape(n_rec, *x.shape)
    images.append(x.permute(0, 2, 3, 1).numpy())
    recons.append(rec.permute(1, 0, 3, 4, 2).numpy())  # (n, K, 36, 64, 3)
    labels += [f"{s} {k + 1}" for k in range(n_img)]
fig = reconstructions_figure(np.concatenate(images), np.concatenate(recons), labels,
                             groups=[s for s in sets for _ in range(n_img)])
tut.show(fig, "reconstructions")

# %% [markdown]
# The ceiling is the top rows of the image. A number for the picture above: the mean
# brightness of the top rows of x*, of its decoded analogues (their mean, z = the encoder's
# mean), and of the training images.

# %%
top = slice(0, 6)  # the top 6 of 36 rows: ceiling in every environment


def ceiling(x):
    """Mean brightness of the top rows, per image: (N, 3, 36, 64) -> (N,)."""
    return x[:, :, top, :].mean(dim=(1, 2, 3))


bright = {}
for s in (TRAIN_SET, "test_dark_ceiling"):
    files, idx = run.eval_indices(s, 0)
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
