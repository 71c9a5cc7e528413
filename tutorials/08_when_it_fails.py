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
# # 8. When it fails
#
# The method rests on one assumption (paper Sec. III-A): that training and test images share
# the same underlying factors of variation z ("the position of the road and locations of
# obstacles"), so that the VAE maps an unfamiliar x* back to analogues x that keep *what
# matters for the task*, here where the walls and boxes are. An unseen ceiling is such a case:
# the decoder repaints the ceiling (chapter 4 measures it). When the walls, the floor *and* the
# ceiling all change (`test_all`), the VAE has nothing familiar to hold on to: it still
# decodes analogues (chapter 4's reconstructions: sampled decodings full of per-pixel colour
# noise, whose mean decodings are blurred, washed-out scenes with a faint band of the training
# walls' red), and the predictor reads the sampled ones.
#
# The paper says what should happen then: "some out-of-distribution inputs may not have any
# in-distribution analogue that would be meaningful"; for a completely unfamiliar input the
# distribution over analogues "should be broad, resulting in highly uncertain predictions"
# (Sec. III-A). This chapter measures whether it is.

# %%
import numpy as np

from ppl_ood.evaluation.metrics import auroc, crashed_within_2s
from ppl_ood.evaluation.tables import table_markdown, thresholds_markdown
from ppl_ood.experiment import Row
from ppl_ood.figures import curves_figure
from ppl_ood.task import CRASH_STEP_2S
from ppl_ood.tutorial import chapter

tut = chapter("08_when_it_fails")
run = tut.run()
cfg = run.cfg

# %% [markdown]
# ## Does the predicted crash probability still rank the crashes?
#
# AUROC of P(crash within 2 s) against what happened: 0.5 is chance, below 0.5 ranks crashes
# *below* safe motions.

# %%
scores = {}
for s in ("train", "test_dark_ceiling", "test_all"):
    for fam in cfg.families:
        for enc in ("none", "amortized"):
            r = tut.predictions(s, fam, enc)
            y = crashed_within_2s(r["collided"])
            scores[(s, Row(fam, enc).label)] = auroc(r["mean_probs"][:, CRASH_STEP_2S], y)
for s in ("train", "test_dark_ceiling", "test_all"):
    tut.say(f"{s:>18}: AUROC " + ", ".join(
        f"{k[1]} {v:.2f}" for k, v in scores.items() if k[0] == s))

# %%
curves = tut.curves("test_all")  # every row's rule swept, as in chapter 7
tut.show(curves_figure(curves, title="test_all: crashes averted"), "curves_test_all")
table = tut.table("test_all")
print(table_markdown(table))
print("the beta that reaches each level (†: beta < 0)\n" + thresholds_markdown(table))
band = {row["method"]: float(np.mean(row["averted"])) for row in table["rows"]}
random_band = float(np.mean(table["random"]))
tut.say("test_all, crashes averted on the mean over 50-90 % autonomy: "
        + ", ".join(f"{k} {v:.1f}" for k, v in band.items())
        + f"; the random rule {random_band:.1f} %")

# %% [markdown]
# Every predictor, with or without the VAE, now ranks the crashes worse than chance: the
# unfamiliar textures do not just add noise, they flip what the net reads. The VAE does not
# repair it: its mean decodings are blurred scenes that, we read from the figures, are not of
# the scene in front of the car, and the spread of its analogues is not reliably broader than
# in the training environments (Sec. III-A expects it to be): the bootstrap + VAE's is, on the
# runs we have seen, but the other families' medians (printed below) move from run to run of
# the same preset, above and below their in-distribution values. The comparison that says how
# bad this is, is the random rule, which stops on motions at random and averts 1 - autonomy of
# the crashes (its mean over 50-90 % is printed above): every predictor row averts *fewer*
# crashes than that, so on `test_all` following the predictions is worse than stopping at
# random. The task-unaware NLL, which only says "this image is unlike the training images", is
# the one rule here above the random one: when *everything* is unfamiliar, asking for help on
# novelty beats both these predictors and chance.
#
# The same failure, in a form closer to the paper's motivation, appears with unfamiliar
# *obstacles* (the `obstacles` experiment: traffic cones, never seen in training, that the car
# must avoid): the VAE decodes a near cone into familiar floor or box, and the rows with the VAE
# avert fewer of the crashes the cones cause (docs/results_dense.md, the `obstacles` sections;
# the drive among cones in docs/drive.md). A sampled p(z | x*) (chapter 6's SMC) does not
# remove it either in the converged runs (docs/results_dense.md, the SMC tables): the
# overconfidence lies in the generative model, not only in the amortized encoder.

# %%
tut.claim("on test_all every row ranks the 2-s crashes below chance (AUROC < 0.5)",
          all(v < 0.5 for k, v in scores.items() if k[0] == "test_all"),
          auroc={k[1]: v for k, v in scores.items() if k[0] == "test_all"})
tut.claim("in the training environments every row ranks them well above chance (AUROC > 0.7)",
          all(v > 0.7 for k, v in scores.items() if k[0] == "train"),
          auroc={k[1]: v for k, v in scores.items() if k[0] == "train"})
spread = {}
for f in cfg.families:
    std = {s: tut.predictions(s, f, "amortized")["ttc_std"] for s in ("train", "test_all")}
    spread[Row(f, "amortized").label] = {s: float(np.median(v)) for s, v in std.items()}
for k, v in spread.items():
    tut.say(f"{k:>22}: median TTC std {v['train']:.3f} s in the training environments, "
            f"{v['test_all']:.3f} s on test_all")
tut.claim("with the VAE the bootstrap's median TTC std is larger on test_all than in the training "
          "environments (broader, as Sec. III-A says it should be)",
          spread[Row("bootstrap", "amortized").label]["test_all"]
          > spread[Row("bootstrap", "amortized").label]["train"], median_std=spread)
tut.claim("on test_all NLL alone averts more crashes than every row, with or without the VAE",
          all(band["NLL"] > v for k, v in band.items() if k != "NLL"), band=band)
tut.claim("on test_all every predictor row averts fewer crashes than the random rule, and NLL "
          "more (mean over 50-90 %)",
          all(v < random_band for k, v in band.items() if k != "NLL")
          and band["NLL"] > random_band, band=band, random=random_band)
