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

# %%
import numpy as np
import torch

from ppl_ood.data.generate import generate_env
from ppl_ood.data.storage import crash_shares, read_motions
from ppl_ood.evaluation.rules import sweep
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
vae = load_vae(run.checkpoint(0, "vae"))
S = run.cfg.samples
files, idx = run.eval_indices("test_dark_ceiling", 0)
dark = read_rows(files, idx[: tut.pick(150, 12)])
x_dark, a_dark = images_from_uint8(dark["images"]), torch.as_tensor(dark["actions"])


def averted(pred, collided):
    """Mean crashes averted (%) over 50-90 % autonomy of the rule mean - beta * std < 2 s."""
    c = sweep("uncertainty", collided, ttc_mean=pred.ttc_mean, ttc_std=pred.ttc_std)
    return float(np.mean(averted_table({"x": c})["rows"][0]["averted"]))


# %% [markdown]
# ## Exercise 1: another time-to-collision method
#
# The tutorial reads each sampled curve's *expected* crash time. `ttc="sampled"` draws a crash
# time from the curve instead, `ttc="threshold"` takes the first step where P >= 0.5. Which
# one spreads the TTC samples most, and why? (Hint: docs of
# `ppl_ood.evaluation.ttc.TTCMethod`.)

# %%
boot = load_family(run.checkpoint(0, "bootstrap"))
ttc = {m: predict_motions(vae, boot, x_dark, a_dark, num_samples=S, ttc=m, seed=0)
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

# %%
det = load_family(run.checkpoint(0, "deterministic"))
dec = {d: predict_motions(vae, det, x_dark, a_dark, num_samples=S, decode=d, seed=0)
       for d in ("sample", "mean")}
for d, p in dec.items():
    tut.say(f"deterministic + VAE, decode={d:>6}: median TTC std {np.median(p.ttc_std):.3f} s, "
            f"crashes averted (50-90 %) {averted(p, dark['collided']):.1f} %")
tut.claim("mean decoding leaves a spread (from z alone) on the dark-ceiling motions",
          np.median(dec["mean"].ttc_std) > 0,
          medians={d: float(np.median(p.ttc_std)) for d, p in dec.items()})

# %% [markdown]
# ## Exercise 3: a wider and a tempered BBB
#
# The tutorial's BBB has almost no spread (chapter 3): its posterior scales start at 1e-3 and
# a few epochs do not widen them. Train BBB with a wider start (`init_scale`), once with the
# KL term at full weight and once tempered (`kl_weight` below 1: the data count more than the
# prior), and compare their TTC std with the tutorial's BBB.

# %%
cfg = TrainConfig(epochs=tut.pick(3, 1), batch_size=64, seed=0, progress=False)
variants = {}
for name, kl in (("bbb, init_scale 0.05", 1.0), ("bbb, init_scale 0.05, kl_weight 0.1", 0.1)):
    variants[name] = build_model("bbb", seed=0, options={"init_scale": 0.05, "kl_weight": kl})
    train_from_files(variants[name], run.train_files(), tut.root / f"bbb_kl{kl:g}", cfg,
                     val_fraction=run.cfg.val_fraction, restart_on_mismatch=True)
bbb_run = load_family(run.checkpoint(0, "bbb"))
files, idx = run.eval_indices(TRAIN_SET, 0)
held = read_rows(files, idx[: tut.pick(150, 12)])
x_held, a_held = images_from_uint8(held["images"]), torch.as_tensor(held["actions"])
med = {name: float(np.median(predict_motions(None, f, x_held, a_held, encoder="none",
                                             num_samples=S, seed=0).ttc_std))
       for name, f in {"bbb (tutorial)": bbb_run, **variants}.items()}
tut.say("median TTC std without the VAE, held-out training motions: "
        + ", ".join(f"{k} {v:.3f} s" for k, v in med.items()))
tut.claim("both wider BBB posteriors give a larger TTC std than the tutorial's BBB",
          all(v > med["bbb (tutorial)"] for k, v in med.items() if k != "bbb (tutorial)"),
          medians=med)

# %% [markdown]
# ## Exercise 4: your own scenario, with cones
#
# A scenario is a TOML file (docs/data.md): walls, objects, textures per environment. Write
# one with the tutorial's hall and training textures (those of `train_a`) plus traffic cones,
# which no training environment has, generate motions, and ask: what share of the crashes do
# the cones cause, and does the predictor see them?

# %%
scenario = """
[scenario]
name = "my_cones"
description = "the textures hall of train_a with five traffic cones"

[base]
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
description = "five cones in the rooms"
add_objects = [
  { kind = "cone", pose = [4, 4] }, { kind = "cone", pose = [10, 9] },
  { kind = "cone", pose = [15, 4] }, { kind = "cone", pose = [3, 11] },
  { kind = "cone", pose = [9.5, 2.5] },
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
hit = (m.hit_kind_names() == "cone") & m.collided[:, CRASH_STEP_2S].astype(bool)
x_c, a_c = images_from_uint8(m.images), torch.as_tensor(m.actions)
asks = {}
for enc in ("none", "amortized"):
    p = predict_motions(vae if enc == "amortized" else None, boot, x_c, a_c, encoder=enc,
                        num_samples=S, seed=0)
    stop = p.ttc_mean - p.ttc_std < 2  # the rule at beta = 1
    asks[enc] = {"cone crashes": float(np.mean(stop[hit])), "all motions": float(np.mean(stop))}
    tut.say(f"bootstrap, encoder {enc:>9}: the car asks for help (beta = 1) on "
            f"{100 * asks[enc]['cone crashes']:.0f} % of the {int(hit.sum())} cone crashes "
            f"within 2 s, on {100 * asks[enc]['all motions']:.0f} % of all motions")

# %% [markdown]
# The answer on this run: the predictor hardly sees the cones. With or without the VAE the car
# stops on a smaller share of the cone crashes than of the motions overall: an unfamiliar
# object is exactly where the method should worry, and here it does not (chapter 8).

# %%
tut.claim("with and without the VAE the car stops on a smaller share of the cone crashes than "
          "of all motions", all(v["cone crashes"] < v["all motions"] for v in asks.values()),
          asks=asks)
