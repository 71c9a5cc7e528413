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
# # 9. Add your own family
#
# Every swappable part (weight-posterior families, encoder posteriors, pixel likelihoods,
# decision rules) is a class registered by name; the name then works wherever a built-in one
# does: the command line, experiment TOML files, checkpoints. Here, in under 40 lines, a new
# family: the MAP weights with multiplicative Gaussian noise, w = w_MAP * (1 + sigma * eps), a
# crude posterior in the spirit of Gaussian dropout (one more approximation of the weight
# integral of Sec. II).
# It trains exactly like the deterministic family (its guide is the same point mass); only the
# draws at prediction time differ.
#
# **Learning goals.** After this chapter you can
# * write a weight-posterior family as a Pyro model and guide, and register it by name;
# * check it with the contract kit (ppl_ood.testing.check_family);
# * train it and run it with and without the VAE like a built-in family.

# %%
import numpy as np
import torch

from ppl_ood import register_family
from ppl_ood.experiment import TRAIN_SET
from ppl_ood.inference.batched import predict_motions
from ppl_ood.inference.predictive import images_from_uint8
from ppl_ood.inference.records import TrainConfig
from ppl_ood.models.families import DeterministicFamily
from ppl_ood.models.io import load_vae
from ppl_ood.testing import check_family
from ppl_ood.tutorial import chapter, source_of
from ppl_ood.workflow import build_model, read_rows, train_from_files

tut = chapter("09_your_own_family")


@register_family("noisy_map")
class NoisyMAP(DeterministicFamily):
    """MAP weights, drawn as w = w_MAP * (1 + sigma * eps), eps ~ N(0, I), at prediction."""

    stochastic = True

    def __init__(self, net_config=None, prior_scale=1.0, seed=0, pyro_name=None, sigma=0.1):
        super().__init__(net_config, prior_scale, seed, pyro_name)
        self.sigma = float(sigma)

    def options(self):
        """Constructor options saved in the checkpoint (so it loads back by name)."""
        return super().options() | {"sigma": self.sigma}

    def sample_weight_draws(self, num_samples):
        """(S, P) noisy copies of the MAP weights."""
        loc = self.loc.detach()
        return loc * (1 + self.sigma * torch.randn(num_samples, loc.shape[0]))

    def _predict_probs(self, images, actions, num_samples, chunk):
        w = self.sample_weight_draws(num_samples)
        return self._probs_for(w, images, actions, chunk)


lines = len(source_of(NoisyMAP).splitlines())  # inspect.getsource, also in a notebook
tut.say(f"the family is {lines} lines")
tut.claim("the family is under 40 lines", lines < 40, lines=lines)
try:  # shapes, seeds, one SVI step, save and load by name; a failed check raises
    report, failure = check_family("noisy_map", sigma=0.2), None
except AssertionError as e:
    report, failure = {}, str(e)
tut.claim("it passes the contract kit (ppl_ood.testing.check_family)", failure is None,
          report=report, failure=failure)

# %% [markdown]
# ## Train it and run it
#
# The same job `ppl-ood train predictor --family noisy_map` runs (with `--plugin` naming the
# module that registers it), on the tutorial's training motions.

# %%
run = tut.run()
out = tut.work_dir / "noisy_map"
fam = build_model("noisy_map", seed=tut.seed, options={"sigma": 0.1})
cfg = TrainConfig(epochs=tut.pick(4, 1), batch_size=64, seed=tut.seed, progress=False)
train_from_files(fam, run.train_files(), out, cfg, val_fraction=run.cfg.val_fraction,
                 restart_on_mismatch=True)
vae = load_vae(tut.checkpoint("vae"))
stats = {}
for s in (TRAIN_SET, "test_all"):
    files, idx = tut.eval_indices(s)
    r = read_rows(files, idx)
    for enc in ("none", "amortized"):
        pred = predict_motions(vae if enc == "amortized" else None, fam,
                               images_from_uint8(r["images"]), torch.as_tensor(r["actions"]),
                               encoder=enc, num_samples=run.cfg.samples, seed=tut.seed)
        stats[(s, enc)] = float(np.median(pred.ttc_std))
        tut.say(f"noisy_map, {s:>8}, encoder {enc:>9}: median TTC std {stats[(s, enc)]:.3f} s")
tut.claim("its TTC std is above 0 without the VAE (the weight noise alone gives a spread)",
          stats[(TRAIN_SET, "none")] > 0, stats={f"{k[0]}/{k[1]}": v for k, v in stats.items()})
