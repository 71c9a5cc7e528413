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
# Before the task, this chapter fits a weight posterior on screen, on a problem small enough to
# see: a 1-D regression whose data leave a gap, fit three ways (NUTS, SVI with a mean-field
# guide, an ensemble of MAP fits to bootstrap resamples), to show what "wider where the data did
# not constrain the weights" looks like, and how much the approximations differ there.
#
# First a check that variational inference in Pyro does what it says, on a problem with a
# closed form: 1-D Bayesian linear regression, y = w x + noise, w ~ N(0, 1), noise sd known.
#
# **Learning goals.** After this chapter you can
# * check variational inference against a closed form;
# * fit one small Bayesian network three ways (NUTS, mean-field SVI, a bootstrap ensemble) and
#   read their predictive bands where there is no data;
# * say which of the project's four families is a posterior and which an ensemble, and read their
#   TTC spread in and out of distribution.

# %%
import numpy as np
import pyro
import pyro.distributions as dist
import pyro.poutine as poutine
import torch
from pyro.infer import MCMC, NUTS, SVI, Trace_ELBO
from pyro.infer.autoguide import AutoNormal

from ppl_ood.figures.common import FAMILY_COLOURS, new_figure
from ppl_ood.tutorial import chapter

tut = chapter("03_bayesian_weights")
torch.manual_seed(tut.seed)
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
# ## A gap in the data, fit three ways
#
# The toy: 20 inputs in [-3, -1], 20 in [1, 3], none in (-1, 1), and y = f(x) + noise with a
# known noise sd. The gap plays the part of the unfamiliar images: inputs the data never showed.
# The model is a tiny Bayesian neural network, one hidden layer of 10 tanh units (31 weights,
# one flat weight site `w ~ N(0, I)` as in the project's families):
#
#     f_w(x) = sum_j c_j tanh(a_j x + b_j) + d,    y_i ~ N(f_w(x_i), noise^2).
#
# Why a network and not polynomial or RBF features: a model linear in its weights has a Gaussian
# posterior in closed form (the check above, with more features), so every method would only
# approximate a Gaussian. A network's posterior is not Gaussian: it has many equivalent modes
# (swap two hidden units, or flip the signs of a unit's weights) and curved ridges between
# them, like the posterior over the task's predictor, and that is where the approximations part
# ways. The three fits:
#
# * NUTS (`pyro.infer.MCMC`): Markov chain Monte Carlo, exact in the limit of a long chain; one
#   chain of a few hundred draws is the reference here (the predictions do not change under
#   the symmetries, so one chain in one of the equivalent modes serves the predictive);
# * SVI with `AutoNormal`: a mean-field Gaussian q(w), every weight independent, fit by
#   maximising the ELBO with an explicit `svi.step` loop: the same kind of approximation as
#   Bayes by backprop;
# * an ensemble of MAP fits, each to its own bootstrap resample of the 40 points and from its
#   own initial weights: the idea of the `bootstrap` family.
#
# Each gives draws of w, hence of f_w(x) on a grid, and the 90 % band of the predictive
# p(y | x, data) (the weights' spread plus the known noise) is read from them.

# %%
torch.manual_seed(tut.seed)
noise_toy, hidden = 0.2, 10
x_toy = torch.cat([torch.rand(20) * 2 - 3, torch.rand(20) * 2 + 1])  # [-3, -1] and [1, 3]


def f_true(x):
    """The function the data come from."""
    return torch.sin(1.5 * x) + 0.3 * x


y_toy = f_true(x_toy) + noise_toy * torch.randn(40)
n_w = 3 * hidden + 1  # a, b, c (hidden each) and d


def mlp(x, w):
    """f_w(x) for inputs x (..., N) and weights w (..., n_w): (..., N)."""
    a, b, c = (w[..., k * hidden : (k + 1) * hidden, None] for k in range(3))  # (..., H, 1)
    return (c * torch.tanh(a * x[..., None, :] + b)).sum(-2) + w[..., -1:]


def bnn(x, y=None):
    """The toy network: weights w ~ N(0, I) (one flat site), y_i ~ N(f_w(x_i), noise^2)."""
    w = pyro.sample("w", dist.Normal(0.0, 1.0).expand([n_w]).to_event(1))
    with pyro.plate("data", x.shape[-1], dim=-1):
        pyro.sample("y", dist.Normal(mlp(x, w), noise_toy), obs=y)


grid = torch.linspace(-4, 4, 161)
regions = {"gap": grid.abs() < 1, "data": (grid.abs() >= 1) & (grid.abs() <= 3)}
draws = {}  # method -> (S, n_w) weight draws

# %% [markdown]
# NUTS first: warm-up adapts the step size and a diagonal mass matrix, then the kept draws.

# %%
pyro.set_rng_seed(tut.seed)
n_nuts = tut.pick(300, 30)
mcmc = MCMC(NUTS(bnn, jit_compile=True, ignore_jit_warnings=True, max_tree_depth=5),
            num_samples=n_nuts, warmup_steps=n_nuts, disable_progbar=True)
mcmc.run(x_toy, y_toy)
draws["NUTS"] = mcmc.get_samples()["w"]  # (S, n_w)
tut.say(f"NUTS: {n_nuts} warm-up and {n_nuts} kept draws of the {n_w} weights")

# %% [markdown]
# SVI with a mean-field guide: each `svi.step` draws w from q (8 particles), estimates the ELBO
# and takes one Adam step on q's means and scales. The loss it returns is the negative ELBO.

# %%
pyro.clear_param_store()
pyro.set_rng_seed(tut.seed)
mf_guide = AutoNormal(bnn)
svi_toy = SVI(bnn, mf_guide, pyro.optim.ClippedAdam({"lr": 0.02, "lrd": 0.999}),
              Trace_ELBO(num_particles=8, vectorize_particles=True))
losses = [svi_toy.step(x_toy, y_toy) for _ in range(tut.pick(2000, 100))]
with torch.no_grad():
    draws["SVI (mean field)"] = torch.stack([mf_guide()["w"] for _ in range(300)])
fig = new_figure(4.0, 2.4, layout="constrained")
ax = fig.add_subplot(1, 1, 1)
ax.plot(-np.array(losses), lw=0.6, color=FAMILY_COLOURS.get("bbb"))
ax.set_ylim(np.quantile(-np.array(losses), 0.1), max(-min(losses), 0) + 10)
ax.set_xlabel("svi.step", fontsize=8)
ax.set_ylabel("ELBO (nats)", fontsize=8)
tut.show(fig, "toy_elbo")
first, last = float(np.mean(losses[:50])), float(np.mean(losses[-50:]))
tut.say(f"SVI: ELBO {-first:.1f} nats over the first 50 steps, {-last:.1f} over the last 50")

# %% [markdown]
# The ensemble: K MAP fits at once. The objective of each is the negative log joint
# -log p(w) - log p(y | x, w), read off the model itself: `poutine.condition` fixes w,
# `poutine.trace` records every site and `log_prob_sum` adds their log-densities. With w of
# shape (K, n_w) and each member's own resample x[idx_k], one trace holds all K members.

# %%
torch.manual_seed(tut.seed)
n_members = 10
idx = torch.randint(0, 40, (n_members, 40))  # each member's bootstrap resample
w_map = torch.randn(n_members, n_w).requires_grad_(True)  # each member's own start
opt = torch.optim.Adam([w_map], lr=0.02)
for _ in range(tut.pick(1500, 100)):
    opt.zero_grad()
    trace = poutine.trace(poutine.condition(bnn, {"w": w_map})).get_trace(x_toy[idx], y_toy[idx])
    (-trace.log_prob_sum()).backward()  # the members do not interact: one sum, K objectives
    opt.step()
draws["bootstrap ensemble"] = w_map.detach()

# %% [markdown]
# The three predictives on one figure: the mean of f_w(x) over each method's draws, its 90 %
# band of y (5 % and 95 % quantiles of f_w(x) + noise), the data and the gap.

# %%
colours = {"NUTS": "black", "SVI (mean field)": FAMILY_COLOURS.get("bbb"),
           "bootstrap ensemble": FAMILY_COLOURS.get("bootstrap")}
torch.manual_seed(tut.seed)
band_width = {}
fig = new_figure(10.0, 2.8, layout="constrained")
for k, (name, w) in enumerate(draws.items()):
    with torch.no_grad():
        f = mlp(grid, w)  # (S, G)
    f = f.repeat(max(1, 1000 // len(f)), 1)  # at least 1000 draws of y per input
    ys = f + noise_toy * torch.randn_like(f)
    lo, hi = torch.quantile(ys, torch.tensor([0.05, 0.95]), dim=0)
    band_width[name] = {r: float((hi - lo)[m].mean()) for r, m in regions.items()}
    ax = fig.add_subplot(1, 3, k + 1)
    ax.axvspan(-1, 1, color="grey", alpha=0.15, lw=0)
    ax.fill_between(grid, lo, hi, color=colours[name], alpha=0.25, lw=0, label="90 % band")
    ax.plot(grid, f.mean(0), color=colours[name], lw=1.2, label="predictive mean")
    ax.plot(grid, f_true(grid), "k--", lw=0.6, label="f (true)")
    ax.plot(x_toy, y_toy, ".", color="tab:red", ms=3, label="data")
    ax.set_ylim(-4, 4)
    ax.set_title(name, fontsize=9)
    ax.set_xlabel("x (grey: the gap)", fontsize=8)
    if k == 0:
        ax.legend(fontsize=6, loc="upper left")
tut.show(fig, "gap_regression")
tut.say(f"the noise alone: 90 % band {2 * 1.645 * noise_toy:.2f} wide")
for name, b in band_width.items():
    tut.say(f"{name:>18}: 90 % band {b['gap']:.2f} wide in the gap, {b['data']:.2f} on the "
            f"data ({b['gap'] / b['data']:.2f} times)")

# %% [markdown]
# Read the widths above, not a fixed story: on the data the three bands are nearly the noise's
# own band (2 x 1.645 x the noise sd), since the data pin f down there. In the gap every method
# widens, by different amounts. The mean-field q(w) widens less than NUTS there: a factorised
# Gaussian cannot follow the posterior's correlated, curved shape, and fitting it by the ELBO
# (KL(q || p) penalises mass where the posterior has none) makes it settle on a narrow part of
# it; Foong et al. (2019) saw the same missing "in-between" uncertainty of mean-field networks.
# The ensemble has only 10 members, each a point: its spread in the gap is how much 10 MAP fits
# happen to disagree, a small sample of the posterior's many modes rather than a fit of its
# shape.

# %%
ratio = {name: b["gap"] / b["data"] for name, b in band_width.items()}
tut.claim("every method's 90 % band is wider in the gap than on the data",
          all(r > 1 for r in ratio.values()), gap_over_data=ratio)
svi_vs_nuts = band_width["SVI (mean field)"]["gap"] / band_width["NUTS"]["gap"]
tut.claim("in the gap SVI's mean-field band is at most 0.9 times as wide as NUTS's",
          svi_vs_nuts < 0.9, svi_over_nuts=svi_vs_nuts)
on_data = [b["data"] for b in band_width.values()]
tut.claim("on the data the three bands agree within 15 % of the narrowest",
          max(on_data) / min(on_data) < 1.15, data_widths=on_data)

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
