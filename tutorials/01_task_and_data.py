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
# # 1. The task and the data
#
# A robot car sees one camera image x* (64 x 36 pixels, 3 colours) and is given a sequence of
# 16 steering actions A (0.25 s each, so 4 s). It must predict, for every step t, the
# probability that it has collided by then: a cumulative 16-step label y (paper Sec. II,
# V). The paper's first experiment (Sec. V-A) trains in three environments and tests in
# environments of the *same geometry* with unseen textures, so a test image differs from the
# training images in how it looks, not in where the car can drive.
#
# This chapter generates that data at the tutorial's scale (cached under `runs/tutorial/`),
# draws one image per environment and one motion's labels, and counts the crashes.
#
# **Learning goals.** After this chapter you can
# * say what one motion is: an image x*, 16 steering actions, 16 cumulative labels;
# * read a crash rate and what the crashes hit from the data files;
# * explain why the test environments share the training geometry (Sec. V-A).

# %%
import numpy as np

from ppl_ood.data.figures import plot_grid
from ppl_ood.data.storage import crash_shares, read_motions
from ppl_ood.figures.common import new_figure
from ppl_ood.task import CRASH_STEP_2S, DT, HORIZON
from ppl_ood.tutorial import chapter

tut = chapter("01_task_and_data")
run = tut.run()  # data, models and predictions: made once (minutes), then cached
cfg = run.cfg
envs = [*cfg.train_envs, *cfg.test_envs]
data = {env: read_motions(run.data_file(env)) for env in envs}
tut.say(f"{cfg.motions} motions per environment; training {list(cfg.train_envs)}, "
        f"test {list(cfg.test_envs)}")

# %% [markdown]
# ## One image per environment
#
# `test` changes the walls and floor, `test_dark_ceiling` only the ceiling (the paper's own
# example of a change that should not matter, Sec. I), `test_all` all three.

# %%
fig = new_figure(2.2 * len(envs), 1.6, layout="constrained")
for k, env in enumerate(envs):
    ax = fig.add_subplot(1, len(envs), k + 1)
    ax.imshow(data[env].images[0])
    ax.set_title(env, fontsize=8)
    ax.axis("off")
tut.show(fig, "environments")

# %% [markdown]
# A grid of start images per environment (a training one and the one with everything
# changed), each titled with the step of its first collision, red when within 2 s:

# %%
for env in (cfg.train_envs[0], "test_all"):
    tut.show_file(plot_grid(run.data_file(env), tut.figure_path(f"grid_{env}"), rows=2, cols=6))

# %% [markdown]
# ## One motion's labels
#
# The label is cumulative: once the car has collided it stays collided, so y is a step
# function of t. A crash "within 2 s" is a collision by step 7 (t = 2 s), the paper's
# threshold for asking for help.

# %%
train = data[cfg.train_envs[0]]
crashed = train.collided[:, CRASH_STEP_2S].astype(bool)
k = int(np.flatnonzero(crashed)[0]) if crashed.any() else 0
fig = new_figure(7.0, 2.4, layout="constrained")
ax = fig.add_subplot(1, 2, 1)
ax.imshow(train.images[k])
ax.set_title(f"x* of motion {k}", fontsize=9)
ax.axis("off")
ax = fig.add_subplot(1, 2, 2)
t = DT * np.arange(1, HORIZON + 1)
ax.step(t, train.collided[k], where="post", label="collided by t")
ax.plot(t, train.actions[k], ".", ms=4, label="steering action")
ax.axvline(DT * (CRASH_STEP_2S + 1), color="grey", ls=":", label="2 s")
ax.set_xlabel("t (s)")
ax.legend(fontsize=7)
tut.show(fig, "one_motion")

# %% [markdown]
# ## How often the car crashes, and into what
#
# Same geometry means about the same crash rate in every environment: the controller that
# drove the motions does not see the textures. The hall is drawn large enough that 10-20 % of
# the random controller's motions crash within 2 s, the rate the paper's tables imply (a rule
# that averts 92.5 % of crashes at 90 % autonomy needs a crash rate of at most about 11 %;
# docs/data.md). The denser halls of the project's earlier runs are the `textures_dense`
# experiment.

# %%
rates = {env: float(data[env].collided[:, CRASH_STEP_2S].mean()) for env in envs}
for env in envs:
    shares = crash_shares(run.data_file(env)) or {}
    tut.say(f"{env:>18}: crashes within 2 s {100 * rates[env]:.1f} %, "
            f"within 4 s {100 * data[env].collided[:, -1].mean():.1f} %; what they hit: "
            + ", ".join(f"{kind} {100 * s:.0f} %" for kind, s in shares.items()))
train_rate = float(np.mean([rates[e] for e in cfg.train_envs]))

# %%
monotone = all(bool((np.diff(d.collided.astype(int), axis=1) >= 0).all()) for d in data.values())
tut.claim("every label is cumulative (never goes from collided back to free)", monotone)
tut.claim(
    "in every environment, training and test, between 10 % and 20 % of motions crash within 2 s "
    "(the paper's regime)",
    all(0.10 <= rates[e] <= 0.20 for e in envs),
    rates=rates,
)
tut.claim(
    "each test environment's 2-s crash rate is within 10 points of the training mean "
    "(same geometry)",
    all(abs(rates[e] - train_rate) <= 0.10 for e in cfg.test_envs),
    train_mean=train_rate, test={e: rates[e] for e in cfg.test_envs},
)
