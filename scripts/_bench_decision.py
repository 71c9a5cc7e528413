"""Benchmark: one risk-aware decision as the paper makes it, against the machine's matmul rate.

The paper's method (McAllister et al., ICRA 2019, section III, eq. our_integral) decides whether
to ask a human for help from ONE camera image x* and an action sequence A: encode x* with the
VAE, draw 100 latents z ~ q(z|x*), decode each into an in-distribution image x ~ p(x|z), run the
Bayesian collision predictor on each (x, w) pair with its own weight sample w, turn the 16
per-step probabilities of each sample into a time to collision, and intervene when
mean - beta * std < 2 s. On a robot this happens every control step, on one CPU core, so its
cost matters.

This script measures, on one thread and in one run:

* the floating-point operations of one decision (``torch.utils.flop_counter.FlopCounterMode``:
  matmuls and convolutions, the operations that dominate);
* the machine's fp32 matmul rate (a 1024^3 matmul loop) and the achieved fraction of it
  (target >= 50 %);
* the same decision under bf16 autocast (``precision="bf16"``, the ``--precision`` option):
  its speed-up, and how often the intervention decision
  changes over a set of images and betas, next to how often it changes between two fp32 runs with
  different seeds (the Monte Carlo noise floor of a 100-sample decision);
* a plain-PyTorch version of the same computation, to show the Pyro query's overhead;
* ``floors``: each family + VAE decision at S = 32 (one motion, and per motion in a batch of
  32) against its floor, its FLOPs at the measured matmul rate (target: within 2x in fp32, 3x
  in bf16 where the CPU has native bf16), the CPU's name, and the shared-analogue prediction of
  every family against one family per call.

Models: with ``PPL_OOD_BENCH_VAE`` and ``PPL_OOD_BENCH_PREDICTOR`` (checkpoint folders) set,
the trained models are used; otherwise random-initialised ones of the paper's sizes (FLOPs and
time are the same; decision changes are then less meaningful, and the result says so).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np
import torch
from _bench_common import on_one_thread  # sibling module: scripts/ is on sys.path

from ppl_ood.evaluation.rules import get_rule
from ppl_ood.evaluation.ttc import time_to_collision
from ppl_ood.inference.precision import cpu_name
from ppl_ood.inference.predictive import posterior_predictive

BETAS = (0.0, 0.5, 1.0, 2.0, 3.0, 5.0)


def matmul_rate(n: int, dtype: torch.dtype = torch.float32, seconds: float = 1.0) -> float:
    """FLOP/s of an ``n x n @ n x n`` matmul loop on the current thread count."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    a @ b  # warm-up
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ b
        reps += 1
    return 2.0 * n**3 * reps / (time.perf_counter() - t0)


def count_flops(fn: Callable[[], object]) -> int:
    """Matmul/conv FLOPs of one call of ``fn``."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def best_time(fn: Callable[[], object], repeats: int) -> float:
    """Fastest of ``repeats`` calls (seconds), after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _models(tiny: bool) -> tuple[object, dict[str, object], str]:
    """The VAE and the families to time: ``{"bbb": ..., "bootstrap": ...}``."""
    from ppl_ood.models.families import get_family
    from ppl_ood.models.vae import VAE

    vae_dir = os.environ.get("PPL_OOD_BENCH_VAE")
    fam_dirs = os.environ.get("PPL_OOD_BENCH_PREDICTOR", "")
    if vae_dir and fam_dirs and not tiny:
        from ppl_ood.models.io import load_family, load_vae

        fams = [load_family(d) for d in fam_dirs.split(os.pathsep)]
        return load_vae(vae_dir), {f.family_name: f for f in fams}, "trained checkpoints"
    torch.manual_seed(0)
    if tiny:
        net = {"channels": (8, 8, 8, 8), "feature_dim": 32, "hidden_dim": 16}
        fams = {
            "bbb": get_family("bbb", net_config=net),
            "bootstrap": get_family("bootstrap", num_members=5, net_config=net),
        }
        return VAE(latent_dim=8, channels=(8, 16, 16)), fams, "tiny random init"
    fams = {"bbb": get_family("bbb"), "bootstrap": get_family("bootstrap", num_members=5)}
    return VAE(), fams, "random init (paper sizes)"


def _plain_decision(vae, fam, x, a, num_samples: int, gen: torch.Generator):
    """The same computation without Pyro: encode, sample, decode, predict, TTC (no_grad)."""
    from ppl_ood.models.joint import paired_logits

    with torch.no_grad():
        loc, scale = vae.encode(x)  # (1, D)
        z = loc + scale * torch.randn((num_samples, *loc.shape), generator=gen)  # (S, 1, D)
        xs = vae.likelihood(z).sample().clamp(0, 1)  # (S, 1, 3, 36, 64)
        w = fam.sample_weight_draws(num_samples)  # (S, P)
        probs = torch.sigmoid(paired_logits(fam, w, xs, a))  # (S, 1, 16)
        ttc = time_to_collision(probs)
        return ttc.mean(0), ttc.std(0)


def run(tiny: bool) -> dict:
    """Measure one decision; ``tiny`` uses small models and short timings (< 20 s)."""
    return on_one_thread(_run, tiny)


def _images(n: int):
    path = os.environ.get("PPL_OOD_BENCH_DATA")
    if path:
        from ppl_ood.data.loader import load_motions

        m = load_motions(path)
        return m.images[:n], m.actions[:n], "data file"
    g = torch.Generator().manual_seed(0)
    return torch.rand(n, 3, 36, 64, generator=g), torch.rand(n, 16, generator=g) * 2 - 1, "noise"


def _time_variant(vae, fam, x, a, num_samples, repeats, cached: bool, peak: float) -> dict:
    """FLOPs and best time of one decision, fp32 and bf16 autocast."""
    draws = fam.sample_weight_draws(num_samples) if cached else None

    def decide(precision="fp32"):
        res = posterior_predictive(
            vae, fam, x, a, num_samples=num_samples, seed=0, weight_draws=draws,
            precision=precision,
        )  # fmt: skip
        return res.ttc_mean, res.ttc_std

    flops = count_flops(decide)
    t32 = best_time(decide, repeats)
    t16 = best_time(lambda: decide("bf16"), repeats)  # the --precision bf16 option
    return {
        "gflop": flops / 1e9,
        "seconds_fp32": t32,
        "achieved_gflops_fp32": flops / t32 / 1e9,
        "achieved_fraction_of_matmul_rate": flops / t32 / peak,
        "seconds_bf16": t16,
        "bf16_speedup": t32 / t16,
    }


def _decision_changes(vae, fam, images, actions, num_samples) -> dict:
    """How often intervene(mean, std, beta) flips: bf16 vs fp32, and fp32 seed 0 vs seed 1."""
    draws = fam.sample_weight_draws(num_samples)

    def masks(seed: int, bf16: bool) -> np.ndarray:
        res = posterior_predictive(
            vae, fam, images, actions, num_samples=num_samples, seed=seed, weight_draws=draws,
            precision="bf16" if bf16 else "fp32",
        )  # fmt: skip
        mean, std = res.ttc_mean.float().numpy(), res.ttc_std.float().numpy()
        return get_rule("uncertainty").intervene(np.asarray(BETAS), ttc_mean=mean, ttc_std=std)

    m32, m32b, m16 = masks(0, False), masks(1, False), masks(0, True)  # each (K, N)
    return {
        "decisions_compared": int(m32.size),
        "change_rate_bf16_vs_fp32_same_seed": float((m32 != m16).mean()),
        "change_rate_fp32_seed0_vs_seed1": float((m32 != m32b).mean()),
        "intervention_rate_fp32": float(m32.mean()),
    }


def _floors(vae, fams, images, actions, peak: float, peak_bf16: float, repeats: int) -> dict:
    """Each family + VAE decision at S = 32 against its floor: FLOPs / the matmul rate.

    ``B = 1``: one motion, as a robot decides; ``B = 32``: a batch of the experiments'
    size, per motion. ``shared``: every family on one draw of analogues per batch
    (``predict_families``, what the experiments run) against one family per call. bf16 rows
    only where the CPU has native bf16 (else emulated: not a mode anyone should run).
    """
    from ppl_ood.inference.batched import predict_families, predict_motions
    from ppl_ood.inference.precision import native_bf16

    s = 32
    native = native_bf16()
    out: dict = {"num_samples": s, "native_bf16": native, "target_ratio_fp32": 2.0,
                 "target_ratio_bf16": 3.0}  # fmt: skip
    for b in sorted({1, images.shape[0]}):
        x, a = images[:b], actions[:b]
        for name, fam in fams.items():
            draws = fam.sample_weight_draws(s)

            def decide(precision="fp32", fam=fam, draws=draws, x=x, a=a):
                return posterior_predictive(vae, fam, x, a, num_samples=s, seed=0,
                                            weight_draws=draws, precision=precision)  # fmt: skip

            flops = count_flops(decide)
            t32 = best_time(decide, repeats)
            row = {
                "motions": b,
                "gflop_per_motion": flops / b / 1e9,
                "ms_per_motion_fp32": 1e3 * t32 / b,
                "floor_ms_per_motion_fp32": 1e3 * flops / peak / b,
                "ratio_to_floor_fp32": t32 / (flops / peak),
            }
            if native:
                t16 = best_time(lambda d=decide: d("bf16"), repeats)
                row |= {
                    "ms_per_motion_bf16": 1e3 * t16 / b,
                    "floor_ms_per_motion_bf16": 1e3 * flops / peak_bf16 / b,
                    "ratio_to_floor_bf16": t16 / (flops / peak_bf16),
                }
            out[f"{name}/B={b}"] = row
    x, a = images, actions

    def sep():
        return [predict_motions(vae, f, x, a, num_samples=s, batch=len(x)) for f in fams.values()]

    def shared():
        return predict_families(vae, fams, x, a, num_samples=s, batch=len(x))

    flops_sep, flops_shared = count_flops(sep), count_flops(shared)
    t_sep, t_shared = best_time(sep, repeats), best_time(shared, repeats)
    out["shared"] = {
        "families": list(fams),
        "motions": len(x),
        "gflop_one_family_per_call": flops_sep / 1e9,
        "gflop_shared": flops_shared / 1e9,
        "seconds_one_family_per_call": t_sep,
        "seconds_shared": t_shared,
        "speedup": t_sep / t_shared,
        "ms_per_family_decision_shared": 1e3 * t_shared / len(x) / len(fams),
        "ratio_to_floor_shared_fp32": t_shared / (flops_shared / peak),
    }
    return out


def _run(tiny: bool) -> dict:
    num_samples = 20 if tiny else 100
    repeats = 3 if tiny else 7
    vae, fams, source = _models(tiny)
    images, actions, image_source = _images(4 if tiny else 16)
    x, a = images[:1], actions[:1]
    size = 256 if tiny else 1024
    peak = matmul_rate(size, seconds=0.3 if tiny else 2.0)
    peak_bf16 = matmul_rate(size, torch.bfloat16, seconds=0.3 if tiny else 2.0)
    out: dict = {
        "cpu": cpu_name(),
        "models": source,
        "images": image_source,
        "threads": 1,
        "num_samples": num_samples,
        "matmul_gflops_fp32": peak / 1e9,
        "matmul_gflops_bf16": peak_bf16 / 1e9,
        "target_fraction": 0.5,
        "betas": list(BETAS),
    }
    gen = torch.Generator().manual_seed(0)
    for name, fam in fams.items():
        variants = {"fresh_weight_draws": False, "cached_weight_draws": True}
        for label, cached in variants.items():
            out[f"{name}/{label}"] = _time_variant(
                vae, fam, x, a, num_samples, repeats, cached, peak
            )
        t_plain = best_time(lambda f=fam: _plain_decision(vae, f, x, a, num_samples, gen), repeats)
        t_pyro = out[f"{name}/fresh_weight_draws"]["seconds_fp32"]
        out[f"{name}/plain_torch_seconds"] = t_plain
        out[f"{name}/pyro_overhead_ratio"] = t_pyro / t_plain
        out[f"{name}/decisions"] = _decision_changes(vae, fam, images, actions, num_samples)
    bx, ba, _ = _images(1 if tiny else 32)  # tiny: one motion, the smoke test's seconds
    out["floors"] = _floors(vae, fams, bx, ba, peak, peak_bf16, 1 if tiny else repeats)
    return out


if __name__ == "__main__":  # pragma: no cover
    import json
    import sys

    print(json.dumps(run(tiny="--tiny" in sys.argv), indent=2))
