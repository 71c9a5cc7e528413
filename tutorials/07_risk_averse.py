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
# beta sets how much the car fears what it does not know: beta = 0 trusts the mean, a large
# beta stops wherever the predictions disagree. Sweeping beta trades *autonomy* (the share of
# motions the car drives on) against *crashes averted* (the share of the motions that crash
# within 2 s on which it stopped). The paper's Fig. 4 draws that trade-off; its Table I
# reports crashes averted at 50-90 % autonomy. The deterministic baseline, which has no std,
# sweeps mean - beta < 2 s; the NLL baseline stops when the VAE's NLL of x* is above a threshold.

# %%
import inspect

import numpy as np

from ppl_ood.evaluation.tables import averted_table, table_markdown
from ppl_ood.experiment import TRAIN_SET, Row
from ppl_ood.figures import curves_figure, rule_scatter_figure
from ppl_ood.tutorial import Tutorial, chapter

tut = chapter("07_risk_averse")
run = tut.run()
cfg = run.cfg

# %% [markdown]
# ## The rule in the (mean, std) plane
#
# Each point is one motion (bootstrap + VAE); the car asks for help left of a line. Motions
# under the unseen ceiling sit at larger std than the familiar ones.

# %%
groups = {s: (r["ttc_mean"], r["ttc_std"]) for s in (TRAIN_SET, "test_dark_ceiling")
          for r in [tut.predictions(s, "bootstrap", "amortized")]}
tut.show(rule_scatter_figure(groups, betas=(0.0, 1.0, 2.0), title="bootstrap + VAE"), "scatter")
med_std = {s: float(np.median(sd)) for s, (_, sd) in groups.items()}
tut.claim("the median TTC std is larger under the unseen ceiling than in the training "
          "environments", med_std["test_dark_ceiling"] > med_std[TRAIN_SET], median_std=med_std)
for s, (m, sd) in groups.items():
    tut.say(f"{s:>18}: the car asks for help on {100 * np.mean(m - sd < 2):.0f} % of motions "
            f"at beta = 1 ({100 * np.mean(m < 2):.0f} % at beta = 0)")

# %% [markdown]
# ## Crashes averted, with and without the VAE


#
# Each row's rule sweeps all its thresholds (`ppl_ood.evaluation.rules.sweep`); the curves
# below are those the experiment's own tables are made of:

# %%
print(inspect.getsource(Tutorial.curves))
band = {}
for s in ("test_dark_ceiling", TRAIN_SET):
    curves = tut.curves(s)
    tut.show(curves_figure(curves, title=f"{s}: crashes averted"), f"curves_{s}")
    table = averted_table(curves)
    print(f"\n{s}\n" + table_markdown(table))
    band[s] = {row["method"]: float(np.mean(row["averted"])) for row in table["rows"]}

# %% [markdown]
# Under the unseen ceiling (a change that does not move a single wall) the predictors read
# the dark ceiling as a different scene; their decoded analogues have a familiar ceiling, so
# with the VAE every family stops on more of the crashes, on the mean over 50-90 % autonomy.
# The NLL alone averts fewer than any predictor, with or without the VAE. In the training
# environments the predictors are alike. These are the paper's findings (Sec. V-A) at the
# tutorial's scale, one seed; trained to convergence the gain under the ceiling vanishes
# (docs/results_dense.md, `converged`).

# %%
dark = band["test_dark_ceiling"]
gains = {f: dark[Row(f, "amortized").label] - dark[Row(f, "none").label] for f in cfg.families}
tut.say("mean over 50-90 % autonomy under the dark ceiling, + VAE minus without: "
        + ", ".join(f"{f} {g:+.1f}" for f, g in gains.items()) + " points")
tut.claim("under the dark ceiling every family averts more crashes with the VAE (50-90 %)",
          all(g > 0 for g in gains.values()), gains=gains)
tut.claim("under the dark ceiling NLL alone averts fewer crashes than every row, with or without "
          "the VAE", all(dark["NLL"] < v for k, v in dark.items() if k != "NLL"), band=dark)
train = [v for k, v in band[TRAIN_SET].items() if k != "NLL"]
tut.claim("in the training environments every family, with or without the VAE, is within "
          "5 points of the others", max(train) - min(train) < 5, spread=max(train) - min(train))
