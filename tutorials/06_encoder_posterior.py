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
# # 6. Amortized vs sampled encoder posterior
#
# The method needs p(z | x*), the posterior over latents of the *test* image. The VAE's
# encoder q(z | x*) is trained on training images only, so on an unfamiliar x* it is itself
# out of distribution, the limitation the paper names (Sec. VI): "the VAE encoder network,
# which itself may not be robust to out-of-distribution inputs", with Markov chain Monte Carlo
# as the suggested remedy (also Sec. III-C).
#
# p(z | x*) ∝ N(z; 0, I) p(x* | z) can be sampled without the encoder. This chapter compares,
# on a few images under the unseen dark ceiling:
#
# * the amortized q(z | x*);
# * HMC (`ppl_ood.inference.mcmc`), several chains per image; R-hat compares the chains: near
#   1 when they agree, larger when they sample different regions;
# * tempered sequential Monte Carlo (`ppl_ood.inference.smc`), which moves particles from a
#   Laplace approximation to the posterior through a ladder of temperatures, and estimates
#   log p(x*) on the way; R-hat here compares independent SMC runs.
#
# **Learning goals.** After this chapter you can
# * sample p(z | x*) with HMC and SMC instead of the amortized q, and compare where they put the
#   mass;
# * judge R-hat against independent draws of the same shape;
# * see the potential U(z) that HMC samples.

# %%
import inspect

import numpy as np
import torch

from ppl_ood.figures.common import new_figure
from ppl_ood.figures.embed import pca
from ppl_ood.inference.hmc import standard_potential
from ppl_ood.inference.mcmc import mcmc_encoder_posterior
from ppl_ood.inference.predictive import images_from_uint8
from ppl_ood.inference.smc import smc_encoder_posterior, smc_r_hat
from ppl_ood.models.io import load_vae
from ppl_ood.tutorial import chapter
from ppl_ood.workflow import read_rows

tut = chapter("06_encoder_posterior")
run = tut.run()
vae = load_vae(tut.checkpoint("vae"))
files, idx = tut.eval_indices("test_dark_ceiling")
n_img = tut.pick(3, 2)
x_star = images_from_uint8(read_rows(files, idx[:n_img])["images"])  # (n, 3, 36, 64)
N = tut.pick(32, 8)

# %%
torch.manual_seed(tut.seed)
with torch.no_grad():
    q_loc, q_scale = vae.encode(x_star)  # (n, D)
    iwae = -vae.nll(x_star, num_samples=tut.pick(100, 4))  # (n,) lower bound on log p(x*)
smc_runs = [smc_encoder_posterior(vae, x_star, num_samples=N, seed=k) for k in range(3)]
hmc = mcmc_encoder_posterior(vae, x_star, num_samples=N, num_chains=4,
                             warmup_steps=tut.pick(40, 5), num_starts=1, seed=tut.seed)
smc_rhat = smc_r_hat([r.samples for r in smc_runs]).numpy()
smc_logp = torch.stack([r.log_evidence for r in smc_runs]).numpy()  # (3, n)
for i in range(n_img):
    tut.say(f"image {i}: IWAE bound {float(iwae[i]):.0f} nats; SMC log p(x*) "
            f"{smc_logp[:, i].mean():.0f} (3 runs, spread {smc_logp[:, i].std():.1f}); "
            f"R-hat: SMC runs {smc_rhat[i]:.3f}, HMC chains {float(hmc.r_hat[i]):.3f}; "
            f"SMC {int(smc_runs[0].num_temperatures[i])} temperatures")
tut.say(f"seconds per image: SMC {smc_runs[0].seconds_per_image:.1f}, "
        f"HMC {hmc.seconds / n_img:.1f}")

# %% [markdown]
# ## Where the three put z
#
# The first two principal components of all draws of one image: q's draws, the SMC draws of
# three runs and the draws of each HMC chain.

# %%
fig = new_figure(3.2 * n_img, 3.0, layout="constrained")
for i in range(n_img):
    q = (q_loc[i] + q_scale[i] * torch.randn(N, q_loc.shape[1])).numpy()
    smc = torch.cat([r.samples[i] for r in smc_runs]).numpy()
    chains = hmc.chains[:, :, i].numpy()  # (C, n, D)
    emb = pca(np.concatenate([q, smc, chains.reshape(-1, chains.shape[-1])]))
    pts = emb.points
    ax = fig.add_subplot(1, n_img, i + 1)
    ax.scatter(*pts[:N].T, s=6, label="q(z | x*)", color="grey")
    ax.scatter(*pts[N : N + len(smc)].T, s=6, label="SMC", color="tab:purple")
    start = N + len(smc)
    for c in range(chains.shape[0]):
        seg = pts[start + c * chains.shape[1] : start + (c + 1) * chains.shape[1]]
        ax.plot(*seg.T, ".", ms=3, label=f"HMC chain {c}")
    ax.set_title(f"image {i}: R-hat SMC {smc_rhat[i]:.2f}, HMC {float(hmc.r_hat[i]):.2f}",
                 fontsize=8)
    ax.legend(fontsize=6)
tut.show(fig, "latent_draws")

# %% [markdown]
# Read the R-hats against a baseline, not against a fixed cut-off such as 1.05: R-hat computed
# from few draws has a sampling spread of its own, so even exact, independent draws of the same
# shape give R-hats above 1, and above 1.05 here (the range over 20 repeated sets of
# independent draws is printed below). A sampler whose R-hat lies within that range cannot be
# told apart from independent draws by R-hat; one above its top has runs (or chains) that
# disagree about the posterior. The shape matters: the SMC R-hat compares 3 runs of N draws
# each, while HMC's N draws are split over its 4 chains, so each chain has only a few, and
# independent draws of *that* shape already give R-hats as large as some of HMC's. So, at this
# budget: SMC's runs disagree (their R-hat is above the independent range on every image), and
# R-hat says little about HMC (on some image its R-hat lies inside the independent range).
# The latent picture above is evidence of another kind: in its first two principal components
# HMC's draws lie among SMC's, far from q's, so the two samplers agree on where the mass is
# even where R-hat cannot certify either. A 32-dimensional posterior of a VAE is hard to
# sample. The SMC estimate of
# log p(x*) is far above the IWAE bound computed with the amortized q (the gaps are printed
# below): q puts its draws far from where the posterior's mass is. What a better p(z | x*) does
# to the crash predictions was measured in the converged experiments (docs/results_dense.md,
# the SMC tables): a little better than q on unfamiliar inputs, not a cure.

# %%
gap = smc_logp.mean(0) - iwae.numpy()
tut.claim("on every image SMC's log p(x*) is above the amortized IWAE bound",
          bool((gap > 0).all()), gap_nats=gap)
tut.claim("the three SMC runs agree on log p(x*) within 20 nats (sd) on every image (a few "
          "parts in a thousand of their gap above the IWAE bound, or less)",
          bool((smc_logp.std(0) < 20).all()), spread=smc_logp.std(0), gap_nats=gap)
smc_mean = torch.cat([r.samples for r in smc_runs], 1).mean(1)  # (n, D)
dist_q = (smc_mean - q_loc).norm(dim=-1)
dist_hmc = (hmc.chains.mean(dim=(0, 1)) - smc_mean).norm(dim=-1)  # (n,)
tut.say("distance to the SMC posterior mean, prior units: from q's mean "
        + ", ".join(f"{float(d):.2f}" for d in dist_q) + "; from HMC's mean "
        + ", ".join(f"{float(d):.2f}" for d in dist_hmc))
tut.claim("on every image HMC's mean lies closer to SMC's than q's mean does (the samplers agree "
          "on where the mass is, q does not)", bool((dist_hmc < dist_q).all()),
          q=dist_q.numpy(), hmc=dist_hmc.numpy())
# The R-hat of exact, independent draws of the same shapes (3 runs of N draws for SMC; for HMC
# its chains of their number of draws each; the max over the latent dims), over 20 repeated
# sets: the range of what a perfect sampler would show here.
D = q_loc.shape[1]
C, L = hmc.chains.shape[0], hmc.chains.shape[1]  # chains, draws per chain
iid_smc = np.stack([smc_r_hat([torch.randn(n_img, N, D) for _ in range(3)]).numpy()
                    for _ in range(20)])  # (20, n)
iid_hmc = np.stack([smc_r_hat([torch.randn(n_img, L, D) for _ in range(C)]).numpy()
                    for _ in range(20)])
tut.say(f"R-hat of independent draws, 20 repeats: 3 runs of {N} draws "
        f"{iid_smc.min():.3f}-{iid_smc.max():.3f}, {C} chains of {L} draws "
        f"{iid_hmc.min():.3f}-{iid_hmc.max():.3f}; the samplers: SMC "
        + ", ".join(f"{v:.3f}" for v in smc_rhat) + "; HMC "
        + ", ".join(f"{float(v):.3f}" for v in hmc.r_hat))
tut.claim("independent draws of the same shape give R-hats above 1.05 on some repeat (a fixed "
          "1.05 cut-off is not the baseline at this number of draws)",
          bool(max(iid_smc.max(), iid_hmc.max()) > 1.05),
          iid_smc=[iid_smc.min(), iid_smc.max()], iid_hmc=[iid_hmc.min(), iid_hmc.max()])
tut.claim("at this budget SMC's R-hat is above the largest R-hat of 20 sets of independent draws "
          "of its shape on every image (its runs have not mixed)",
          bool((smc_rhat > iid_smc.max()).all()), smc=smc_rhat, independent_max=iid_smc.max())
tut.claim("HMC's chains are too short for R-hat to judge: on some image its R-hat lies below the "
          "largest R-hat of independent draws of its shape",
          bool((hmc.r_hat.numpy() < iid_hmc.max()).any()), hmc=hmc.r_hat.numpy(),
          independent_max=iid_hmc.max())

# %% [markdown]
# ## The potential HMC samples
#
# HMC never consults q's density: it moves a particle on the potential
#
#     U(z) = -log p(x* | z) - log p(z)  (= |z|^2 / 2 - log p(x* | z), up to a constant),
#
# whose low ground is latents that both explain x* and are likely under the prior, and it
# keeps draws with density proportional to exp(-U). The function the sampler above evaluated,
# read from the package (q's mean only served as the start of its mode search):

# %%
print(inspect.getsource(standard_potential))

# %% [markdown]
# U of image 0 on a 2-D slice of the 32-dimensional latent space: the plane through q's mean
# and the HMC draws' mean (first axis, from one to the other), spanned also by the draws' own
# direction of largest spread across that axis (second axis). The draws of HMC and of q are
# shown at their projections onto the plane; they lie off it in the other 30 directions, so
# the contour under a projected draw is not the U of the draw itself (that is printed below).

# %%
i = 0
potential = standard_potential(vae.likelihood, x_star[i : i + 1])  # (..., 1, D) -> (..., 1)
z_hmc, z_q = hmc.samples[i], q_loc[i]  # (N, D), (D,)
to_hmc = z_hmc.mean(0) - z_q
span = float(to_hmc.norm())
e1 = to_hmc / span
across = (z_hmc - z_hmc.mean(0)) - ((z_hmc - z_hmc.mean(0)) @ e1)[:, None] * e1  # (N, D)
e2 = torch.linalg.svd(across, full_matrices=False).Vh[0]  # largest spread orthogonal to e1
G = tut.pick(41, 9)
s_ax = torch.linspace(-0.4, 1.4, G) * span
t_ax = torch.linspace(-0.9, 0.9, G) * span
grid_z = z_q + s_ax[:, None, None] * e1 + t_ax[None, :, None] * e2  # (G, G, D)
with torch.no_grad():
    u_grid = torch.cat([potential(c[:, None, :])[:, 0] for c in grid_z.reshape(-1, D).split(256)])
u_grid = u_grid.reshape(G, G).numpy()


def project(z):
    """Coordinates (s, t) of latents z (M, D) on the slice."""
    return ((z - z_q) @ e1).numpy(), ((z - z_q) @ e2).numpy()


q_draws = q_loc[i] + q_scale[i] * torch.randn(N, D)
fig = new_figure(5.0, 3.6, layout="constrained")
ax = fig.add_subplot(1, 1, 1)
cs = ax.contourf(*np.meshgrid(s_ax.numpy(), t_ax.numpy(), indexing="ij"),
                 np.log10(1 + u_grid - u_grid.min()), levels=20, cmap="viridis")
fig.colorbar(cs, ax=ax, label="log10(1 + U - min U on the slice), U in nats")
ax.scatter(*project(q_draws), s=6, color="lightgrey", label="q(z | x*) draws")
ax.scatter(*project(z_hmc), s=6, color="tab:orange", label="HMC draws")
ax.plot(0, 0, "wx", ms=9, mew=2, label="q's mean")
ax.plot(span, 0, "r+", ms=10, mew=2, label="HMC draws' mean")
ax.set_xlabel("prior units from q's mean toward HMC's mean", fontsize=8)
ax.set_ylabel("prior units across", fontsize=8)
ax.set_title(f"U(z) of image {i} (dark ceiling) on a 2-D slice", fontsize=9)
ax.legend(fontsize=6, loc="lower left")
tut.show(fig, "potential_slice")

# %% [markdown]
# U at the points that matter, for every image: at q's mean, at the HMC draws' mean, averaged
# over the HMC draws themselves and over q's draws. A sampler's draws do not sit at the lowest
# point: in many dimensions most of the posterior's mass lies some way above the mode (the
# typical set), so the draws' average U is above U at their mean. What the numbers show is
# where q's mean is on this potential, and how much higher q's draws are.

# %%
with torch.no_grad():
    u_at = {"q mean": standard_potential(vae.likelihood, x_star)(q_loc),  # (n,)
            "HMC mean": standard_potential(vae.likelihood, x_star)(hmc.samples.mean(1)),
            "HMC draws": standard_potential(vae.likelihood, x_star)(
                hmc.samples.transpose(0, 1)).mean(0),  # (N, n, D) -> (n,)
            "q draws": standard_potential(vae.likelihood, x_star)(
                q_loc + q_scale * torch.randn(N, *q_loc.shape)).mean(0)}
for k in range(n_img):
    tut.say(f"image {k}: U at q's mean {float(u_at['q mean'][k]):.0f} nats, "
            f"at the HMC draws' mean {float(u_at['HMC mean'][k]):.0f}, mean over the HMC draws "
            f"{float(u_at['HMC draws'][k]):.0f}, over q's draws {float(u_at['q draws'][k]):.0f}")
tut.say(f"image {i} on the slice: lowest U {u_grid.min():.0f} nats, U at q's mean "
        f"{u_at['q mean'][i]:.0f}")
tut.claim("on every image the HMC draws' average U is below U at q's mean (HMC's draws lie lower "
          "on the potential than the point q would decode)",
          bool((u_at["HMC draws"] < u_at["q mean"]).all()),
          hmc_draws=u_at["HMC draws"].numpy(), q_mean=u_at["q mean"].numpy())
