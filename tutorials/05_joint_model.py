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
# # 5. The joint model and the posterior predictive
#
# The method in one graph (paper Sec. III, Fig. 1b): latents z ~ N(0, I) explain the observed
# test image x* through the decoder; the same z decode an analogue x; the predictor with
# weights w reads x and the actions A and gives the collision labels y:
#
#     p(y | x*, A) = ∫∫∫ p(y | x, A, w) p(x | z) p(z | x*) p(w | data) dz dx dw.
#
# In Pyro this is one model, `joint_model`, with a plate of S Monte Carlo particles; its
# guide `amortized_guide` draws z from the VAE's encoder q(z | x*) and w from the family's
# weight posterior. Here is the source, read from the installed package (so it cannot drift
# from the code that ran):
#
# **Learning goals.** After this chapter you can
# * read the method as one Pyro model: z -> x*, z -> x, (x, A, w) -> y;
# * trace and replay the model on the guide's draws to look at the analogues;
# * turn S sampled probability curves into a distribution over the time to collision.

# %%
import inspect

import numpy as np
import pyro.poutine as poutine
import torch

from ppl_ood.evaluation.ttc import time_to_collision
from ppl_ood.experiment import TRAIN_SET
from ppl_ood.figures import curve_fan_figure, ttc_histogram_figure
from ppl_ood.figures.common import new_figure
from ppl_ood.inference.predictive import images_from_uint8, posterior_predictive
from ppl_ood.models.io import load_family, load_vae
from ppl_ood.models.joint import amortized_guide, joint_model
from ppl_ood.tutorial import chapter
from ppl_ood.workflow import read_rows

tut = chapter("05_joint_model")
print(inspect.getsource(joint_model))

# %% [markdown]
# ## One familiar and one unfamiliar image
#
# One motion of the training environments' held-out motions, one under the unseen dark
# ceiling. We run the guide, then the model *replayed* on the guide's draws (Pyro's
# `poutine.trace` and `poutine.replay`): the trace holds every site, so the decoded analogues
# x can be looked at.

# %%
run = tut.run()
vae = load_vae(tut.checkpoint("vae"))
fam = load_family(tut.checkpoint("bootstrap"))
S = run.cfg.samples
picks = {"familiar": TRAIN_SET, "unfamiliar": "test_dark_ceiling"}
motion = {}
for name, s in picks.items():
    files, idx = tut.eval_indices(s)
    r = read_rows(files, idx[:1])
    motion[name] = (images_from_uint8(r["images"]), torch.as_tensor(r["actions"]))

torch.manual_seed(1)  # other draws than posterior_predictive's (seed 0) below
traces = {}
with torch.no_grad():
    for name, (x_star, a) in motion.items():
        g = poutine.trace(amortized_guide).get_trace(vae, fam, x_star, a, S)
        traces[name] = poutine.trace(poutine.replay(joint_model, trace=g)).get_trace(
            vae, fam, x_star, a, S
        )
shapes = {k: tuple(traces["familiar"].nodes[k]["value"].shape) for k in ("z", "x", "probs")}
tut.say(f"sites of one trace (S = {S} particles, B = 1 image): {shapes}")
tut.claim("the trace holds S latents z, S decoded images x and S probability curves",
          shapes["z"][0] == S and shapes["x"] == (S, 1, 3, 36, 64)
          and shapes["probs"] == (S, 1, 16),
          shapes=shapes)

fig = new_figure(8.0, 2.6, layout="constrained")
for row, (name, (x_star, _)) in enumerate(motion.items()):
    xs = traces[name].nodes["x"]["value"][:4, 0].clamp(0, 1)  # (4, 3, 36, 64), as read
    for col, img in enumerate([x_star[0], *xs]):
        ax = fig.add_subplot(2, 5, 5 * row + col + 1)
        ax.imshow(img.permute(1, 2, 0).numpy())
        ax.set_title(f"{name}: x*" if col == 0 else f"x sample {col}", fontsize=7)
        ax.axis("off")
tut.show(fig, "x_star_and_analogues")

# %% [markdown]
# ## The distribution over time to collision
#
# Each particle's curve P(collided by t) gives one time to collision (TTC); S particles give
# S TTC samples. The library call `posterior_predictive` does the same as the trace above,
# in batches. The car's rule (Sec. III-D, V): ask for help when mean - beta * std of the TTC is
# below 2 s.

# %%
res = {name: posterior_predictive(vae, fam, x, a, num_samples=S, seed=tut.seed)
       for name, (x, a) in motion.items()}
for name, r in res.items():
    tut.show(curve_fan_figure(r.probs[:, 0].numpy(), title=f"{name}: {S} sampled curves"),
             f"curve_fan_{name}")
tut.show(ttc_histogram_figure({n: r.ttc[:, 0].numpy() for n, r in res.items()}, beta=1.0),
         "ttc_histograms")
for name, r in res.items():
    m, sd = float(r.ttc_mean[0]), float(r.ttc_std[0])
    tut.say(f"{name:>10}: TTC mean {m:.2f} s, std {sd:.2f} s, mean - 1 std {m - sd:.2f} s: "
            + ("ask for help" if m - sd < 2 else "drive on"))

# The trace path and the library path compute the same quantity: compare their TTC means.
ttc_trace = {n: float(time_to_collision(t.nodes["probs"]["value"][:, 0]).mean())
             for n, t in traces.items()}
ttc_lib = {n: float(r.ttc_mean[0]) for n, r in res.items()}
# Independent draws: they agree within Monte Carlo error, 4 standard errors of a mean of S.
tol = {n: 4 * float(r.ttc_std[0]) / S**0.5 + 0.01 for n, r in res.items()}
tut.claim("the replayed trace and posterior_predictive agree on the mean TTC within 4 Monte "
          "Carlo standard errors (independent draws)",
          all(abs(ttc_trace[n] - ttc_lib[n]) < tol[n] for n in res),
          trace=ttc_trace, library=ttc_lib, tolerance=tol)

# %% [markdown]
# Even the deterministic family gets a spread once the VAE is in the graph: its one weight
# vector reads S different analogues x.

# %%
std_det = tut.predictions(TRAIN_SET, "deterministic", "amortized")["ttc_std"]
share = float(np.mean(std_det > 0))
tut.say(f"deterministic + VAE: TTC std > 0 on {100 * share:.1f} % of the held-out motions "
        f"(median {np.median(std_det):.3f} s)")
tut.claim("with the VAE the deterministic family's TTC std is above 0 on at least 95 % of motions",
          share >= 0.95, share=share)
