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
# # 2. A deterministic net out of distribution: wrong, and nothing says so
#
# The paper's starting point (Sec. I, II): a network trained on one distribution of images
# can give confident, wrong predictions on images unlike any it was trained on, and nothing in
# its output says that it is guessing. Here the predictor p(y | x*, A) is one network with
# point weights (the `deterministic` family, trained by MAP), evaluated on held-out motions of
# the training environments and on the three test environments of chapter 1.
#
# A score that does not flatter: the label negative log-likelihood (NLL), the mean over motions
# and the 16 steps of -log p(y_t | x*, A), against the *base rate*, a predictor that ignores the
# image and predicts, for every step, the share of training motions that had collided by then.
# A model that knows nothing should do no worse than the base rate; an overconfident one does.
# Two more numbers per set: the expected calibration error (ECE) at 2 s, and the share of the
# net's 2-s probabilities that are *confident*, below 0.1 or above 0.9.
#
# **Learning goals.** After this chapter you can
# * score a predictor against the base rate with the label NLL;
# * read calibration (ECE) and the share of confident probabilities in and out of distribution;
# * explain why one network's output cannot say that an input is unfamiliar.

# %%
import numpy as np

from ppl_ood.data.storage import read_motions
from ppl_ood.evaluation.metrics import expected_calibration_error
from ppl_ood.figures.common import new_figure
from ppl_ood.task import CRASH_STEP_2S
from ppl_ood.tutorial import chapter

tut = chapter("02_overconfident_net")
run = tut.run()
sets = ["train", *run.cfg.test_envs]


def label_nll(probs, collided, eps=1e-4):
    """Mean Bernoulli NLL (nats per step) of probabilities (N, 16) against 0/1 labels."""
    p = np.clip(probs, eps, 1 - eps)
    y = collided.astype(float)
    return float(-(y * np.log(p) + (1 - y) * np.log1p(-p)).mean())


# The base rate: per step, the share of *training* motions collided by then.
train_collided = np.concatenate([read_motions(f).collided for f in run.train_files()])
base = train_collided.mean(0)  # (16,)

# %%
scores = {}
for s in sets:
    r = tut.predictions(s, "deterministic")
    y = r["collided"]
    scores[s] = {
        "net": label_nll(r["mean_probs"], y),
        "base rate": label_nll(np.broadcast_to(base, y.shape), y),
        "ece_2s": float(expected_calibration_error(r["mean_probs"], y)[CRASH_STEP_2S]),
        "confident": float(np.mean(np.abs(r["mean_probs"][:, CRASH_STEP_2S] - 0.5) > 0.4)),
    }
    tut.say(f"{s:>18}: label NLL of the net {scores[s]['net']:.3f}, of the base rate "
            f"{scores[s]['base rate']:.3f} nats per step; ECE at 2 s {scores[s]['ece_2s']:.3f}; "
            f"{100 * scores[s]['confident']:.1f} % of its 2-s probabilities below 0.1 or above 0.9")

# %%
fig = new_figure(6.0, 2.6, layout="constrained")
ax = fig.add_subplot(1, 1, 1)
x = np.arange(len(sets))
ax.bar(x - 0.2, [scores[s]["net"] for s in sets], 0.4, label="deterministic net")
ax.bar(x + 0.2, [scores[s]["base rate"] for s in sets], 0.4, label="base rate", color="grey")
ax.set_xticks(x, sets, fontsize=8)
ax.set_ylabel("label NLL (nats per step)")
ax.legend(fontsize=8)
tut.show(fig, "label_nll")

# %% [markdown]
# In the training environments the net beats the base rate: it has learned where the walls
# are. Out of distribution its calibration error grows on every test set (the ECEs above), and
# the confident shares above say *how* it goes wrong: in distribution many of its 2-s
# probabilities are near 0 or 1, on every test set none or almost none are. Out of
# distribution this net is not overconfident; it hedges, with probabilities in the middle, and
# when everything is unfamiliar (`test_all`) its label NLL is worse than the base rate's
# (chapter 7 shows that it also puts the predicted time to collision below 2 s for most
# unfamiliar images, so the car would stop on nearly everything).
#
# Hedging is not knowing *that* it is out of distribution: a probability of 0.4 on a familiar
# image and on an unfamiliar one look the same to the car, and the net gives no second number
# that says which is which. That is the failure the rest of the tutorial addresses. (In the
# earlier, denser environments, where 40-50 % of motions crash, the same preset's net was
# confidently wrong on two of the test sets instead; docs/results_dense.md.)

# %%
conf = {s: scores[s]["confident"] for s in sets}
tut.claim("in distribution the net's label NLL is below the base rate's",
          scores["train"]["net"] < scores["train"]["base rate"], train=scores["train"])
tut.claim("on test_all the net's label NLL is above the base rate's (worse than ignoring x*)",
          scores["test_all"]["net"] > scores["test_all"]["base rate"], test_all=scores["test_all"])
tut.claim("on every test set its calibration error at 2 s is more than twice that in "
          "distribution", all(scores[s]["ece_2s"] > 2 * scores["train"]["ece_2s"]
                              for s in run.cfg.test_envs),
          ece={s: scores[s]["ece_2s"] for s in sets})
tut.claim("on every test set fewer than a tenth as many of its 2-s probabilities are near 0 or 1 "
          "as in distribution (it hedges out of distribution)",
          all(conf[s] < 0.1 * conf["train"] for s in run.cfg.test_envs), confident=conf)
