r"""The contract kit: checks a new family or encoder posterior must pass before it is used.

Run it on your own part (``check_family(MyFamily)``, ``check_encoder("my_encoder")``); the
built-ins are tested through the same functions, parametrised over the registries, so a part is
tested by being registered. Each check raises ``AssertionError`` with a message that names the
part and what failed, and returns a small dict of what it measured.

- :func:`check_family`: shapes of the weight draws (S, P) and the probabilities (S, B, 16) in
  [0, 1]; the same seed gives the same initial weights and the same draws; posterior draws vary
  exactly when the family says it is ``stochastic``; one SVI step gives a finite loss; a
  save/load round trip through a checkpoint gives identical predictions and the registered name.
- :func:`check_encoder`: z of shape (S, B, D) (or the amortized guide), per-image diagnostics of
  shape (B,), the same seed gives the same predictive; draws vary when ``stochastic``; and, for an
  encoder that draws its own z (``closed_form=True``), the posterior of a linear-Gaussian decoder
  :math:`z \sim \mathcal N(0, I)`, :math:`x^* = W z + b + \mathcal N(0, s^2 I)`, whose exact
  posterior has covariance :math:`(I + W^\top W / s^2)^{-1}` and mean
  :math:`\Sigma W^\top (x^* - b) / s^2`, within a stated tolerance.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

#: A small predictor network, so that the checks take seconds.
TINY_NET = {
    "channels": (4, 4, 4, 4),
    "feature_dim": 8,
    "embed_dim": 4,
    "hidden_dim": 8,
    "head_dim": 4,
}


#: Experiment overrides of a tiny run (``load_experiment(name, "quick", TINY_RUN)``): small
#: enough for the test suite, large enough that every set has crashes and non-crashes. The
#: experiment tests and ``scripts/check_device.py`` use it.
#: The experiment the tiny runs use: the dense variant, where 40-50 % of motions crash within 2 s,
#: so that a dozen motions per set hold crashes (in the paper's regime, 10-20 %, they may not).
TINY_EXPERIMENT = "obstacles_dense"

TINY_RUN = {
    "motions": 48,
    "predictor_epochs": 1,
    "samples": 3,
    "test_motions": 24,
    "train_eval_motions": 12,
    "nll_samples": 2,
    "vae": {"epochs": 1},
    "families": {"bootstrap": {"num_members": 2}},
    "encoders": {"mcmc": {"motions": 1, "warmup_steps": 4, "mode_steps": 10}},
    "recon_images": 2,
    "latent_images": 4,
    "latent_samples": 3,
    "drive_steps": 4,
}


def _batch(b: int = 3, seed: int = 0) -> tuple[Tensor, Tensor, Tensor]:
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (b, 3, 36, 64), generator=g).float() / 255  # (B, 3, 36, 64)
    actions = torch.rand(b, 16, generator=g) * 2 - 1  # (B, 16)
    collided = (torch.rand(b, 16, generator=g) < 0.3).float().cummax(dim=1).values  # (B, 16)
    return images, actions, collided


def _build_family(family: Any, options: dict, seed: int):
    from ppl_ood.models.families import get_family
    from ppl_ood.models.families.base import PredictorFamily

    opts = {"net_config": TINY_NET, **options, "seed": seed}
    if isinstance(family, str):
        return get_family(family, **opts)
    if isinstance(family, type) and issubclass(family, PredictorFamily):
        return family(**opts)
    raise TypeError(f"family: pass a registered name or a PredictorFamily subclass, not {family!r}")


def check_family(family: Any, num_samples: int = 4, **options: Any) -> dict:
    """Check a family (registered name or class) against the contract; see the module doc.

    Args:
        family: A registered family name or a ``PredictorFamily`` subclass (registered, so
            that its checkpoint can be loaded back).
        num_samples: S of the draws checked.
        **options: Constructor options (e.g. ``num_members=2``); a tiny network is used unless
            ``net_config`` is given.

    Returns:
        ``{"name", "num_weights", "stochastic", "loss"}``.
    """
    import pyro

    from ppl_ood.models.io import load_family, save_family

    fam = _build_family(family, options, seed=3)
    name = fam.family_name
    who = f"family {name!r}"
    assert name, f"{who}: family_name is empty; register the class with @register_family"
    x, a, y = _batch()
    torch.manual_seed(0)
    with torch.no_grad():
        w = fam.sample_weight_draws(num_samples)
    assert w.shape == (num_samples, fam.num_weights), (
        f"{who}: sample_weight_draws({num_samples}) gave {tuple(w.shape)}, expected "
        f"(S={num_samples}, P={fam.num_weights})"
    )
    torch.manual_seed(0)
    p = fam.predict_probs(x, a, num_samples=num_samples)
    assert p.shape == (num_samples, 3, 16), f"{who}: predict_probs gave {tuple(p.shape)}"
    assert bool(((p >= 0) & (p <= 1)).all()), f"{who}: probabilities outside [0, 1]"
    # seeds reproduce: same seed, same initial weights and draws
    twin = _build_family(family, options, seed=3)
    s1, _ = fam.state()
    s2, _ = twin.state()
    assert s1.keys() == s2.keys() and all(torch.equal(s1[k], s2[k]) for k in s1), (
        f"{who}: two builds with seed 3 have different initial weights"
    )
    torch.manual_seed(0)
    p2 = twin.predict_probs(x, a, num_samples=num_samples)
    assert torch.equal(p, p2), f"{who}: the same seed gave other predictions"
    spread = float(p.std(0).max())
    if fam.stochastic:
        assert spread > 0, f"{who}: says stochastic, but its {num_samples} draws are identical"
    else:
        assert spread == 0, f"{who}: says not stochastic, but its draws differ ({spread:.3g})"
    # one SVI step
    pyro.clear_param_store()
    fam.train()
    svi = pyro.infer.SVI(fam.model, fam.guide, pyro.optim.Adam({"lr": 1e-3}), fam.elbo())
    loss = float(svi.step(x, a, y, num_data=3))
    fam.eval()
    assert torch.isfinite(torch.tensor(loss)), f"{who}: one SVI step gave loss {loss}"
    # save / load round trip
    with tempfile.TemporaryDirectory(prefix="ppl_ood_check_") as tmp:
        save_family(tmp, fam)
        back = load_family(tmp)
    assert back.family_name == name and type(back) is type(fam), (
        f"{who}: loaded back as {type(back).__name__} named {back.family_name!r}"
    )
    torch.manual_seed(1)
    q1 = fam.predict_probs(x, a, num_samples=num_samples)
    torch.manual_seed(1)
    q2 = back.predict_probs(x, a, num_samples=num_samples)
    assert torch.allclose(q1, q2, atol=1e-6), f"{who}: predictions change after save/load"
    return {
        "name": name,
        "num_weights": fam.num_weights,
        "stochastic": fam.stochastic,
        "loss": loss,
    }


class LinearGaussianDecoder:
    r"""A decoder with a closed-form posterior: :math:`p(x \mid z) = \mathcal N(W z + b, s^2 I)`.

    It offers what an encoder posterior may read of a VAE: ``likelihood(z)`` (batch shape
    ``z.shape[:-1]``, event shape (X,)), ``encode(x)`` (a deliberately poor amortized guess:
    the exact mean shifted by 0.5, scale 0.3) and ``latent_dim``.
    """

    def __init__(self, latent: int = 2, obs: int = 6, noise: float = 0.7, seed: int = 1):
        g = torch.Generator().manual_seed(seed)
        self.W = torch.randn(obs, latent, generator=g)  # (X, D)
        self.b = torch.randn(obs, generator=g)  # (X,)
        self.noise = noise
        self.latent_dim = latent

    def likelihood(self, z: Tensor):
        r""":math:`p(x \mid z)`, batch shape ``z.shape[:-1]``, event (X,)."""
        from torch.distributions import Independent, Normal

        return Independent(Normal(z @ self.W.T + self.b, self.noise), 1)

    def posterior(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The exact posterior mean (B, D) and covariance (D, D)."""
        prec = torch.eye(self.W.shape[1]) + self.W.T @ self.W / self.noise**2
        cov = torch.linalg.inv(prec)
        return (x - self.b) @ self.W @ cov / self.noise**2, cov

    def encode(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """A poor amortized guess: (mean + 0.5, 0.3), each (B, D)."""
        mean, _ = self.posterior(x)
        return mean + 0.5, torch.full_like(mean, 0.3)


def check_encoder(
    encoder: Any,
    num_samples: int = 8,
    closed_form: bool = False,
    closed_form_samples: int = 1000,
    tolerance: float = 0.15,
    **options: Any,
) -> dict:
    """Check an encoder posterior (registered name, with options) against the contract.

    Args:
        encoder: A registered encoder-posterior name.
        num_samples: S of the predictive check.
        closed_form: Also check its z against the exact posterior of
            :class:`LinearGaussianDecoder` (for encoders that draw their own z).
        closed_form_samples: Draws per image in that check.
        tolerance: Largest error of the posterior mean and standard deviation, in units of the
            exact posterior standard deviation.
        **options: The encoder's options.

    Returns:
        ``{"name", "needs_vae", "stochastic", "mean_error", "std_error"}`` (errors None without
        ``closed_form``).
    """
    from ppl_ood.inference.encoders import get_encoder
    from ppl_ood.inference.predictive import posterior_predictive
    from ppl_ood.models.families import get_family
    from ppl_ood.models.vae import VAE

    enc = get_encoder(encoder, "encoder", **options)
    who = f"encoder {enc.name!r}"
    torch.manual_seed(0)
    vae = VAE(latent_dim=3, channels=(4, 4, 4)).eval()
    fam = get_family("deterministic", net_config=TINY_NET)
    x, a, _ = _batch()
    b = x.shape[0]
    drawn = enc.draw(vae if enc.needs_vae else None, x, num_samples, seed=0)
    if drawn.z is not None:
        assert drawn.z.shape == (num_samples, b, 3), (
            f"{who}: draw() gave z of shape {tuple(drawn.z.shape)}, expected (S, B, D) = "
            f"({num_samples}, {b}, 3)"
        )
    for key, v in drawn.diagnostics.items():
        assert tuple(v.shape) == (b,), f"{who}: diagnostic {key!r} has shape {tuple(v.shape)}"
    results = [
        posterior_predictive(
            vae if enc.needs_vae else None, fam, x, a, encoder=enc.name,
            encoder_options=options, num_samples=num_samples, seed=5,
        )  # fmt: skip
        for _ in range(2)
    ]
    r = results[0]
    assert r.probs.shape == (num_samples, b, 16), f"{who}: probs {tuple(r.probs.shape)}"
    assert torch.equal(r.probs, results[1].probs), f"{who}: the same seed gave other predictions"
    if enc.stochastic and enc.needs_vae:
        assert float(r.ttc.std(0).max()) > 0 or drawn.use_guide, (
            f"{who}: says stochastic, but every sample gives the same time to collision"
        )
    out = {"name": enc.name, "needs_vae": enc.needs_vae, "stochastic": enc.stochastic}
    out |= {"mean_error": None, "std_error": None}
    if closed_form:
        dec = LinearGaussianDecoder()
        g = torch.Generator().manual_seed(2)
        xs = dec.likelihood(torch.randn(3, dec.latent_dim, generator=g)).sample()  # (3, X)
        got = enc.draw(dec, xs, closed_form_samples, seed=0)
        assert got.z is not None, f"{who}: closed_form needs an encoder that draws its own z"
        mean, cov = dec.posterior(xs)
        sd = cov.diagonal().sqrt()  # (D,)
        mean_err = float(((got.z.mean(0) - mean).abs() / sd).max())
        std_err = float(((got.z.std(0) - sd).abs() / sd).max())
        assert mean_err < tolerance and std_err < tolerance, (
            f"{who}: linear-Gaussian posterior off by {mean_err:.3f} (mean) and {std_err:.3f} "
            f"(std) posterior standard deviations; tolerance {tolerance}"
        )
        out |= {"mean_error": mean_err, "std_error": std_err}
    return out


def sleepy_task(index: int, out: str, seconds: float, pid_dir: str) -> dict:
    """A task for engine tests: note this process in ``pid_dir``, sleep, write ``out``.

    ``pid_dir`` names a folder that the test reads while the task runs (``pid:`` + the path,
    so that an engine does not ship it as an input); ``out`` is a normal output path.
    """
    import os
    import time

    note = Path(pid_dir.removeprefix("pid:")) / f"task_{index}_pid_{os.getpid()}"
    note.write_text(str(os.getpid()))
    time.sleep(seconds)
    Path(out).write_text(f"task {index}\n")
    return {"index": index, "pid": os.getpid()}


def failing_task(out: str) -> None:
    """A task for engine tests: write ``out``, then raise (what it wrote must not be lost)."""
    Path(out).write_text("written before the error\n")
    raise ValueError(f"failing_task: failed after writing {Path(out).name}")


__all__ = [
    "TINY_RUN",
    "TINY_EXPERIMENT",
    "TINY_NET",
    "LinearGaussianDecoder",
    "check_encoder",
    "check_family",
    "failing_task",
    "sleepy_task",
]
