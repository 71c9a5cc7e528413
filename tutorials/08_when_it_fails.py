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
# # 8. When everything is unfamiliar, and where it fails
#
# The method rests on one assumption (paper Sec. III-A): that training and test images share
# the same underlying factors of variation z ("the position of the road and locations of
# obstacles"), so that the VAE maps an unfamiliar x* back to analogues x that keep *what
# matters for the task*, here where the walls and boxes are. An unseen ceiling is such a case:
# the decoder repaints the ceiling (chapter 4 measures it). When the walls, the floor *and* the
# ceiling all change (`test_all`), nothing of the image's look is familiar; only the geometry
# is: the VAE still decodes analogues (chapter 4's reconstructions), and the predictor reads
# them.
#
# The paper says what should happen then: "some out-of-distribution inputs may not have any
# in-distribution analogue that would be meaningful"; for a completely unfamiliar input the
# distribution over analogues "should be broad, resulting in highly uncertain predictions"
# (Sec. III-A). This chapter measures what happens on `test_all` at the tutorial's scale, and
# then says where the method does fail.
#
# **Learning goals.** After this chapter you can
# * test the method's assumption (Sec. III-A) when everything about the image is new;
# * tell a gain of the mean from a gain of the spread;
# * say where the method fails in the project's larger runs, and where to read it.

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
# At this scale, in these environments, the VAE *repairs* the everything-unfamiliar set.
# Without it the families rank the crashes poorly, some below chance (AUROC < 0.5: crashes
# ranked *below* safe motions), because the unfamiliar textures flip what the net reads; with
# it every family ranks them well, averts more crashes than without it and more than the
# random rule, which stops on motions at random and averts 1 - autonomy of the crashes. The
# analogues keep the geometry (where the walls are) while replacing the look, which is what
# the paper's assumption needs. The task-unaware NLL, which only says "this image is unlike
# the training images", is unlike the image of *every* motion here, so it cannot tell the
# dangerous ones from the others and averts fewer crashes than every row with the VAE.
#
# Where it fails, measured in the project's larger runs (three training seeds each):
#
# * **Unfamiliar obstacles.** In the `obstacles` experiment (traffic cones, never seen in
#   training, where the car drives), every family averts *fewer* of the crashes the cones
#   cause with the VAE than without it, at every autonomy level, while the NLL alone is the
#   best rule on those crashes (docs/results_obstacles.md): reading the analogues, the
#   predictors stop for fewer cones than reading the raw image. Chapter 10's fourth exercise
#   builds such a scenario at the tutorial's scale.
# * **Not robustly on `test_all`.** Trained to convergence, the VAE's gain on `test_all` has
#   come out with either sign: every family gained in the latest three-seed run, two of the
#   four lost in one made on another kind of CPU (docs/results_textures_kl1.md), and
#   docs/generative_earlier.md measures that the VAE's training length alone can flip it.
#   And there every row, with the VAE or without, is reached with beta < 0: not where the paper's
#   risk-averse claim can be judged.
#
# The spread the paper expects (Sec. III-A: broad analogues, uncertain predictions) is there
# for the bootstrap with the VAE (its median TTC std, printed below, is larger on `test_all`
# than in training); it is not what the gains above are made of: chapter 7's ranking by
# (mean - 2) / std is, and the VAE's main effect is on the mean.

# %%
auroc_all = {k[1]: v for k, v in scores.items() if k[0] == "test_all"}
with_vae = {Row(f, "amortized").label for f in cfg.families}
tut.claim("on test_all every row with the VAE ranks the 2-s crashes well above chance "
          "(AUROC > 0.7), and at least one family without it below chance (AUROC < 0.5)",
          all(auroc_all[k] > 0.7 for k in with_vae)
          and any(v < 0.5 for k, v in auroc_all.items() if k not in with_vae), auroc=auroc_all)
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
tut.claim("on test_all every family averts more crashes with the VAE than without it, and every "
          "row with the VAE more than the random rule (mean over 50-90 %)",
          all(band[Row(f, "amortized").label] > max(band[Row(f).label], random_band)
              for f in cfg.families), band=band, random=random_band)
tut.claim("on test_all NLL alone averts fewer crashes than every row with the VAE",
          all(band["NLL"] < band[k] for k in with_vae), band=band)
