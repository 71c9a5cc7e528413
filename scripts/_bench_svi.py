"""Benchmark: one Pyro SVI training step of each family against the same step in plain PyTorch.

For every registered family the Pyro step is ``pyro.infer.SVI.step`` on the family's own model,
guide and ELBO (with :class:`~ppl_ood.inference.optim.FusedAdam`, Pyro validation off, as
``train_family`` runs it). The baseline is the same update written by hand: the same network
function, batch and Adam settings; the MAP loss (BCE summed and scaled by ``N/B`` plus the
Gaussian prior) for ``deterministic`` and ``bootstrap`` (one member), the relaxed masks and
Gal et al.'s regulariser for ``concrete_dropout``, and a hand-written Bayes-by-backprop step with
the analytic Gaussian KL for ``bbb``. Both are timed in the same run on one thread, interleaved
(warm-up, then the median of repeats). Target: ratio <= 1.2 for every family.

The VAE's step (``MeanField_ELBO``, analytic Gaussian KL) is timed the same way (``"vae"``;
not part of ``max_ratio``).

``"bf16"``: the same Pyro SVI step of the VAE and of every family in fp32 and under
``torch.autocast("cpu", dtype=torch.bfloat16)``, timed interleaved in this run (``speedup`` =
fp32 time / bf16 time), and how far the loss moves: ``loss_rel_diff`` is
|loss_bf16 - loss_fp32| / |loss_fp32| of one ELBO evaluation at the same parameters and seed.
The steps run under :func:`ppl_ood.inference.precision.autocast`, what ``--precision bf16``
uses in training (weights, optimiser state and validation stay fp32).

``run(tiny=True)`` uses a smaller batch and fewer repeats (< 20 s, for the test suite).
"""

from __future__ import annotations

import statistics
import time

import pyro
import torch
import torch.nn.functional as F

from ppl_ood.inference.optim import FusedAdam
from ppl_ood.models.families import FAMILIES, get_family
from ppl_ood.models.predictor import CollisionPredictor

NUM_DATA = 30_000


def _plain_step_fn(fam, images, actions, collided, lr):
    """A closure doing one plain-PyTorch training step equivalent to the family's SVI step."""
    name = fam.family_name
    n, b = NUM_DATA, images.shape[0]
    std = fam.prior_std.clone()
    if name in ("deterministic", "bootstrap"):
        loc = (fam.loc if name == "deterministic" else fam.locs[0]).detach().clone()
        w = loc.requires_grad_(True)
        opt = torch.optim.Adam([w], lr=lr)
        log_norm = (-torch.log(std) - 0.5 * torch.log(torch.tensor(2 * torch.pi))).sum()

        def step():
            logits = fam.logits(w, images, actions)
            nll = F.binary_cross_entropy_with_logits(logits, collided, reduction="sum") * (n / b)
            loss = nll + 0.5 * ((w / std) ** 2).sum() - log_norm
            opt.zero_grad(set_to_none=False)
            loss.backward()
            opt.step()
            return loss.item()

        return step
    if name == "concrete_dropout":
        w = fam.loc.detach().clone().requires_grad_(True)
        logit = fam.rate_logit.detach().clone().requires_grad_(True)
        opt = torch.optim.Adam([w, logit], lr=lr)
        decay, owner = fam.decay, fam.owner
        widths = torch.tensor(fam.widths, dtype=torch.float32)

        def step():
            p = torch.sigmoid(logit)
            keep = 1.0 - p
            masks = {}
            for i, (layer, width) in enumerate(zip(fam.layers, fam.widths)):
                relaxed = torch.distributions.RelaxedBernoulli(
                    torch.tensor(fam.temperature), logits=-logit[i].expand(b, width)
                )
                masks[layer] = relaxed.rsample() / keep[i]
            keep_per_w = torch.cat([keep.new_ones(1), keep])[owner]
            entropy = -(p * p.log() + keep * keep.log())
            reg = (decay * w.pow(2) / keep_per_w).sum() - 2.0 * (widths * entropy).sum()
            logits = CollisionPredictor.functional(fam.layout.unflatten(w), images, actions, masks)
            nll = F.binary_cross_entropy_with_logits(logits, collided, reduction="sum") * (n / b)
            loss = nll + reg
            opt.zero_grad(set_to_none=False)
            loss.backward()
            opt.step()
            return loss.item()

        return step
    if name == "bbb":
        loc = fam.loc.detach().clone().requires_grad_(True)
        rho = fam.rho.detach().clone().requires_grad_(True)
        opt = torch.optim.Adam([loc, rho], lr=lr)

        def step():
            scale = F.softplus(rho)
            w = loc + scale * torch.randn_like(loc)
            logits = fam.logits(w, images, actions)
            nll = F.binary_cross_entropy_with_logits(logits, collided, reduction="sum") * (n / b)
            # KL(N(loc, scale) || N(0, std)), analytic
            kl = (torch.log(std / scale) + (scale**2 + loc**2) / (2 * std**2) - 0.5).sum()
            loss = nll + kl
            opt.zero_grad(set_to_none=False)
            loss.backward()
            opt.step()
            return loss.item()

        return step
    raise KeyError(name)


def _pyro_step_fn(fam, images, actions, collided, lr):
    target = fam.member(0) if fam.family_name == "bootstrap" else fam
    svi = pyro.infer.SVI(target.model, target.guide, FusedAdam({"lr": lr}), target.elbo())

    def step():
        with pyro.validation_enabled(False):
            return svi.step(images, actions, collided, num_data=NUM_DATA)

    return step


def _vae_step_fns(images, lr):
    """The VAE's SVI step (``MeanField_ELBO``) and the same step by hand (analytic KL)."""
    from ppl_ood.models.elbo import MeanField_ELBO
    from ppl_ood.models.vae import VAE

    torch.manual_seed(0)
    vae = VAE()
    svi = pyro.infer.SVI(vae.model, vae.guide, FusedAdam({"lr": lr}), MeanField_ELBO())
    torch.manual_seed(0)
    plain = VAE(pyro_name="vae_plain")
    opt = torch.optim.Adam(plain.parameters(), lr=lr)
    n, b = NUM_DATA, images.shape[0]

    def pyro_step():
        with pyro.validation_enabled(False):
            return svi.step(images, num_data=n)

    def torch_step():
        loc, scale = plain.encode(images)
        z = loc + scale * torch.randn_like(loc)
        ll = plain.likelihood(z).log_prob(images).sum()
        kl = (0.5 * (scale**2 + loc**2 - 1) - torch.log(scale)).sum()
        loss = (kl - ll) * (n / b)
        opt.zero_grad(set_to_none=False)
        loss.backward()
        opt.step()
        return loss.item()

    return {"pyro": pyro_step, "torch": torch_step}


def _median_times(fns: dict, warmup: int, repeats: int) -> dict[str, float]:
    for _ in range(warmup):
        for f in fns.values():
            f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():  # interleaved, so background load hits both alike
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def _bf16_part(images, actions, collided, warmup: int, repeats: int) -> dict:
    """fp32 vs bf16-autocast SVI steps (VAE and every family): speed-up and loss change."""
    from ppl_ood.inference.precision import autocast
    from ppl_ood.models.elbo import MeanField_ELBO
    from ppl_ood.models.vae import VAE

    def timed(model, guide, elbo, args, kwargs):
        svi = pyro.infer.SVI(model, guide, FusedAdam({"lr": 1e-3}), elbo)

        def step(bf16):
            with pyro.validation_enabled(False), autocast("bf16" if bf16 else "fp32"):
                return svi.step(*args, **kwargs)

        def loss(bf16):
            torch.manual_seed(7)
            with torch.no_grad(), pyro.validation_enabled(False), autocast(
                "bf16" if bf16 else "fp32"
            ):
                return float(elbo.loss(model, guide, *args, **kwargs))

        l32, l16 = loss(False), loss(True)
        fns = {"fp32": lambda: step(False), "bf16": lambda: step(True)}
        t = _median_times(fns, warmup, repeats)
        return {
            "fp32_s": t["fp32"],
            "bf16_s": t["bf16"],
            "speedup": t["fp32"] / t["bf16"],
            "loss_rel_diff": abs(l16 - l32) / max(abs(l32), 1e-12),
        }

    out = {}
    pyro.clear_param_store()
    torch.manual_seed(0)
    vae = VAE()
    x = torch.round(images * 255) / 255
    out["vae"] = timed(vae.model, vae.guide, MeanField_ELBO(), (x,), {"num_data": NUM_DATA})
    for name in FAMILIES:
        pyro.clear_param_store()
        fam = get_family(name, **({"num_members": 2} if name == "bootstrap" else {}))
        target = fam.member(0) if name == "bootstrap" else fam
        args = (images, actions, collided)
        out[name] = timed(target.model, target.guide, target.elbo(), args, {"num_data": NUM_DATA})
    return out


def run(tiny: bool = False) -> dict:
    """Time one SVI step per family against plain PyTorch; return seconds and ratios."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        pyro.set_rng_seed(0)
        batch = 16 if tiny else 64
        warmup, repeats = (2, 5) if tiny else (10, 40)
        images = torch.rand(batch, 3, 36, 64)
        actions = torch.rand(batch, 16) * 2 - 1
        collided = (torch.rand(batch, 16) < 0.3).float().cummax(dim=1).values
        out: dict = {
            "batch_size": batch,
            "num_data": NUM_DATA,
            "threads": 1,
            "repeats": repeats,
            "families": {},
        }
        for name in FAMILIES:
            pyro.clear_param_store()
            opts = {"num_members": 2} if name == "bootstrap" else {}
            fam = get_family(name, **opts)
            fns = {
                "pyro": _pyro_step_fn(fam, images, actions, collided, 1e-3),
                "torch": _plain_step_fn(fam, images, actions, collided, 1e-3),
            }
            t = _median_times(fns, warmup, repeats)
            out["families"][name] = {
                "pyro_s": t["pyro"],
                "torch_s": t["torch"],
                "ratio": t["pyro"] / t["torch"],
            }
        out["max_ratio"] = max(v["ratio"] for v in out["families"].values())
        pyro.clear_param_store()
        x = torch.round(images * 255) / 255
        t = _median_times(_vae_step_fns(x, 1e-3), warmup, max(3, repeats // 4))
        out["vae"] = {"pyro_s": t["pyro"], "torch_s": t["torch"], "ratio": t["pyro"] / t["torch"]}
        out["target_ratio"] = 1.2
        out["bf16"] = _bf16_part(images, actions, collided, warmup, max(3, repeats // 4))
        return out
    finally:
        torch.set_num_threads(threads)
        pyro.clear_param_store()


if __name__ == "__main__":  # pragma: no cover
    import json
    import sys

    print(json.dumps(run(tiny="--tiny" in sys.argv), indent=2))
