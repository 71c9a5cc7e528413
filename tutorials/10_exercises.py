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
# # 10. Exercises, with solutions that run
#
# Each exercise states a question; the cell after it is one solution, run on the tutorial's
# cached models. Try your own before reading it. They revisit the time to collision and the
# rule (paper Sec. III-D), the decoding of analogues (Sec. III-C), Bayes by backprop (one of
# the weight posteriors of Sec. V) and unfamiliar obstacles (Sec. V-B).
#
# **Learning goals.** After this chapter you can
# * change one thing at a time and answer a question with the run (TTC method, decoding, BBB);
# * write a scenario TOML with unfamiliar objects and measure what the car does among them;
# * use the random rule as the reference of every crashes-averted number.

# %%
import numpy as np
import torch

from ppl_ood.data.generate import generate_env
from ppl_ood.data.storage import crash_shares, read_motions
from ppl_ood.evaluation.rules import get_rule, sweep
from ppl_ood.evaluation.tables import averted_table
from ppl_ood.experiment import TRAIN_SET
from ppl_ood.inference.batched import predict_motions
from ppl_ood.inference.predictive import images_from_uint8
from ppl_ood.inference.records import TrainConfig
from ppl_ood.models.io import load_family, load_vae
from ppl_ood.sim.scenarios import get_env
from ppl_ood.task import CRASH_STEP_2S
from ppl_ood.tutorial import chapter
from ppl_ood.workflow import build_model, read_rows, train_from_files

tut = chapter("10_exercises")
run = tut.run()
vae = load_vae(tut.checkpoint("vae"))
S = run.cfg.samples
files, idx = tut.eval_indices("test_dark_ceiling")
dark = read_rows(files, idx[: tut.pick(150, 12)])
x_dark, a_dark = images_from_uint8(dark["images"]), torch.as_tensor(dark["actions"])


def averted(pred, collided):
    """Mean crashes averted (%) over 50-90 % autonomy of the rule mean - beta * std < 2 s."""
    c = sweep("uncertainty", collided, ttc_mean=pred.ttc_mean, ttc_std=pred.ttc_std)
    return float(np.mean(averted_table({"x": c})["rows"][0]["averted"]))


# The reference every crashes-averted number is read against: stopping at random averts
# 1 - autonomy of the crashes, 30 % on the mean over 50-90 %.
RANDOM = float(np.mean(averted_table({})["random"]))
tut.say(f"the random rule averts {RANDOM:.1f} % of the crashes on the mean over 50-90 % autonomy")


# %% [markdown]
# ## Exercise 1: another time-to-collision method
#
# The tutorial reads each sampled curve's *expected* crash time. `ttc="sampled"` draws a crash
# time from the curve instead, `ttc="threshold"` takes the first step where P >= 0.5. Which
# one spreads the TTC samples most, and why? (Hint: docs of
# `ppl_ood.evaluation.ttc.TTCMethod`.)

# %% tags=["solution"]
boot = load_family(tut.checkpoint("bootstrap"))
ttc = {m: predict_motions(vae, boot, x_dark, a_dark, num_samples=S, ttc=m, seed=tut.seed)
       for m in ("expected", "sampled", "threshold")}
for m, p in ttc.items():
    tut.say(f"ttc={m:>9}: median TTC std {np.median(p.ttc_std):.3f} s, crashes averted "
            f"(50-90 %) {averted(p, dark['collided']):.1f} %")
tut.claim("the sampled TTC spreads most (it adds the coin flip of each curve to the spread)",
          np.median(ttc["sampled"].ttc_std) > max(np.median(ttc["expected"].ttc_std),
                                                  np.median(ttc["threshold"].ttc_std)),
          medians={m: float(np.median(p.ttc_std)) for m, p in ttc.items()})

# %% [markdown]
# ## Exercise 2: mean decoding
#
# The predictor reads x ~ p(x | z), pixel noise included. What if it reads the decoder's mean
# image instead (`decode="mean"`)? Then all the spread from the VAE comes from z alone.
# How much of the deterministic + VAE spread goes, and does the car then avert more or fewer
# crashes under the dark ceiling? (Chapter 4 measures the first on its own motions.)

# %% tags=["solution"]
det = load_family(tut.checkpoint("deterministic"))
dec = {d: predict_motions(vae, det, x_dark, a_dark, num_samples=S, decode=d, seed=tut.seed)
       for d in ("sample", "mean")}
avert = {d: averted(p, dark["collided"]) for d, p in dec.items()}
for d, p in dec.items():
    tut.say(f"deterministic + VAE, decode={d:>6}: median TTC std {np.median(p.ttc_std):.3f} s, "
            f"crashes averted (50-90 %) {avert[d]:.1f} % (random rule {RANDOM:.1f} %)")
share = 1 - np.mean(dec["mean"].ttc_std ** 2) / np.mean(dec["sample"].ttc_std ** 2)
tut.say(f"the answer on this run: pixel noise is {100 * share:.0f} % of the TTC variance; "
        f"reading the mean decoding averts {abs(avert['mean'] - avert['sample']):.1f} points "
        + ("more" if avert["mean"] > avert["sample"] else "fewer") + f" crashes on these "
        f"{len(x_dark)} dark-ceiling motions (one seed; chapter 7 gives the scale of the "
        "bootstrap intervals on such differences)")
tut.claim("mean decoding leaves a spread (from z alone) on the dark-ceiling motions",
          np.median(dec["mean"].ttc_std) > 0,
          medians={d: float(np.median(p.ttc_std)) for d, p in dec.items()})

# %% [markdown]
# ## Exercise 3: a wider and a tempered BBB
#
# The tutorial's BBB has almost no spread (chapter 3): its posterior scales start at
# `init_scale` 1e-3 and a few epochs do not widen them. Two questions, each answered by
# changing one thing only (same epochs, same seed, same data):
#
# 1. Does a wider start (`init_scale` 0.05 instead of 1e-3, KL at full weight) give a larger
#    TTC spread after the same training?
# 2. At that wider start, does tempering the KL term (`kl_weight` 0.1: the data count more
#    than the prior) give a larger or a smaller TTC spread?

# %% tags=["solution"]
cfg = TrainConfig(epochs=tut.pick(3, 1), batch_size=64, seed=tut.seed, progress=False)
VARIANTS = {"init 1e-3, kl 1": (1e-3, 1.0), "init 0.05, kl 1": (0.05, 1.0),
            "init 0.05, kl 0.1": (0.05, 0.1)}
variants = {}
for name, (init, kl) in VARIANTS.items():
    variants[name] = build_model("bbb", seed=tut.seed,
                                 options={"init_scale": init, "kl_weight": kl})
    train_from_files(variants[name], run.train_files(),
                     tut.work_dir / f"bbb_init{init:g}_kl{kl:g}", cfg,
                     val_fraction=run.cfg.val_fraction, restart_on_mismatch=True)
files, idx = tut.eval_indices(TRAIN_SET)
held = read_rows(files, idx[: tut.pick(150, 12)])
x_held, a_held = images_from_uint8(held["images"]), torch.as_tensor(held["actions"])
med = {name: float(np.median(predict_motions(None, f, x_held, a_held, encoder="none",
                                             num_samples=S, seed=tut.seed).ttc_std))
       for name, f in variants.items()}
q_scale = {name: float(f.scale().median()) for name, f in variants.items()}
for name in variants:
    tut.say(f"bbb {name:>17}, {cfg.epochs} epochs: median posterior scale of a weight "
            f"{q_scale[name]:.4f}, median TTC std without the VAE {med[name]:.3f} s "
            "(held-out training motions)")
tut.say(f"the weight prior's standard deviation: {variants['init 0.05, kl 1'].prior_scale:g}")
wider = med["init 0.05, kl 1"] > med["init 1e-3, kl 1"]
tempered = med["init 0.05, kl 0.1"] > med["init 0.05, kl 1"]
change = med["init 0.05, kl 0.1"] / med["init 0.05, kl 1"] - 1
tut.say("the answers on this run: 1. the wider start gives a "
        + ("larger" if wider else "smaller") + " TTC spread; 2. tempering gives a "
        + ("larger" if tempered else "smaller") + f" one, by {100 * abs(change):.1f} %")
tut.claim("1. at the same epochs and KL weight, starting the scales at 0.05 gives a larger median "
          "TTC std than starting at 1e-3", wider, medians=med, scales=q_scale)
tut.claim("2. at the same start and epochs, tempering the KL (kl_weight 0.1) moves the median "
          "TTC std by less than 10 % (larger on some seeds, smaller on others)",
          abs(change) < 0.1, change=change, medians=med, scales=q_scale)

# %% [markdown] tags=["solution"]
# Why tempering barely moves the predictions while it narrows q: the KL term pulls every
# weight's posterior scale toward the prior's (printed above, far wider than 0.05), so a
# smaller `kl_weight` lets the data shrink the scales more, and the median scales printed
# above are smaller with it. The TTC spread is not the width of q alone: it is how much the
# predicted curves move under those weight draws, which also depends on where the means went
# (the KL term also pulls the means toward 0), so the two effects can cancel; over the three
# seeds of the record the spread moved by a few per cent, up on one seed and down on two.
# After these few epochs the scales have moved little from where they started (the second
# claim below), so the start decides most of the spread.

# %% tags=["solution"]
tut.claim("tempering (kl_weight 0.1) gives smaller median posterior scales than kl_weight 1 at "
          "the same start and epochs", q_scale["init 0.05, kl 0.1"] < q_scale["init 0.05, kl 1"],
          scales=q_scale)
tut.claim("after these epochs every variant's median posterior scale is within a factor 2 of "
          "its start", all(0.5 < q_scale[k] / VARIANTS[k][0] < 2 for k in VARIANTS),
          scales=q_scale, starts={k: v[0] for k, v in VARIANTS.items()})

# %% [markdown]
# ## Exercise 4: your own scenario, with cones
#
# A scenario is a TOML file (docs/data.md): walls, objects, textures per environment. Write
# one with the tutorial's hall and training textures (those of `train_a`) plus traffic cones,
# which no training environment has, generate motions, and ask: what share of the crashes do
# the cones cause, and does the predictor see them?

# %% tags=["solution"]
scenario = """
[scenario]
name = "my_cones"
description = "the textures hall of train_a with 25 traffic cones"

[base]
scale = 2.25  # the tutorial's hall: the 18 x 13 plan below drawn 2.25 times larger
wall_height = 1.0
wall_thickness = 0.1
walls = [
  { points = [[0, 0], [18, 0], [18, 13], [0, 13]], closed = true },
  { points = [[7, 0], [7, 6]] },
  { points = [[12, 13], [12, 8.5], [13.5, 8.5]] },
]
objects = [
  { kind = "box", pose = [12, 3.5, 0], size = [0.6, 0.6, 1.0], texture = "wall" },
  { kind = "box", pose = [3.5, 9.5, 0], size = [0.6, 0.6, 1.0], texture = "wall" },
]

[base.textures]
ceiling = { kind = "plain", colors = [[215, 215, 210]] }
floor = { kind = "checkers", colors = [[95, 95, 95], [165, 165, 165]], cells = 2, seed = 2 }

[base.textures.wall]
kind = "bricks"
colors = [[170, 60, 40], [225, 215, 200]]
cells = 4
jitter = 0.3
scale = 0.6
seed = 1

[env.cones]
description = "25 cones on a grid over the rooms"
# 25 cones, chosen from the crash share alone before any prediction (400 motions, seed 0):
# 5 cones caused 3 % of the 2-s crashes in this larger hall, 15 cones 11 %, 25 cones 23 %
# (the obstacles experiment's test_cones: 28 %).
add_objects = [
  { kind = "cone", pose = [2.5, 2.5] },
  { kind = "cone", pose = [5, 2.5] },
  { kind = "cone", pose = [9.5, 2.5] },
  { kind = "cone", pose = [14.5, 2.5] },
  { kind = "cone", pose = [16, 2.5] },
  { kind = "cone", pose = [2.5, 4.5] },
  { kind = "cone", pose = [5, 4.5] },
  { kind = "cone", pose = [9.5, 4.5] },
  { kind = "cone", pose = [14.5, 4.5] },
  { kind = "cone", pose = [16, 4.5] },
  { kind = "cone", pose = [2.5, 6.5] },
  { kind = "cone", pose = [5, 6.5] },
  { kind = "cone", pose = [9.5, 6.5] },
  { kind = "cone", pose = [14.5, 6.5] },
  { kind = "cone", pose = [16, 6.5] },
  { kind = "cone", pose = [2.5, 8.5] },
  { kind = "cone", pose = [5, 8.5] },
  { kind = "cone", pose = [9.5, 8.5] },
  { kind = "cone", pose = [14.5, 8.5] },
  { kind = "cone", pose = [16, 8.5] },
  { kind = "cone", pose = [2.5, 10.5] },
  { kind = "cone", pose = [5, 10.5] },
  { kind = "cone", pose = [9.5, 10.5] },
  { kind = "cone", pose = [14.5, 10.5] },
  { kind = "cone", pose = [16, 10.5] },
]
"""
folder = tut.root / "my_scenarios"
folder.mkdir(parents=True, exist_ok=True)
(folder / "my_cones.toml").write_text(scenario)
path = tut.root / "my_data" / "cones.h5"
spec = get_env("my_cones", "cones", [folder])
generate_env(spec, tut.pick(400, 24), seed=0, out_path=path, resume=True, progress=False)
shares = crash_shares(path) or {}
tut.say("crashes within 2 s by what they hit: "
        + ", ".join(f"{k} {100 * v:.0f} %" for k, v in shares.items()))
tut.claim("the cones cause some of the crashes (at least 5 % of those within 2 s)",
          shares.get("cone", 0.0) >= 0.05, shares=shares)

m = read_motions(path)
crash = m.collided[:, CRASH_STEP_2S].astype(bool)
hit = (m.hit_kind_names() == "cone") & crash
other = crash & ~hit
x_c, a_c = images_from_uint8(m.images), torch.as_tensor(m.actions)
rule = get_rule("uncertainty")
asks = {}
for enc in ("none", "amortized"):
    p = predict_motions(vae if enc == "amortized" else None, boot, x_c, a_c, encoder=enc,
                        num_samples=S, seed=tut.seed)
    inputs = {"ttc_mean": p.ttc_mean, "ttc_std": p.ttc_std}
    # The same autonomy for both rows: the beta that reaches 70 % on these motions.
    beta = float(sweep(rule, m.collided, **inputs).thresholds_at(0.7)[0, 0])
    stop = rule.intervene(beta, **inputs)
    asks[enc] = {"beta": beta, "autonomy": 1 - float(stop.mean()),
                 "cone crashes": float(stop[hit].mean()),
                 "other crashes": float(stop[other].mean())}
    a = asks[enc]
    tut.say(f"bootstrap, encoder {enc:>9}, beta {beta:+.2f} ({100 * a['autonomy']:.0f} % "
            f"autonomy): the car stops on {100 * a['cone crashes']:.0f} % of the "
            f"{int(hit.sum())} cone crashes within 2 s and on {100 * a['other crashes']:.0f} % "
            f"of the {int(other.sum())} other crashes; stopping at random would stop on "
            f"{100 * (1 - a['autonomy']):.0f} % of each")

# %% [markdown] tags=["solution"]
# The answer on this run, at the same autonomy (70 %) for both rows: the predictor hardly sees
# the cones. With or without the VAE the car stops on a smaller share of the cone crashes than
# of the crashes into walls and boxes, and on fewer of them than a random rule would: an
# unfamiliar object is exactly where the method should worry, and here it does not. With the
# VAE it stops on even fewer of them than without it: reading the analogues, the predictor
# sees less of a cone than in the raw image (the project's `obstacles` experiment measures
# the same over three converged seeds, docs/results_obstacles.md). The cone crashes are few
# (their number is printed above), so read the shares as coarse.

# %% tags=["solution"]
tut.claim("at 70 % autonomy, with and without the VAE, the car stops on a smaller share of the "
          "cone crashes than of the other crashes",
          all(v["cone crashes"] < v["other crashes"] for v in asks.values()), asks=asks)
tut.claim("at 70 % autonomy it stops on a smaller share of the cone crashes with the VAE than "
          "without it", asks["amortized"]["cone crashes"] < asks["none"]["cone crashes"],
          asks=asks)
tut.claim("at 70 % autonomy, with and without the VAE, it stops on a smaller share of the cone "
          "crashes than a random rule (1 - autonomy)",
          all(v["cone crashes"] < 1 - v["autonomy"] for v in asks.values()), asks=asks)
