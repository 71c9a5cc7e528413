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
# # 7. Risk-averse thresholding
#
# The car turns the TTC distribution into a decision (paper Sec. III-D, V): ask for help when
#
#     mean(TTC) - beta * std(TTC) < 2 s.
#
# At beta > 0 the rule is risk-averse: the more the predictions disagree (the larger the std),
# the sooner the car stops. At beta = 0 it trusts the mean alone. At beta < 0 it reads
# mean + |beta| * std < 2 s: there more spread makes the car *drive on*, the opposite of what
# the method is for. Sweeping beta trades *autonomy* (the share of motions the car drives on)
# against *crashes averted* (the share of the motions that crash within 2 s on which it
# stopped). The paper's Fig. 4 (Sec. V-A) draws that trade-off in simulation; its Table I
# reports crashes averted at 50-90 % autonomy for the real car in an unseen building
# (Sec. V-C), an experiment this tutorial does not have. The deterministic baseline, which has
# no std, sweeps mean - beta < 2 s; the NLL baseline stops when the VAE's NLL of x* is above a
# threshold. A rule that stops on motions at random averts, on average, 1 - autonomy of the
# crashes: every table below ends with that reference.
#
# **Learning goals.** After this chapter you can
# * apply the rule mean - beta * std < 2 s and say when it is risk-averse (beta >= 0);
# * read a sweep of beta as a ranking by (mean - 2) / std, and find each autonomy level's beta;
# * compare rows against the random rule, with bootstrap intervals over motions.

# %%
import inspect

import numpy as np

from ppl_ood.evaluation.rules import get_rule
from ppl_ood.evaluation.tables import table_markdown, thresholds_markdown
from ppl_ood.experiment import TRAIN_SET, Row
from ppl_ood.figures import curves_figure, rule_scatter_figure
from ppl_ood.tutorial import Tutorial, chapter

tut = chapter("07_risk_averse")
run = tut.run()
cfg = run.cfg

# %% [markdown]
# ## The rule in the (mean, std) plane
#
# Each point is one motion (bootstrap + VAE): its TTC std on the horizontal axis, its TTC
# mean on the vertical one. The line of a beta is mean = 2 + beta * std; the car asks for help
# on the motions *below* it. At beta = 0 the line is flat (mean < 2 s); at beta > 0 it rises,
# so a motion with a large std is handed over even with a mean above 2 s; at beta < 0 it
# falls, so a motion with a mean below 2 s drives on if its std is large enough.

# %%
groups = {s: (r["ttc_mean"], r["ttc_std"]) for s in (TRAIN_SET, "test_dark_ceiling")
          for r in [tut.predictions(s, "bootstrap", "amortized")]}
tut.show(rule_scatter_figure(groups, betas=(-1.0, 0.0, 1.0, 2.0), title="bootstrap + VAE"),
         "scatter")
med_std = {s: float(np.median(sd)) for s, (_, sd) in groups.items()}
tut.say("median TTC std: " + ", ".join(f"{s} {v:.3f} s" for s, v in med_std.items())
        + " (whether it is larger under the ceiling than in training depends on the training "
        "seed: the three-seed record in docs/tutorial/ has both)")
for s, (m, sd) in groups.items():
    tut.say(f"{s:>18}: the car asks for help on {100 * np.mean(m - sd < 2):.0f} % of motions "
            f"at beta = 1, {100 * np.mean(m < 2):.0f} % at beta = 0, "
            f"{100 * np.mean(m + sd < 2):.0f} % at beta = -1")

# %% [markdown]
# ## The sweep is a ranking by (mean - 2) / std
#
# Solve the rule for beta: motion i is handed over exactly when beta > b_i, its break-even
# value b_i = (mean_i - 2) / std_i. Sweeping beta from -inf to +inf therefore hands the motions
# over one by one in the order of b_i, and an autonomy level fixes how many are handed over,
# hence the beta that reaches it. The motions with mean < 2 s have b_i < 0 and go first,
# those with the lowest mean and the smallest std first of all, those with a mean just below
# 2 s and a large std last; beta = 0 hands over all of them; every autonomy level *above* that
# point's is reached with beta < 0, where the rule is no longer risk-averse.
# `ppl_ood.evaluation.rules` computes b_i (`break_even`) and sweeps it exactly; a check that
# the literal rule agrees with the ranking:

# %%
rule = get_rule("uncertainty")
m, sd = groups["test_dark_ceiling"]
b = rule.break_even(ttc_mean=m, ttc_std=sd)  # (N,) (mean - 2) / std
agree = {}
for beta in (-1.0, 0.0, 1.0):
    stop = rule.intervene(beta, ttc_mean=m, ttc_std=sd)
    agree[beta] = bool(np.array_equal(stop, b < beta))
    tut.say(f"beta = {beta:+.0f}: the rule hands over {100 * stop.mean():.0f} % of the "
            f"dark-ceiling motions; (mean - 2) / std < beta: {100 * np.mean(b < beta):.0f} %")
tut.claim("at beta = -1, 0 and 1 the rule hands over exactly the motions whose "
          "(mean - 2) / std is below beta", all(agree.values()), agree=agree)

# %% [markdown]
# ## Crashes averted, with and without the VAE
#
# Three sets: `test`, new walls and floor (the change of the paper's Sec. V-A, Fig. 4);
# `test_dark_ceiling`, only the ceiling changed (the paper's Sec. I example of a change that
# should not matter; not one of its experiments); and the held-out motions of the training
# environments. Each row's rule sweeps all its thresholds (`ppl_ood.evaluation.rules.sweep`);
# the curves and tables are those the experiment's own report is made of:

# %%
print(inspect.getsource(Tutorial.curves))
SETS = ("test", "test_dark_ceiling", TRAIN_SET)
tables, band, below = {}, {}, {}
for s in SETS:
    tut.show(curves_figure(tut.curves(s), title=f"{s}: crashes averted"), f"curves_{s}")
    tables[s] = table = tut.table(s)
    print(f"\n{s}: crashes averted (%)\n" + table_markdown(table))
    print(f"{s}: the beta that reaches each level (†: beta < 0)\n" + thresholds_markdown(table))
    band[s] = {row["method"]: float(np.mean(row["averted"])) for row in table["rows"]}
    below[s] = {row["method"]: [f"{c}" for c, k in zip(table["columns"], row["below_zero"])
                                if k]
                for row in table["rows"] if row["below_zero"] is not None}
    tut.say(f"{s}: levels reached with beta < 0: "
            + "; ".join(f"{k} {', '.join(v) or 'none'}" for k, v in below[s].items()))
random_band = float(np.mean(tables[TRAIN_SET]["random"]))
n_levels = len(tables[TRAIN_SET]["columns"])
tut.say(f"the random rule averts {random_band:.1f} % of the crashes on the mean over 50-90 % "
        "autonomy (1 - autonomy at each level)")

# %% [markdown]
# Read each table with the beta table under it: a cell marked † is reached with beta < 0, where
# more spread makes the car drive on, not stop; and the last column is the beta = 0
# point, the autonomy at which the mean alone decides. (For the Deterministic row beta is in
# seconds, mean - beta < 2 s: beta < 0 there means it stops only below 2 - |beta| s.) Every
# level above the beta = 0 point's autonomy needs beta < 0. On both test sets the predictors
# *without* the VAE put the mean TTC below 2 s on most motions (the beta = 0 column), so their
# beta = 0 point lies at low autonomy and (nearly) the whole 50-90 % range is reached with
# beta < 0: for those rows the table measures the *ranking* of the motions by (mean - 2) / std,
# not the risk-averse rule of the paper at work. The rows *with* the VAE have their beta = 0
# point at high autonomy, so most of their cells are reached with beta >= 0, where the paper
# makes its claim.
#
# ## The gains of the VAE, with intervals
#
# For every family, crashes averted with the VAE minus without, on the mean over 50-90 %
# autonomy, with a 95 % bootstrap interval over the test motions (the same motions resampled
# for both rows; it says how much the gain would move with other motions of the same
# environment, not with another training seed: one seed is all this run has).

# %%
gains = {}
for s in ("test", "test_dark_ceiling"):
    gains[s] = tut.gains(s, {f: (Row(f, "amortized").key, Row(f, "none").key)
                             for f in cfg.families})
    tut.say(f"{s}: + VAE minus without (points, mean over 50-90 %): " + ", ".join(
        f"{f} {g['gain']:+.1f} [{g['low']:+.1f}, {g['high']:+.1f}]" for f, g in gains[s].items()))

# %% [markdown]
# What this run shows, and which is which (the claims below hold on all three training seeds of
# the tutorial's record, docs/tutorial/; the numbers printed are this seed's):
#
# * **`test` (new walls and floor: the change of the paper's Sec. V-A, Fig. 4).** The paper
#   reports a gain with the VAE for every family there, and so does this run: every family
#   averts more crashes with the VAE on the mean over 50-90 %, with its cells at beta >= 0,
#   while the rows without the VAE are reached with beta < 0 (their mean alone already stops
#   the car on most motions). Whether each bootstrap interval lies above 0 depends on the
#   seed. Trained to convergence the gain on `test` stays, over three seeds, though its cells
#   without the VAE are at beta < 0 (docs/results_textures_kl1.md, the VAE of this tutorial).
# * **`test_dark_ceiling` (only the ceiling: the paper's Sec. I example of a change that
#   should not matter; not one of its experiments).** The analogues have a familiar ceiling
#   (chapter 4), and with the VAE every family stops on more of the crashes, with a bootstrap
#   interval above 0; the NLL alone averts fewer than every row with the VAE. The rows with the
#   VAE are at beta >= 0 from 50 % to 70 % autonomy, so there the gain is one of the
#   risk-averse rule.
# * **Training environments.** The predictors are within a few points of each other (the
#   paper's appendix table says the same of the real car), at beta >= 0 up to 80 %.
# * **Table I** (Sec. V-C) is the real car in an unseen building; the tutorial has no
#   counterpart of it (the project's `building` experiment is a simulated stand-in,
#   docs/results_building.md).

# %%
dark = band["test_dark_ceiling"]
vae_rows = {Row(f, "amortized").label for f in cfg.families}
recon_rows = {Row(f, "amortized", recon=True).label for f in cfg.recon_families}
# the claims on the families' rows: with and without the VAE (the recon-trained row: below)
family_below = {s: {k: v for k, v in below[s].items() if k not in recon_rows} for s in SETS}
tut.claim("under the dark ceiling every family averts more crashes with the VAE (50-90 %), and "
          "the bootstrap interval of every gain lies above 0",
          all(g["gain"] > 0 and g["low"] > 0 for g in gains["test_dark_ceiling"].values()),
          gains=gains["test_dark_ceiling"])
tut.claim("on test (V-A's change) every family averts more crashes with the VAE (50-90 %)",
          all(g["gain"] > 0 for g in gains["test"].values()), gains=gains["test"])
tut.claim("on test every row with the VAE reaches every level with beta >= 0, every row without "
          "it at least 4 of the 5 with beta < 0",
          all(len(v) == 0 if k in vae_rows else len(v) >= n_levels - 1
              for k, v in family_below["test"].items()), below_zero=family_below["test"])
tut.claim("under the dark ceiling NLL alone averts fewer crashes than every row with the VAE",
          all(dark["NLL"] < dark[k] for k in vae_rows), band=dark)
tut.claim("under the dark ceiling every row without the VAE reaches every level with beta < 0, "
          "every row with it 50-70 % with beta >= 0",
          all(not {"50%", "60%", "70%"} & set(v) if k in vae_rows else len(v) == n_levels
              for k, v in family_below["test_dark_ceiling"].items()),
          below_zero=family_below["test_dark_ceiling"])
tut.claim("in the training environments every row reaches 50-80 % with beta >= 0",
          all(not {"50%", "60%", "70%", "80%"} & set(v) for v in below[TRAIN_SET].values()),
          below_zero=below[TRAIN_SET])
train = [v for k, v in band[TRAIN_SET].items() if k != "NLL"]
tut.claim("in the training environments every family, with or without the VAE, is within "
          "10 points of the others", max(train) - min(train) < 10,
          spread=max(train) - min(train))

# %% [markdown]
# ## The row trained on reconstructions
#
# Every predictor above was trained on raw images and, with the VAE, reads decoded analogues:
# images it never saw in training, with their own colour noise and blur (chapter 4). The row
# "Deterministic (recon-trained) + VAE" is the deterministic predictor trained instead on one
# sampled reconstruction x ~ p(x | z), z ~ q(z | x*) of each training image (frozen before
# training; `recon_families` in the experiment's TOML) and queried like the others through
# the VAE. If the mismatch between raw training images and decoded test inputs were what held
# the VAE rows back, this row would avert more crashes than Deterministic + VAE. The gain
# below is the recon-trained row minus Deterministic + VAE, with the same bootstrap over
# motions as above.

# %%
recon = {}
for s in SETS:
    recon[s] = tut.gains(s, {f: (Row(f, "amortized", recon=True).key, Row(f, "amortized").key)
                             for f in cfg.recon_families})
    tut.say(f"{s}: recon-trained + VAE minus + VAE (points, mean over 50-90 %): " + ", ".join(
        f"{f} {g['gain']:+.1f} [{g['low']:+.1f}, {g['high']:+.1f}]" for f, g in recon[s].items()))
tut.say("levels the recon-trained row reaches with beta < 0: " + "; ".join(
    f"{s} {', '.join(below[s][k]) or 'none'}" for s in SETS for k in sorted(recon_rows)))

# %% [markdown]
# What the three training seeds of the record show (the numbers above are this seed's): on
# `test` the recon-trained row averts about as many crashes as Deterministic + VAE (within 3
# points on the mean over 50-90 %, every seed's interval containing 0); under the dark
# ceiling it never averts more, and on two of the three seeds far fewer (11.7 and 23.0 points),
# with most of its levels reached with beta < 0. Matching the training images to the decoded
# inputs does not repair what the VAE loses: the loss is in what the analogues show, not in
# the predictor's unfamiliarity with decoded images. (Trained to convergence, the same row
# against fresh reconstructions at every step: docs/generative.md, section 2.)

# %%
det = "deterministic"
tut.claim("on test the recon-trained row is within 3 points of Deterministic + VAE (mean over "
          "50-90 %) and its bootstrap interval contains 0",
          abs(recon["test"][det]["gain"]) < 3
          and recon["test"][det]["low"] <= 0 <= recon["test"][det]["high"],
          gain=recon["test"][det])
tut.claim("under the dark ceiling the recon-trained row averts no more crashes than "
          "Deterministic + VAE (gain below 1 point, mean over 50-90 %)",
          recon["test_dark_ceiling"][det]["gain"] < 1, gain=recon["test_dark_ceiling"][det])
