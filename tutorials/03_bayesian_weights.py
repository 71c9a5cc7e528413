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
# # 3. Bayesian weights
#
# The prior remedy (paper Sec. II, III-B, V): put a distribution over the predictor's weights w,
# and read the spread of the predictions under p(w | data) as "I do not know". The paper
# compares four ways to approximate that distribution, and they are not all of one kind:
#
# * `deterministic`: a point estimate (MAP), no spread at all;
# * `bootstrap`: an ensemble of MAP point estimates, each fit to its own resample of the
#   training data (Efron's bootstrap). It is a frequentist resampling approximation of how much
#   the fitted weights would vary, not a posterior fit by maximising an ELBO (the paper,
#   Sec. IV, calls it "an effective alternative to variational Bayesian methods");
# * concrete dropout and Bayes by backprop (BBB): *variational* approximations, a
#   parametric q(w) fit to p(w | data) by SVI.
#
# In this project's code all four are *families* (`ppl_ood.models.families`): a Pyro model
# with a weight site `w` and a guide that draws w (for the bootstrap, a draw of one member's
# point estimate; for the deterministic family, always the same one), so that they plug into
# the same predictive.
#
# First a check that variational inference in Pyro does what it says, on a problem with a
# closed form: 1-D Bayesian linear regression, y = w x + noise, w ~ N(0, 1), noise sd known.

# %%
import numpy as np
import pyro
import pyro.distributions as dist
import torch
from pyro.infer import SVI, Trace_ELBO
from pyro.infer.autoguide import AutoNormal

from ppl_ood.figures.common import FAMILY_COLOURS, new_figure
from ppl_ood.tutorial import chapter

tut = chapter("03_bayesian_weights")
torch.manual_seed(0)
noise, w_true = 0.5, 1.3
x = torch.linspace(-2, 2, 20)
y = w_true * x + noise * torch.randn(20)


def model(x, y=None):
    """y_i ~ N(w x_i, noise^2), w ~ N(0, 1)."""
    w = pyro.sample("w", dist.Normal(0.0, 1.0))
    with pyro.plate("data", len(x), dim=-1):
        pyro.sample("y", dist.Normal(w * x, noise), obs=y)


# Closed form: a Gaussian prior and likelihood give a Gaussian posterior.
post_prec = 1.0 + float((x**2).sum()) / noise**2
post_mean = float((x * y).sum()) / noise**2 / post_prec
post_sd = post_prec**-0.5

guide = AutoNormal(model)
optim = pyro.optim.ClippedAdam({"lr": 0.05, "lrd": 0.998})  # a decaying step size
svi = SVI(model, guide, optim, Trace_ELBO(num_particles=8, vectorize_particles=True))
for _ in range(tut.pick(1500, 200)):
    svi.step(x, y)
q_mean = pyro.param("AutoNormal.locs.w").item()
q_sd = pyro.param("AutoNormal.scales.w").item()
tut.say(f"posterior of w: closed form {post_mean:.4f} +- {post_sd:.4f}; "
        f"SVI (AutoNormal) {q_mean:.4f} +- {q_sd:.4f}")
tut.claim("SVI's mean of w is within 0.1 posterior sds of the closed form, its sd within 10 %",
          abs(q_mean - post_mean) < 0.1 * post_sd and abs(q_sd / post_sd - 1) < 0.1,
          closed_form=[post_mean, post_sd], svi=[q_mean, q_sd])

# %% [markdown]
# ## The four families on the task
#
# Each family turns its weight posterior into S predictions per motion; from each prediction
# comes a time to collision (TTC), so every motion gets S TTC samples, their mean and their
# standard deviation. The deterministic family has one weight vector: its TTC std is 0 by
# construction. If a family's weight uncertainty is to help, its TTC std must grow on
# unfamiliar images. Below: the TTC std of every evaluated motion, in the training environments
# and under `test_all` (walls, floor and ceiling unseen), without any VAE.

# %%
families = list(tut.run().cfg.families)
stds = {f: {s: tut.predictions(s, f)["ttc_std"] for s in ("train", "test_all")} for f in families}
fig = new_figure(3.0 * len(families), 2.4, layout="constrained")
for k, f in enumerate(families):
    ax = fig.add_subplot(1, len(families), k + 1)
    top = max(1e-3, max(float(v.max()) for v in stds[f].values()))
    bins = np.linspace(0, top, 25)
    ax.hist(stds[f]["train"], bins, alpha=0.6, color=FAMILY_COLOURS.get(f), label="train")
    ax.hist(stds[f]["test_all"], bins, alpha=0.6, color="grey", label="test_all")
    ax.set_title(f, fontsize=9)
    ax.set_xlabel("TTC std (s)", fontsize=8)
    ax.legend(fontsize=7)
tut.show(fig, "ttc_std_histograms")
medians = {f: {s: float(np.median(v)) for s, v in stds[f].items()} for f in families}
for f in families:
    tut.say(f"{f:>17}: median TTC std {medians[f]['train']:.3f} s in the training environments, "
            f"{medians[f]['test_all']:.3f} s on test_all")

# %% [markdown]
# The numbers above say which families widen out of distribution at this scale. The bootstrap
# ensemble, whose members disagree where the data did not constrain them, does; the text of
# chapter 7 shows what that buys in crashes averted, and chapter 8 why it is not enough.

# %%
tut.claim("the deterministic family's TTC std is 0 on every motion",
          all(float(np.abs(v).max()) == 0.0 for v in stds["deterministic"].values()),
          max_std=max(float(np.abs(v).max()) for v in stds["deterministic"].values()))
tut.claim("the bootstrap's median TTC std is larger on test_all than in distribution",
          medians["bootstrap"]["test_all"] > medians["bootstrap"]["train"],
          bootstrap=medians["bootstrap"])
