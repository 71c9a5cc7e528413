"""Which generative model? VAE variants of one finished run, measured through the experiment.

A *variant* is a name and a change to the ``[vae]`` table of a finished run of ``ppl-ood
reproduce`` (the *base run*, e.g. ``textures --preset converged``): another pixel likelihood,
KL weight, latent size or decoding (:data:`VARIANTS`). :func:`variant_run` makes the run folder
of one variant: the base run's stored experiment with the ``[vae]`` table changed, on the
encoders ``none`` and ``amortized`` (no rows trained on reconstructions: their predictors depend
on the VAE); the base run's motions and predictor checkpoints of the seed are copied (a
predictor trained on raw images does not depend on the VAE), and so are the prediction files
that can still be the run's own (the rows without the VAE; with the base run's VAE, all). Then
the run's own stages: :meth:`~ppl_ood.experiment.run.Run.train`, which skips the copied
predictors (their model config, training settings and data checksums match) and trains the VAE
alone, unless a finished VAE of identical training settings (the base run's, another variant's:
``decode`` is a prediction-time setting) was copied in first;
:meth:`~ppl_ood.experiment.run.Run.predict`, which keeps every copied file whose request is the
run's (and recomputes the others); and :func:`~ppl_ood.experiment.report.write_report`.

:func:`variant_study` runs every variant into ``STUDY/<variant>/`` and writes ``variants.json``
(sealed) with, per variant: its options, the VAE's training record, the **selection columns**
(validation motions of the training environments only: the NLL in bits/dim,
:func:`~ppl_ood.experiment.compare_vae.nll_bits_per_dim`, and the task fidelity, the AUROC of
"crash within 2 s" of the base run's ``deterministic`` predictor on the raw images and on the
variant's reconstructions, :func:`~ppl_ood.experiment.compare_vae.fidelity`) and, per set and
family, the + VAE and the without-VAE rows' summary (:func:`~ppl_ood.experiment.swap.row_summary`),
what the VAE adds (:func:`vae_gain`) and the + VAE row's TTC-std ratio (the set's mean TTC std
over that on ``train``). :func:`choose_variant` is the selection rule, fixed before any study
was run; it reads the selection columns only. Each variant's reconstructions of a training, a
dark-ceiling, a walls-and-floor and (where the data attributes crashes to cones) a near-cone
image are ``STUDY/<variant>/figures/variant_reconstructions.png``, all variants side by side
``STUDY/reconstructions.png``. Interrupted, a study resumes: every stage keeps its finished files.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ppl_ood.experiment.layout import Row, RunLayout

#: The variants: name (also the folder) -> changes to the base run's ``[vae]`` table. The base
#: run's own table is ``default`` (``textures``: discretized logistic with a per-pixel scale,
#: 32 latents, KL weight 1, decoding by sampling).
VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "logistic-channel": {"likelihood": "discretized_logistic", "pixel_scale": "channel"},
    "gaussian-learned": {"likelihood": "gaussian", "pixel_scale": "channel"},
    "gaussian-fixed": {"likelihood": "gaussian", "pixel_scale": "fixed"},
    "cont-bernoulli": {"likelihood": "continuous_bernoulli", "pixel_scale": "channel"},
    "kl-2": {"kl_weight": 2.0},
    "kl-4": {"kl_weight": 4.0},
    "latent-16": {"latent_dim": 16},
    "decode-mean": {"decode": "mean"},
    "recon-frozen": {"recon_mode": "frozen"},
    "recon-fresh": {"recon_mode": "fresh"},
}
#: Options of a variant outside ``[vae]``: how the base run's rows trained on reconstructions
#: are trained (``recon_mode``; :data:`ppl_ood.workflow.RECON_MODES`). A variant that names one
#: keeps the base run's ``recon_families`` (its VAE and other predictors stay the base run's);
#: the other variants evaluate no such row.
PREDICTOR_OPTIONS = ("recon_mode",)
#: The study's own record in its folder.
STUDY_FILE = "variants.json"
#: A variant's selection columns, cached in its folder (sealed, with the request they answer).
SELECTION_FILE = "selection.json"
#: The judge of the task fidelity: the base run's predictor of this family on raw images.
JUDGE = "deterministic"
#: Importance samples K of the validation NLL (as ``scripts/compare_vae.py``).
NLL_SAMPLES = 64
#: Training settings of the VAE that are not part of its training (prediction-time only).
PREDICTION_ONLY = ("decode",)
#: Experiment settings a variant does not take from its base run (what it evaluates).
EVALUATED = ("encoders", "encoder_options", "recon_families", "recon_mode")
#: The named images of the reconstruction figure: (label, evaluated set), where the set exists.
FIGURE_SETS = (("training", "train"), ("dark ceiling", "test_dark_ceiling"),
               ("walls and floor", "test"))  # fmt: skip
#: The object kind of the figure's near-object image (its first motion that hits one first).
NEAR_KIND = "cone"

RULE = (
    "the highest validation AUROC of \"crash within 2 s\" of the base run's deterministic "
    "predictor on the variant's reconstructions, decoded as the variant decodes (validation "
    "motions of the training environments); variants within 0.01 of the best are tied and the "
    "lower validation NLL (bits/dim) wins (equal NLLs: the earlier variant)"
)


def check_options(options: dict) -> dict:
    """Refuse an option that is neither of the ``[vae]`` table nor :data:`PREDICTOR_OPTIONS`.

    Raises:
        ValueError: For an unknown key, a key of another table (a variant changes the VAE
            alone, or how the rows trained on reconstructions are trained), or a value the
            ``[vae]`` table refuses.
    """
    from ppl_ood.config import unknown_name
    from ppl_ood.experiment.config import SETTINGS, VAE_DEFAULTS
    from ppl_ood.experiment.load import resolve_vae
    from ppl_ood.workflow import RECON_MODES

    if not isinstance(options, dict):
        raise ValueError(f"options: expected a dict of [vae] options, got {options!r}")
    if "recon_mode" in options and options["recon_mode"] not in RECON_MODES:
        raise unknown_name("options: recon_mode", options["recon_mode"], RECON_MODES)
    predictor = {k: options[k] for k in PREDICTOR_OPTIONS if k in options}
    options = {k: v for k, v in options.items() if k not in PREDICTOR_OPTIONS}
    other = sorted(k for k in options if k not in VAE_DEFAULTS and k in SETTINGS)
    if other:
        raise ValueError(
            f"options: {other} are not [vae] options: a variant changes only the [vae] table "
            "(its predictors are the base run's); for another experiment setting make another "
            "base run with `ppl-ood reproduce`"
        )
    unknown = sorted(k for k in options if k not in VAE_DEFAULTS)
    if unknown:
        raise ValueError(
            f"options: unknown [vae] option(s) {unknown}; valid: {', '.join(VAE_DEFAULTS)}"
        )
    resolve_vae(dict(options), "options")  # the types and bounds of a [vae] table
    return {**options, **predictor}


def variant_vae(stored_vae: dict, options: dict) -> dict:
    """The resolved ``[vae]`` table of a variant: the base run's with ``options`` on top."""
    from ppl_ood.experiment.load import resolve_vae

    vae = {k: v for k, v in check_options(options).items() if k not in PREDICTOR_OPTIONS}
    return resolve_vae({**stored_vae, **vae}, "options")


def base_layout(base_run: Path, seed: int) -> tuple[RunLayout, dict]:
    """The layout and sealed config of a base run whose ``seed`` is finished.

    Raises:
        ValueError: For a folder that holds no run, or a run whose ``seed`` is not finished or
            whose predictor checkpoints of ``seed`` are missing.
    """
    from ppl_ood.experiment.swap import run_layout

    base_run = Path(base_run)
    try:
        lay, conf = run_layout(base_run)
    except ValueError as err:
        raise ValueError(f"base_run: {err}") from None
    if seed not in conf.get("seeds", []):
        raise ValueError(
            f"base_run: {base_run} has no finished seed {seed} (its finished seeds: "
            f"{conf.get('seeds')}); finish it with `ppl-ood reproduce ... --out {base_run}` "
            "or pass the seed of a finished one"
        )
    exp = conf["experiment"]
    if JUDGE not in exp.get("families", []):
        raise ValueError(f"base_run: {base_run} has no {JUDGE!r} family (the fidelity's judge); "
                         "use a run whose families include it")  # fmt: skip
    for model in ["vae", *exp["families"]]:
        if not (lay.checkpoint(seed, model) / "meta.json").is_file():
            raise ValueError(
                f"base_run: {lay.checkpoint(seed, model)} is not a finished checkpoint; "
                f"rerun `ppl-ood reproduce ... --out {base_run}` to finish it"
            )
    return lay, conf


def variant_config(stored: dict, options: dict):
    """The :class:`~ppl_ood.experiment.config.ExperimentConfig` of a variant of ``stored``."""
    from ppl_ood.experiment.swap import ENCODERS, stored_config

    vae = variant_vae(stored["vae"], options)
    if "recon_mode" not in options:
        return stored_config(stored, vae=vae, encoders=list(ENCODERS), recon_families=[])
    if not stored.get("recon_families"):
        raise ValueError(
            "options: recon_mode changes the rows trained on reconstructions, and the base run "
            "has none (recon_families = []); use a base run with recon_families"
        )
    return stored_config(stored, vae=vae, encoders=list(ENCODERS),
                         recon_mode=options["recon_mode"])  # fmt: skip


def _vae_training(exp: dict) -> dict:
    """What a run's VAE checkpoint depends on, of its experiment (all but prediction settings)."""
    out = {k: v for k, v in exp.items() if k not in (*EVALUATED, "vae")}
    return out | {"vae": {k: v for k, v in exp["vae"].items() if k not in PREDICTION_ONLY}}


def _reusable_vae(cfg, seed: int, candidates: list[Path]) -> Path | None:
    """The first finished VAE checkpoint of ``candidates`` trained with ``cfg``'s settings."""
    from ppl_ood.experiment.config import RUN_IGNORED
    from ppl_ood.experiment.swap import run_layout

    mine = _vae_training({k: v for k, v in cfg.to_dict().items() if k not in RUN_IGNORED})
    for root in candidates:
        try:
            lay, conf = run_layout(root)
        except ValueError:
            continue
        ck = lay.checkpoint(seed, "vae")
        if (ck / "meta.json").is_file() and _vae_training(conf["experiment"]) == mine:
            return ck
    return None


def _same_recon_mode(checkpoint: Path, cfg) -> bool:
    """Whether a recon-trained checkpoint was trained with ``cfg``'s ``recon_mode``."""
    from ppl_ood.checkpoint import CheckpointError, read_metadata

    try:
        prov = read_metadata(checkpoint).get("provenance") or {}
    except (CheckpointError, OSError, ValueError):
        return False
    return prov.get("recon_mode", "frozen") == cfg.recon_mode


def variant_run(
    base_run: Path, options: dict, out: Path, seed: int = 0, workers: int = 2,
    progress: bool = True, reuse: list[Path] | tuple[Path, ...] = (),
) -> dict:  # fmt: skip
    """Make the run folder ``out`` of the base run with its ``[vae]`` table changed by ``options``.

    Args:
        base_run: A finished run folder of ``ppl-ood reproduce`` (``seed`` finished).
        options: ``[vae]`` keys and their new values (``{}``: the base run's own VAE).
        out: The variant's run folder (resumed if it holds this variant).
        seed: The training seed.
        workers: Worker processes of the stages.
        progress: Show tqdm bars.
        reuse: Other run folders (variants of the same study) whose finished VAE is copied
            instead of trained when its training settings are this variant's (the base run's
            VAE is always a candidate).

    Returns:
        The report (what ``out/metrics.json`` holds), with ``vae_from``: the folder whose VAE
        was copied (None: trained here).

    Raises:
        ValueError: For an unfinished base run, an unknown option or one outside ``[vae]``.
    """
    import shutil

    from ppl_ood.checkpoint import checkpoint_sha256
    from ppl_ood.experiment.report import write_report
    from ppl_ood.experiment.run import Run
    from ppl_ood.experiment.swap import copy_checkpoint, copy_motions, same_checkpoint
    from ppl_ood.lock import output_lock

    base_run, out = Path(base_run), Path(out)
    base, conf = base_layout(base_run, seed)
    cfg = variant_config(conf["experiment"], options)
    if out.resolve() == base_run.resolve():
        raise ValueError(f"out: {out} is the base run; pass another folder")
    run = Run(cfg, out, workers=workers, progress=progress)
    out.mkdir(parents=True, exist_ok=True)
    with output_lock(out, "out", "variant_run"):
        run.write_config()  # refuses a folder of other settings
        copy_motions(base, run, (*cfg.train_envs, *cfg.test_envs))
        recon = [Row(f, "amortized", recon=True).model for f in cfg.recon_families]
        for fam in [*cfg.families, *recon]:  # raw images: the VAE plays no part; the recon rows
            s, d = base.checkpoint(seed, fam), run.checkpoint(seed, fam)  # are retrained if other
            if fam in recon and (d / "meta.json").is_file() and not _same_recon_mode(s, cfg):
                continue  # the variant's own (a fresh one): the base run's is not its own
            if not same_checkpoint(s, d):
                d.parent.mkdir(parents=True, exist_ok=True)
                copy_checkpoint(s, d)
        mine = run.checkpoint(seed, "vae")
        src = _reusable_vae(cfg, seed, [base_run, *[Path(r) for r in reuse if Path(r) != out]])
        if src is not None and not same_checkpoint(src, mine):
            mine.parent.mkdir(parents=True, exist_ok=True)
            copy_checkpoint(src, mine)
        run.train(seed)  # skips what matches its request: the predictors, a reused VAE
        vae_from = None
        if src is not None and checkpoint_sha256(mine) == checkpoint_sha256(src):
            vae_from = str(src.parents[2])
        same_vae = checkpoint_sha256(mine) == checkpoint_sha256(base.checkpoint(seed, "vae"))
        for eval_set in cfg.eval_sets:  # the base run's files that may be this run's own
            keys = [r.key for r in run.rows() if same_vae or r.encoder == "none"]
            for key in keys + (["nll"] if same_vae else []):
                s, d = base.prediction(seed, eval_set, key), run.prediction(seed, eval_set, key)
                if s.is_file() and not d.is_file():
                    d.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(s, d.with_suffix(".partial"))
                    d.with_suffix(".partial").rename(d)
        run.predict(seed)  # keeps a file whose request is the run's; recomputes the others
        return write_report(run, latent_map=False) | {"vae_from": vae_from}


# ----------------------------------------------------------------------------- measures
def vae_gain(with_vae: dict, without: dict) -> dict:
    """What the VAE adds to a family: + VAE minus without, in points of crashes averted.

    ``beta_nonneg``: the mean over the autonomy levels that *both* rows reach with beta >= 0
    (where the rule is risk-averse) of the difference, None if there is no such level;
    ``all``: the mean over every level (the whole curve).
    """
    a, b = np.asarray(with_vae["averted"], float), np.asarray(without["averted"], float)
    both = np.asarray(with_vae["beta_nonneg"]) & np.asarray(without["beta_nonneg"])
    return {
        "beta_nonneg": float((a - b)[both].mean()) if both.any() else None,
        "all": float((a - b).mean()),
    }


def set_summary(metrics: dict, families: list[str]) -> dict:
    """Per set and family: the rows with and without the VAE, their difference, the ratio.

    The rows are :func:`~ppl_ood.experiment.swap.row_summary`'s, the difference
    :func:`vae_gain`'s, the ratio the + VAE row's mean TTC std on the set over that on ``train``.
    """
    from ppl_ood.experiment.config import TRAIN_SET
    from ppl_ood.experiment.swap import row_summary

    out = {}
    labels = {r["method"] for r in metrics["sets"][TRAIN_SET]["table"]["rows"]}
    for eval_set in metrics["sets"]:
        out[eval_set] = {}
        for fam in families:
            w = row_summary(metrics, eval_set, Row(fam, "amortized"))
            wo = row_summary(metrics, eval_set, Row(fam))
            ref = row_summary(metrics, TRAIN_SET, Row(fam, "amortized"))["ttc_std_mean"]
            ratio = w["ttc_std_mean"] / ref if ref > 0 else None
            out[eval_set][fam] = {"with_vae": w, "without": wo, "gain": vae_gain(w, wo),
                                  "ttc_std_ratio": ratio}  # fmt: skip
            rrow = Row(fam, "amortized", recon=True)
            if rrow.label in labels:  # the row trained on reconstructions, against + VAE
                r = row_summary(metrics, eval_set, rrow)
                ref = row_summary(metrics, TRAIN_SET, rrow)["ttc_std_mean"]
                out[eval_set][fam]["recon"] = {
                    "row": r, "minus_vae": vae_gain(r, w),
                    "ttc_std_ratio": r["ttc_std_mean"] / ref if ref > 0 else None,
                }  # fmt: skip
    return out


def selection(run, seed: int, judge: Path, nll_samples: int = NLL_SAMPLES) -> dict:
    """The selection columns of a variant's VAE on the validation motions of the training envs.

    The validation motions are those the VAE's early stopping held out (the run's seeded
    split); the columns are those of :func:`~ppl_ood.experiment.compare_vae.validation_scores`
    with the run's ``samples``, plus ``auroc_decoded``: the AUROC on reconstructions decoded
    as the variant decodes. Cached in the run folder's :data:`SELECTION_FILE` with its request.
    """
    import torch

    from ppl_ood.atomic import read_sealed_json, write_json_atomic
    from ppl_ood.checkpoint import checkpoint_sha256
    from ppl_ood.config import sha256_file
    from ppl_ood.data.loader import split_indices
    from ppl_ood.data.storage import num_motions
    from ppl_ood.experiment.compare_vae import validation_scores
    from ppl_ood.models.io import load_family, load_vae
    from ppl_ood.workflow import load_rows

    c = run.cfg
    vae_dir = run.checkpoint(seed, "vae")
    request = {
        "vae_sha256": checkpoint_sha256(vae_dir),
        "judge_sha256": checkpoint_sha256(judge),
        "train_files_sha256": [sha256_file(f) for f in run.train_files()],
        "val_fraction": c.val_fraction,
        "seed": seed,
        "samples": c.samples,
        "nll_samples": nll_samples,
        "decode": c.vae["decode"],
    }
    path = run.root / SELECTION_FILE
    done, _ = read_sealed_json(path) if path.is_file() else (None, None)
    if done is not None and done.get("request") == request:
        return done["scores"]
    n = sum(num_motions(Path(f)) for f in run.train_files())
    _, val_idx = split_indices(n, c.val_fraction, seed)  # the VAE's validation motions
    val = load_rows(run.train_files(), [int(i) for i in val_idx])
    with torch.random.fork_rng(devices=[]):
        s = validation_scores(load_vae(vae_dir), load_family(judge), val, nll_samples,
                              c.samples, seed)  # fmt: skip
    scores = {"num_val": s["num_val"], "val_bits_per_dim": s["val_bits_per_dim"], **s["val"],
              "auroc_decoded": s["val"][f"auroc_{c.vae['decode']}"]}  # fmt: skip
    write_json_atomic(path, {"request": request, "scores": scores}, seal=True)
    return scores


def figure_images(run, seed: int) -> list[tuple[str, list[str], int]]:
    """The images of the reconstruction figure: ``(label, files, motion index)`` each.

    The first evaluated motion of each of :data:`FIGURE_SETS` the run has, then the first
    motion of the test sets (in order) whose first hit is a :data:`NEAR_KIND` (where the data
    attributes crashes).
    """
    from ppl_ood.data.storage import HIT_KINDS, open_motions

    out = []
    for label, eval_set in FIGURE_SETS:
        if eval_set in run.cfg.eval_sets:
            files, idx = run.eval_indices(eval_set, seed)
            out.append((label, files, idx[0]))
    for env in run.cfg.test_envs:
        f = str(run.data_file(env))
        with open_motions(f) as h:
            if "hit_kind" not in h or NEAR_KIND not in HIT_KINDS:
                continue
            hits = np.flatnonzero(np.asarray(h["hit_kind"]) == HIT_KINDS.index(NEAR_KIND))
        if len(hits):
            out.append((f"near {NEAR_KIND} ({env})", [f], int(hits[0])))
            break
    return out


def decoded_images(vae, x, decode: str, draws: int, seed: int):
    """``draws`` reconstructions of ``x`` (N, 3, H, W) as ``decode`` says: (N, draws, H, W, 3)."""
    import torch

    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        mu, sd = vae.encode(x)
        z = mu[:, None] + sd[:, None] * torch.randn(len(x), draws, mu.shape[1])  # (N, K, D)
        z = z.reshape(-1, mu.shape[1])
        rec = vae.decode_mean(z) if decode == "mean" else vae.sample_x(z)
    return rec.reshape(len(x), draws, *rec.shape[1:]).permute(0, 1, 3, 4, 2).numpy()


def figures(runs: dict[str, Any], seed: int, out: Path) -> dict[str, str]:
    """Each variant's reconstructions, and all variants side by side in ``out``.

    Returns:
        variant name -> its figure's path relative to ``out``.
    """
    from ppl_ood.experiment.figures import read_images
    from ppl_ood.figures import reconstructions_figure
    from ppl_ood.figures.common import save_figure
    from ppl_ood.figures.vae_settings import settings_reconstructions_figure
    from ppl_ood.inference.predictive import images_from_uint8
    from ppl_ood.models.io import load_vae

    first = next(iter(runs.values()))
    shown = figure_images(first, seed)
    x = np.concatenate([read_images(files, [i]) for _, files, i in shown])  # (N, 36, 64, 3)
    labels = [lab for lab, _, _ in shown]
    xt = images_from_uint8(x)
    written, rows = {}, {}
    for name, run in runs.items():
        vae = load_vae(run.checkpoint(seed, "vae"))
        decode = run.cfg.vae["decode"]
        rec = decoded_images(vae, xt, decode, 2, seed)
        fig = reconstructions_figure(x, rec, labels, groups=labels,
                                     title=f"{name} (decode {decode})")
        path = save_figure(fig, run.root / "figures" / "variant_reconstructions.png")
        written[name] = Path(path).relative_to(out).as_posix()
        rows[name] = rec[:, 0]
    fig = settings_reconstructions_figure(x, rows, labels, groups=labels)
    save_figure(fig, out / "reconstructions.png")
    return written


# ----------------------------------------------------------------------------- the study
def variant_study(
    base_run: Path, out: Path, variants: dict[str, dict] | list[str] | None = None,
    seed: int = 0, workers: int = 2, progress: bool = True,
) -> dict:  # fmt: skip
    """Run every variant of ``base_run`` into ``out/<name>/`` and write ``out/variants.json``.

    Args:
        base_run: A finished run folder (``seed`` finished).
        out: The study folder.
        variants: name -> ``[vae]`` changes, or names of :data:`VARIANTS` (default: all).
        seed: The training seed.
        workers: Worker processes of the stages.
        progress: Show tqdm bars.

    Returns:
        The study (what ``out/variants.json`` holds), with the choice of :func:`choose_variant`.
    """
    from ppl_ood.atomic import write_json_atomic
    from ppl_ood.checkpoint import checkpoint_sha256, read_metadata
    from ppl_ood.data.identity import git_commit
    from ppl_ood.experiment.compare_vae import folder_name
    from ppl_ood.experiment.run import Run
    from ppl_ood.inference.precision import machine_record

    if variants is None:
        variants = dict(VARIANTS)
    elif not isinstance(variants, dict):
        unknown = [v for v in variants if v not in VARIANTS]
        if unknown:
            raise ValueError(f"variants: unknown {unknown}; valid: {', '.join(VARIANTS)}")
        variants = {v: VARIANTS[v] for v in variants}
    if not variants:
        raise ValueError(f"variants: give at least one (valid: {', '.join(VARIANTS)})")
    for opts in variants.values():
        check_options(opts)
    base_run, out = Path(base_run), Path(out)
    base, conf = base_layout(base_run, seed)
    folders = {name: folder_name(name) for name in variants}
    if len(set(folders.values())) < len(folders):
        raise ValueError(f"variants: names {list(folders)} share a folder name; rename one")
    judge = base.checkpoint(seed, JUDGE)
    records, runs, done = {}, {}, []
    for name, opts in variants.items():
        folder = out / folders[name]
        try:
            metrics = variant_run(base_run, opts, folder, seed, workers, progress, reuse=done)
        except FloatingPointError as err:  # a diverged VAE is a result, not a crash
            records[name] = {"options": opts, "folder": folders[name], "failed": str(err)}
            continue
        done.append(folder)
        run = Run(variant_config(conf["experiment"], opts), folder, workers, progress)
        runs[name] = run
        meta = read_metadata(run.checkpoint(seed, "vae"))
        rec = meta.get("record") or {}
        records[name] = {
            "options": opts,
            "folder": folders[name],
            "vae": {
                "config": meta.get("config"),
                "cap": (meta.get("train_config") or {}).get("epochs"),
                "epochs_run": rec.get("epochs_run"),
                "best_epoch": rec.get("best_epoch"),
                "stopped_early": rec.get("stopped_early"),
                "seconds": rec.get("seconds"),
                "sha256": checkpoint_sha256(run.checkpoint(seed, "vae")),
                "reused_from": metrics["vae_from"],
            },
            "selection": selection(run, seed, judge),
            "sets": set_summary(metrics, list(run.cfg.families)),
        }
    if not runs:
        raise ValueError(f"variants: every variant diverged ({records}); see their folders")
    for name, fig in figures(runs, seed, out).items():
        records[name]["figure"] = fig
    first = next(iter(runs.values())).cfg
    study = {
        "experiment": first.name,
        "base_run": str(base_run),
        "base_vae": conf["experiment"]["vae"],
        "seed": seed,
        "families": list(first.families),
        "sets": list(first.eval_sets),
        "judge": JUDGE,
        "nll_samples": NLL_SAMPLES,
        "variants": records,
        "order": list(records),  # the file's keys are sorted; the rule's ties need the order
        "machine": machine_record(),
        "commit": git_commit(),
    }
    study["choice"] = choose_variant(study)
    write_json_atomic(out / STUDY_FILE, study, seal=True)
    return study


def choose_variant(study: dict) -> dict:
    """The selection rule, fixed before any study was run; it reads the selection columns only.

    The chosen variant has the highest validation AUROC of "crash within 2 s" of the base run's
    deterministic predictor on the variant's reconstructions, decoded as the variant decodes
    (``selection.auroc_decoded``: validation motions of the training environments); variants
    within 0.01 of the best are tied and the lower validation NLL in bits/dim wins (equal NLLs:
    the earlier variant). A variant whose training diverged, or whose AUROC or NLL is not a
    number, is never chosen, nor one that changes only how the predictors are trained
    (:data:`PREDICTOR_OPTIONS`: it has the base run's VAE)
    (:func:`~ppl_ood.experiment.compare_vae.best_by_fidelity`, the rule of
    :func:`~ppl_ood.experiment.compare_vae.choose_setting` with the decoding fixed by the
    variant). No test-set number is read.
    """
    from ppl_ood.experiment.compare_vae import best_by_fidelity

    def num(v):
        return float("nan") if v is None else float(v)

    scores = {}
    for name in order(study):
        if set(study["variants"][name].get("options", {})) & set(PREDICTOR_OPTIONS):
            continue  # the base run's VAE, other predictors: not a choice of generative model
        sel = study["variants"][name].get("selection")
        if sel is not None:  # a diverged variant has none
            scores[name] = (num(sel["auroc_decoded"]), num(sel["val_bits_per_dim"]))
    return {"variant": best_by_fidelity(scores), "rule": RULE}


def order(study: dict) -> list[str]:
    """The study's variants in the order they were given (its ``order``)."""
    return list(study.get("order") or study["variants"])


def read_study(folder: Path) -> dict:
    """A study's ``variants.json``, checked against its seal."""
    from ppl_ood.atomic import read_sealed_json

    obj, problem = read_sealed_json(Path(folder) / STUDY_FILE)
    if obj is None:
        raise ValueError(
            f"study: {Path(folder) / STUDY_FILE} {problem}; rerun scripts/vae_variants.py "
            "(finished variants are kept)"
        )
    return obj


# ----------------------------------------------------------------------------- the tables
def _signed(v: float | None) -> str:
    return "–" if v is None else f"{v:+.1f}"


def _options(opts: dict) -> str:
    return ", ".join(f"{k} = {v}" for k, v in opts.items()) or "(the base run's)"


def variants_markdown(study: dict) -> list[str]:
    """The tables of one study (markdown lines): selection columns, then per set."""
    chosen = study["choice"]["variant"]
    v = {name: study["variants"][name] for name in order(study)}
    fams = study["families"]
    base = ", ".join(f"{k} = {val}" for k, val in study["base_vae"].items())
    num_val = next(r["selection"]["num_val"] for r in v.values() if "failed" not in r)
    lines = [
        f"### {study['experiment']}, seed {study['seed']}",
        "",
        f"Base run `{study['base_run']}`, `[vae]` {base}. Selection columns: validation "
        f"motions of the training environments ({num_val}), NLL with K = "
        f"{study['nll_samples']}, AUROC of the base run's {study['judge']} predictor. "
        f"Chosen (**bold**): {study['choice']['rule']}.",
        "",
        "| variant | `[vae]` changes | VAE epochs (best) | val NLL bits/dim | val AUROC raw | "
        "val AUROC recon. (as decoded) |",
        "|:--|:--|--:|--:|--:|--:|",
    ]
    for name, r in v.items():
        if "failed" in r:
            lines.append(f"| {name} | {_options(r['options'])} | diverged: {r['failed']} | | | |")
            continue
        s, vae = r["selection"], r["vae"]
        ep = (f"{vae['epochs_run']} ({vae['best_epoch'] + 1})" if vae["epochs_run"] is not None
              else "?")  # fmt: skip
        if vae.get("reused_from"):
            ep += " reused"
        label = f"**{name}**" if name == chosen else name
        lines.append(
            f"| {label} | {_options(r['options'])} | {ep} | {s['val_bits_per_dim']:.3f} | "
            f"{s['auroc_raw']:.3f} | {s['auroc_decoded']:.3f} |"
        )
    lines.append("")
    for eval_set in study["sets"]:
        lines += [
            f"#### {eval_set}",
            "",
            "Per family: + VAE minus without (points of crashes averted), mean over the levels "
            "both rows reach with beta >= 0 (–: none), in brackets over the whole curve "
            "(50-90 %), then the + VAE row's TTC-std ratio (mean TTC std on this set / on "
            "`train`).",
            "",
            "| variant | " + " | ".join(Row(f).label for f in fams) + " |",
            "|:--|" + "--:|" * len(fams),
        ]
        for name, r in v.items():
            if "failed" in r:
                continue
            cells = []
            for fam in fams:
                c = r["sets"][eval_set][fam]
                ratio = "–" if c["ttc_std_ratio"] is None else f"{c['ttc_std_ratio']:.2f}"
                cells.append(f"{_signed(c['gain']['beta_nonneg'])} "
                             f"[{_signed(c['gain']['all'])}] · {ratio}")  # fmt: skip
            label = f"**{name}**" if name == chosen else name
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    recon = {name: r for name, r in v.items() if "failed" not in r
             and any("recon" in c for c in r["sets"][study["sets"][0]].values())}  # fmt: skip
    if recon:
        lines += [
            "#### Rows trained on reconstructions",
            "",
            "Recon-trained + VAE minus + VAE of the same family (points of crashes averted), "
            "mean over the levels both reach with beta >= 0 (–: none), in brackets over the "
            "whole curve, then the recon-trained row's mean crashes averted (50-90 %) and its "
            "TTC-std ratio.",
            "",
            "| variant | row | " + " | ".join(study["sets"]) + " |",
            "|:--|:--|" + "--:|" * len(study["sets"]),
        ]
        for name, r in recon.items():
            for fam in fams:
                if "recon" not in r["sets"][study["sets"][0]][fam]:
                    continue
                cells = []
                for eval_set in study["sets"]:
                    c = r["sets"][eval_set][fam]["recon"]
                    ratio = "–" if c["ttc_std_ratio"] is None else f"{c['ttc_std_ratio']:.2f}"
                    cells.append(f"{_signed(c['minus_vae']['beta_nonneg'])} "
                                 f"[{_signed(c['minus_vae']['all'])}] · "
                                 f"{c['row']['mean_averted']:.1f} · {ratio}")  # fmt: skip
                label = Row(fam, "amortized", recon=True).label
                lines.append(f"| {name} | {label} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines
