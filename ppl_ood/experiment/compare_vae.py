r"""Which VAE keeps the scene? Pixel likelihoods, decode modes and KL weights compared.

The method feeds the predictor decoded images x ~ p(x | z), z ~ q(z | x*) [III-C]; a VAE whose
reconstructions lose the obstacle in front of the car cannot warn about it. :func:`compare_vaes`
trains one VAE per setting (:data:`SETTINGS`) on the training environments' motions, with the
experiments' seeded split and early stopping, and measures on the *validation* images only:

* **NLL** in bits per dimension of the 8-bit image: the importance-sampled bound (``K`` samples)
  of :meth:`~ppl_ood.models.vae.VAE.nll`. The discretized logistic is a probability of the
  stored levels; a density (Gaussian, continuous Bernoulli) is evaluated on uniformly
  dequantized images and shifted by :math:`D \log 255`, which bounds the NLL of the 8-bit image
  from above (Theis et al. 2016), so the two kinds compare on one scale.
* **Task fidelity**: the AUROC of "crash within 2 s" of a predictor trained on the raw images
  (the judge), scored by its posterior-predictive P(collided by 2 s), on the raw images and on
  the pipeline's inputs, decoded from q(z | x*) by sampling (the paper) or by the mean, with
  ``S`` samples (:func:`~ppl_ood.inference.batched.predict_motions`, as the experiments).

The same AUROCs on a test set (and on its motions that hit ``focus_kind`` first) are reported
beside them for information; the choice reads the validation columns only. The run folder
keeps one checkpoint and one metrics file per setting, so an interrupted comparison resumes
with the finished settings kept; the report is ``comparison.json``, ``comparison.md``,
``reconstructions.png`` and ``convergence.png``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

#: The compared settings: name -> VAE constructor options (beside ``latent_dim`` 32).
SETTINGS: dict[str, dict[str, Any]] = {
    "logistic/channel": {"likelihood": "discretized_logistic", "pixel_scale": "channel"},
    "logistic/pixel": {"likelihood": "discretized_logistic", "pixel_scale": "pixel"},
    "gaussian/channel": {"likelihood": "gaussian", "pixel_scale": "channel"},
    "cont. Bernoulli": {"likelihood": "continuous_bernoulli"},
}
DISCRETE = ("discretized_logistic",)
"""Likelihoods that are probabilities of the 8-bit levels (no dequantization needed)."""


def folder_name(setting: str) -> str:
    """A file-system name of a setting (``logistic/channel`` -> ``logistic-channel``)."""
    return "".join(c if c.isalnum() or c in "-." else "-" for c in setting).strip("-")


def _nan_for_null(result: dict) -> dict:
    """A stored result with its missing scores (``null``: strict JSON's NaN) as NaN again."""
    def scores(d: dict) -> dict:
        return {k: float("nan") if v is None and k.startswith("auroc") else v for k, v in d.items()}

    out = {k: scores(v) if isinstance(v, dict) and k not in ("request", "config") else v
           for k, v in result.items()}  # fmt: skip
    if "val_bits_per_dim" in out and out["val_bits_per_dim"] is None:
        out["val_bits_per_dim"] = float("nan")
    return out


def _auroc_of(vae, judge, images, actions, crashed, encoder, decode, samples, seed) -> float:
    from ppl_ood.evaluation.metrics import auroc
    from ppl_ood.inference.batched import predict_motions
    from ppl_ood.task import CRASH_STEP_2S

    pred = predict_motions(
        vae, judge, images, actions, encoder=encoder, num_samples=samples, seed=seed,
        batch=64, decode=decode,
    )  # fmt: skip
    return auroc(pred.mean_probs[:, CRASH_STEP_2S], crashed)


def fidelity(vae, judge, images, actions, collided, samples: int, seed: int) -> dict[str, float]:
    """AUROC of "crash within 2 s" on raw images and on sampled / mean reconstructions."""
    from ppl_ood.evaluation.metrics import crashed_within_2s

    crashed = crashed_within_2s(np.asarray(collided))
    args = (images, actions, crashed)
    return {
        "auroc_raw": _auroc_of(None, judge, *args, "none", "sample", 2, seed),
        "auroc_sample": _auroc_of(vae, judge, *args, "amortized", "sample", samples, seed),
        "auroc_mean": _auroc_of(vae, judge, *args, "amortized", "mean", samples, seed),
    }


def nll_bits_per_dim(vae, images, num_samples: int, seed: int) -> float:
    """Mean NLL of the 8-bit images in bits per dimension (dequantized for a density)."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    dims = images[0].numel()
    x = images
    shift = 0.0
    if vae.likelihood_name not in DISCRETE:  # a density: uniform dequantization, D log 255
        x = (images + (torch.rand(images.shape, generator=gen) - 0.5) / 255.0).clamp(0.0, 1.0)
        shift = dims * math.log(255.0)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        nll = vae.nll(x, num_samples=num_samples)  # (N,) nats
    return float((nll.mean() + shift) / (dims * math.log(2.0)))


def validation_scores(vae, judge, val, nll_samples: int, samples: int, seed: int) -> dict:
    """The selection columns of a VAE on validation motions ``val`` (a ``Motions``).

    ``val_bits_per_dim`` (:func:`nll_bits_per_dim`, ``nll_samples`` importance samples),
    ``val`` (:func:`fidelity` of ``judge``, ``samples`` Monte Carlo samples) and ``num_val``.
    """
    return {
        "num_val": len(val),
        "val_bits_per_dim": nll_bits_per_dim(vae, val.images, nll_samples, seed),
        "val": fidelity(vae, judge, val.images, val.actions, val.collided, samples, seed),
    }


def setting_task(spec: dict) -> dict:
    """Train (or resume, or reuse) one setting's VAE and measure it; write its metrics file."""
    import torch

    from ppl_ood.atomic import write_json_atomic
    from ppl_ood.checkpoint import read_metadata
    from ppl_ood.experiment.tasks import checkpoint_matches
    from ppl_ood.inference.svi import TrainConfig
    from ppl_ood.models.io import load_family, load_vae
    from ppl_ood.workflow import build_model, load_rows, train_from_files

    out = Path(spec["metrics"])
    if out.is_file():
        done = json.loads(out.read_text())
        if done.get("request") == spec:  # a missing score (NaN) is null in strict JSON
            return _nan_for_null(done)
    torch.set_num_threads(1)
    cfg = TrainConfig(**spec["train"])
    ck = {"out": spec["checkpoint"], "train_files": spec["train_files"], "vae": None}
    model = build_model("vae", cfg.seed, spec["options"])
    if not checkpoint_matches(ck, model.config(), cfg.to_dict()):
        try:
            train_from_files(model, spec["train_files"], spec["checkpoint"], cfg, resume=True,
                             restart_on_mismatch=True)  # fmt: skip
        except FloatingPointError as e:  # a diverged setting is a result, not a crash
            res = {"request": spec, "failed": str(e)}
            write_json_atomic(out, res)
            return res
    vae = load_vae(spec["checkpoint"])
    rec = read_metadata(spec["checkpoint"])["record"]
    _, val = load_rows(spec["train_files"]).split(spec["val_fraction"], seed=cfg.seed)
    judge = load_family(spec["judge"])
    seed = spec["seed"]
    res = {
        "request": spec,
        "config": vae.config(),
        "epochs_run": rec["epochs_run"],
        "best_epoch": rec["best_epoch"],
        "stopped_early": rec["stopped_early"],
        "train_seconds": rec["seconds"],
        "val_losses": rec["val_losses"],
        **validation_scores(vae, judge, val, spec["nll_samples"], spec["samples"], seed),
    }
    for name, files in spec["tests"].items():
        m = load_rows(files["files"], files["indices"])
        res[name] = fidelity(vae, judge, m.images, m.actions, m.collided, spec["samples"], seed)
    write_json_atomic(out, res)
    return res


def _crash_causes(files: list[str], kind: str | None) -> tuple[np.ndarray, np.ndarray]:
    """Per motion of ``files``: crashed within 2 s, and (with ``kind``) hit ``kind`` first.

    Reads only the ``collided`` and ``hit_kind`` datasets, not the images.
    """
    from ppl_ood.data.storage import HIT_KINDS, open_motions
    from ppl_ood.task import CRASH_STEP_2S

    crashed, hit = [], []
    for f in files:
        with open_motions(f) as h:
            crashed.append(np.asarray(h["collided"][:, CRASH_STEP_2S]).astype(bool))
            if kind is None:
                continue
            if "hit_kind" not in h:
                raise ValueError(f"focus_kind: {f} has no crash attribution (schema version 1)")
            if kind not in HIT_KINDS:
                raise ValueError(
                    f"focus_kind: unknown kind {kind!r}; valid: {', '.join(HIT_KINDS)}"
                )
            hit.append(np.asarray(h["hit_kind"]) == HIT_KINDS.index(kind))
    c = np.concatenate(crashed)
    return c, (np.concatenate(hit) & c) if kind is not None else np.zeros_like(c)


def _focus_indices(files: list[str], kind: str | None, limit: int, seed: int) -> list[int]:
    """A seeded subset of ``limit`` motions of ``files``, in increasing order.

    With ``kind``, only the motions that hit ``kind`` first within 2 s and those that do not
    crash within 2 s are drawn from (an AUROC of the crashes that ``kind`` causes).
    """
    crashed, hit = _crash_causes(files, kind)
    keep = np.arange(len(crashed))
    if kind is not None:
        keep = keep[hit | ~crashed]
    rng = np.random.default_rng(seed)
    take = rng.choice(len(keep), size=min(limit, len(keep)), replace=False)
    return sorted(int(i) for i in keep[take])


def compare_vaes(
    train_files: list[str],
    judge: str | Path,
    out: str | Path,
    test_files: list[str] | None = None,
    focus_kind: str | None = None,
    settings: dict[str, dict] | None = None,
    epochs: int = 30,
    patience: int = 3,
    precision: str = "fp32",
    seed: int = 0,
    val_fraction: float = 0.1,
    nll_samples: int = 64,
    samples: int = 16,
    test_motions: int = 1000,
    workers: int = 2,
    progress: bool = True,
    extra_options: dict | None = None,
) -> dict:
    """Train and measure every setting, then write the report into ``out``.

    Args:
        train_files: The training environments' motions files (the experiment's).
        judge: A predictor checkpoint trained on the raw images of ``train_files`` (the
            experiment's ``seed_0/checkpoints/deterministic``, or ``ppl-ood train predictor``).
        out: Run folder (checkpoints, per-setting metrics, the report).
        test_files: A test environment's motions (information only, and the figure).
        focus_kind: Also measure the crashes into this kind (``cone``) against the test
            motions that do not crash within 2 s.
        settings: Name -> VAE options (default :data:`SETTINGS`).
        epochs: Most epochs (as :class:`~ppl_ood.inference.records.TrainConfig`).
        patience: Early-stopping patience in epochs.
        precision: Arithmetic of training (fp32; bf16 autocast diverged for the VAE, see
            docs/models.md).
        seed: Seed of the weights, the split and every draw.
        val_fraction: The experiments' validation share.
        nll_samples: Importance samples K of the NLL.
        samples: Monte Carlo samples S of each AUROC's posterior predictive.
        test_motions: Test motions measured (a seeded subset).
        workers: Settings trained at once (one thread each).
        progress: A bar over the settings.
        extra_options: More VAE options for every setting (e.g. ``{"channels": [4, 4, 4]}``).

    Returns:
        ``{"settings": {name: metrics}, "choice": {...}}`` (also ``out/comparison.json``).
    """
    from ppl_ood.atomic import write_json_atomic, write_text_atomic
    from ppl_ood.parallel import run_tasks

    out = Path(out)
    settings = dict(settings or SETTINGS)
    train_files = [str(Path(f).resolve()) for f in train_files]
    tests: dict[str, dict] = {}
    if test_files:
        files = [str(Path(f).resolve()) for f in test_files]
        tests["test"] = {"files": files, "indices": _focus_indices(files, None, test_motions, seed)}
        if focus_kind:
            idx = _focus_indices(files, focus_kind, test_motions, seed)
            tests[f"test ({focus_kind} crashes)"] = {"files": files, "indices": idx}
    train = {"epochs": epochs, "patience": patience, "seed": seed, "precision": precision,
             "progress": False}  # fmt: skip
    specs = []
    for name, options in settings.items():
        d = out / folder_name(name)
        specs.append({
            "setting": name,
            "options": {"latent_dim": 32, **options, **(extra_options or {})},
            "train": train,
            "train_files": train_files,
            "val_fraction": val_fraction,
            "judge": str(Path(judge).resolve()),
            "checkpoint": str(d / "vae"),
            "metrics": str(d / "metrics.json"),
            "tests": tests,
            "seed": seed,
            "nll_samples": nll_samples,
            "samples": samples,
        })  # fmt: skip
    results = run_tasks(setting_task, [(s,) for s in specs], workers=workers,
                        desc="VAE settings", progress=progress)  # fmt: skip
    by_name = {s["setting"]: r for s, r in zip(specs, results, strict=True)}
    report = {"settings": by_name, "choice": choose_setting(by_name)}
    write_json_atomic(out / "comparison.json", report)
    write_text_atomic(out / "comparison.md", comparison_table(report))
    shown = [("test", t["files"], t["indices"][:3]) for k, t in tests.items() if k == "test"]
    if test_files and focus_kind:
        t = tests[f"test ({focus_kind} crashes)"]
        hit = _crash_causes(t["files"], focus_kind)[1]
        shown.append((f"{focus_kind} crash", t["files"], [i for i in t["indices"] if hit[i]][:3]))
    figures(specs, by_name, shown, out)
    return report


#: Validation AUROCs within this of the best count as tied (the lower validation NLL wins).
FIDELITY_TIE = 0.01


def best_by_fidelity(scores: dict[str, tuple[float, float]], tie: float = FIDELITY_TIE) -> str:
    """The name of the highest validation AUROC; within ``tie`` of it, the lowest NLL.

    Args:
        scores: name -> ``(validation AUROC, validation NLL in bits/dim)``. A name whose AUROC
            or NLL is not a number (NaN: no crash among the validation motions, a diverged
            model) is never chosen; among equal NLLs the first name wins.
        tie: AUROCs within this of the best count as tied.

    Raises:
        ValueError: If no name has both numbers.
    """
    ok = {n: (a, b) for n, (a, b) in scores.items() if not (math.isnan(a) or math.isnan(b))}
    if not ok:
        raise ValueError(f"scores: no candidate has a validation AUROC and NLL ({list(scores)})")
    best = max(a for a, _ in ok.values())
    near = [n for n, (a, _) in ok.items() if a >= best - tie]
    return min(near, key=lambda n: ok[n][1])


def choose_setting(results: dict[str, dict]) -> dict:
    """The default by the validation criteria.

    The best task fidelity of the pipeline's input (the larger of the sampled and mean AUROC on
    validation images, its decode mode with it), ties within 0.01 broken by the lower
    validation NLL.
    """
    results = {n: r for n, r in results.items() if "failed" not in r}
    name = best_by_fidelity({
        n: (max(r["val"]["auroc_sample"], r["val"]["auroc_mean"]), r["val_bits_per_dim"])
        for n, r in results.items()
    })  # fmt: skip
    v = results[name]["val"]
    decode = "sample" if v["auroc_sample"] >= v["auroc_mean"] - 0.005 else "mean"
    return {
        "setting": name,
        "decode": decode,
        "rule": "highest validation AUROC of the reconstructions (sample or mean decoding; "
        "sample unless mean is better by > 0.005), ties within 0.01 broken by the lower "
        "validation NLL",
    }


def comparison_table(report: dict) -> str:
    """The markdown table of :func:`compare_vaes` (validation columns first)."""
    res = report["settings"]
    ok = [r for r in res.values() if "failed" not in r]
    tests = [k for k in ok[0] if k.startswith("test")]
    head = ["setting", "epochs (best)", "stopped early", "val NLL bits/dim", "val AUROC raw",
            "val AUROC sample", "val AUROC mean"]  # fmt: skip
    for t in tests:
        head += [f"{t} AUROC raw", f"{t} sample", f"{t} mean"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in res.items():
        if "failed" in r:
            lines.append(f"| {name} | diverged: {r['failed']} |" + " |" * (len(head) - 2))
            continue
        v = r["val"]
        row = [name, f"{r['epochs_run']} ({r['best_epoch'] + 1})", "yes" if r["stopped_early"]
               else "no", f"{r['val_bits_per_dim']:.3f}", f"{v['auroc_raw']:.3f}",
               f"{v['auroc_sample']:.3f}", f"{v['auroc_mean']:.3f}"]  # fmt: skip
        for t in tests:
            row += [f"{r[t]['auroc_raw']:.3f}", f"{r[t]['auroc_sample']:.3f}",
                    f"{r[t]['auroc_mean']:.3f}"]  # fmt: skip
        lines.append("| " + " | ".join(row) + " |")
    c = report["choice"]
    n = ok[0]["num_val"]
    lines += [
        "",
        f"Validation: {n} held-out motions of the training environments. Chosen: "
        f"**{c['setting']}**, decode **{c['decode']}** ({c['rule']}). Test columns are for "
        "information and played no part in the choice.",
    ]
    return "\n".join(lines) + "\n"


def figures(specs: list[dict], results: dict[str, dict], shown: list[tuple], out: Path) -> None:
    """Write ``reconstructions.png`` and ``convergence.png``.

    The first shows validation and test images with each setting's mean and one sampled
    reconstruction; the second the validation loss per epoch.
    """
    import torch

    from ppl_ood.figures.common import save_figure
    from ppl_ood.figures.vae_settings import loss_curves_figure, settings_reconstructions_figure
    from ppl_ood.models.io import load_vae
    from ppl_ood.workflow import load_rows

    s0 = specs[0]
    _, val = load_rows(s0["train_files"]).split(s0["val_fraction"], seed=s0["seed"])
    groups = [("validation", val.images[:3])]
    for name, files, idx in shown:
        if idx:
            groups.append((name, load_rows(files, idx).images))
    images = torch.cat([g[1] for g in groups])  # (N, 3, 36, 64)
    labels = [f"{name} {i + 1}" for name, g in groups for i in range(len(g))]
    rows = {}
    gen = torch.Generator().manual_seed(s0["seed"])
    specs = [s for s in specs if "failed" not in results[s["setting"]]]
    for s in specs:
        vae = load_vae(s["checkpoint"])
        with torch.no_grad():
            mu, sd = vae.encode(images)
            z = mu + sd * torch.randn(mu.shape, generator=gen)
            rows[f"{s['setting']}: mean"] = vae.decode_mean(mu)
            torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=gen)))
            rows[f"{s['setting']}: sample"] = vae.sample_x(z)
    hwc = lambda t: t.permute(0, 2, 3, 1).numpy()  # noqa: E731
    fig = settings_reconstructions_figure(
        hwc(images), {k: hwc(v) for k, v in rows.items()}, labels,
        groups=[name for name, g in groups for _ in range(len(g))],
    )  # fmt: skip
    save_figure(fig, out / "reconstructions.png")
    curves = {}
    for s in specs:
        rec = results[s["setting"]]
        dims = 3 * 36 * 64
        density = s["options"].get("likelihood") not in DISCRETE
        # a density's D log 255 per dimension puts it on the 8-bit scale (no dequantization
        # here: the NLL column of the table is the dequantized bound)
        shift = math.log2(255.0) if density else 0.0
        curves[s["setting"]] = [v / (dims * math.log(2.0)) + shift for v in rec["val_losses"]]
    fig = loss_curves_figure(curves, ylabel="validation -ELBO (bits/dim)")
    save_figure(fig, out / "convergence.png")
