"""Which side flips it? One run's VAE with another run's predictors, prediction only.

Two run folders of one experiment that differ only in training length (the ``quick`` and the
``converged`` preset: same data, seed, VAE and family settings; other epoch caps) give four
pairings of a VAE with a set of predictors. :func:`swap_run` makes the run folder of one
pairing: the data and the predictors of one run, the VAE of the other, copied (never
retrained); then the experiment's own prediction stage and report
(:meth:`~ppl_ood.experiment.run.Run.predict`, :func:`~ppl_ood.experiment.report.write_report`)
on the encoders ``none`` and ``amortized``, so a pairing's table reads like any run's (betas,
beta < 0 marks, the random rule). The rows trained on reconstructions are left out: their
predictors were trained on one VAE's reconstructions, which is what a pairing changes.

:func:`swap_study` makes every pairing of the labelled runs (the diagonal too, so that the four
cells come from one code path at one commit) and writes ``swap.json`` (sealed) with, per set and
family, the + VAE row's crashes averted (mean over the autonomy levels, and over the levels it
reaches with beta >= 0), AUROC of "crash within 2 s" and mean TTC std, and the same of the
predictor alone. :func:`swap_markdown` turns a study into the tables of ``docs/generative.md``
(``scripts/generative_page.py``). Interrupted, a study resumes: each pairing is a run folder
whose finished prediction files are kept (their own requests and seals decide).
"""

from __future__ import annotations

import functools
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ppl_ood.experiment.layout import Row, RunLayout

if TYPE_CHECKING:
    from ppl_ood.experiment.config import ExperimentConfig

#: The encoders a pairing evaluates: the predictor alone and the VAE's amortized posterior.
ENCODERS = ("none", "amortized")
#: Experiment settings two runs may differ in (everything else must match).
TRAINING_LENGTH = ("preset", "predictor_epochs", "encoders", "encoder_options", "recon_families")
#: The swap study's own record in its folder.
STUDY_FILE = "swap.json"


def run_layout(root: Path) -> tuple[RunLayout, dict]:
    """The layout of a run folder of ``ppl-ood reproduce`` and its sealed ``config.json``.

    Raises:
        ValueError: If ``root`` holds no run (no ``config.json``), or its config is edited.
    """
    root = Path(root)
    if not (root / "config.json").is_file():
        raise ValueError(f"runs: {root} holds no run of `ppl-ood reproduce` (no config.json)")
    conf = RunLayout(root, "", ()).read_config()  # the sealed read: refuses an edited config
    exp = conf["experiment"]
    return RunLayout(root, exp.get("scenario", ""), tuple(exp.get("train_envs", ()))), conf


def _arrays_digest(path: Path) -> str:
    """:func:`~ppl_ood.config.arrays_sha256` of a motions file's datasets, not its attributes.

    Two runs made at different commits hold the same motions under other ``git_commit``
    attributes (which the file's own seal covers); the datasets say whether the data is the same.
    A file is hashed once per process while its size and modification time stay the same (a
    study checks each pair of runs in two crossed pairings).
    """
    st = Path(path).stat()
    return _digest_of(str(Path(path).resolve()), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=256)
def _digest_of(path: str, size: int, mtime_ns: int) -> str:
    import h5py

    from ppl_ood.config import arrays_sha256

    with h5py.File(path, "r") as f:
        return arrays_sha256({}, {k: f[k][()] for k in f.keys()})


def check_pairable(a: Path, b: Path, seed: int) -> dict:
    """The experiment of ``b`` if runs ``a`` and ``b`` differ only in training length.

    Raises:
        ValueError: If either folder is not a finished run of ``seed``, the experiments differ
            in anything but :data:`TRAINING_LENGTH` and the VAE's ``epochs``, or the motions
            files differ.
    """
    (la, ca), (lb, cb) = run_layout(a), run_layout(b)
    for root, conf in ((a, ca), (b, cb)):
        if seed not in conf.get("seeds", []):
            raise ValueError(
                f"runs: {root} has no finished seed {seed} (its seeds: {conf.get('seeds')}); "
                "pass --seed of a seed both runs finished"
            )
    ea, eb = ca["experiment"], cb["experiment"]
    va = {k: v for k, v in ea.get("vae", {}).items() if k != "epochs"}
    vb = {k: v for k, v in eb.get("vae", {}).items() if k != "epochs"}
    diff = sorted(
        k for k in set(ea) | set(eb)
        if k not in (*TRAINING_LENGTH, "vae") and ea.get(k) != eb.get(k)
    )  # fmt: skip
    if va != vb:
        diff.append("vae (other than epochs)")
    if diff:
        raise ValueError(
            f"runs: {a} and {b} differ in {diff}; a pairing needs two runs of one experiment "
            "that differ only in training length (e.g. its quick and converged presets)"
        )
    for env in dict.fromkeys((*eb["train_envs"], *eb["test_envs"])):
        fa, fb = la.data_file(env), lb.data_file(env)
        if not (fa.is_file() and fb.is_file()):
            same = False
        else:  # a run paired with itself reads one set of files: nothing to compare
            same = fa.resolve() == fb.resolve() or _arrays_digest(fa) == _arrays_digest(fb)
        if not same:
            raise ValueError(
                f"runs: the motions of {env!r} differ between {a} and {b} (or one is missing); "
                "a pairing reads one set of motions"
            )
    return eb


def stored_config(stored: dict, **changes) -> ExperimentConfig:
    """The :class:`~ppl_ood.experiment.config.ExperimentConfig` a run's ``config.json`` holds.

    The stored settings are what the run used (overrides included), so they are taken as they
    are, with ``changes`` on top, and validated as a loaded file is.
    """
    import dataclasses

    from ppl_ood.experiment.config import ExperimentConfig
    from ppl_ood.experiment.load import validate

    values = {**stored, **changes}
    kw = {}
    for f in dataclasses.fields(ExperimentConfig):
        if f.name not in values:
            continue
        v = values[f.name]
        kw[f.name] = tuple(v) if isinstance(v, list) else v
    cfg = ExperimentConfig(**kw)
    validate(cfg)
    return cfg


def copy_checkpoint(src: Path, dst: Path) -> None:
    """Copy a finished checkpoint folder (without its ``resume/`` state or lock files)."""
    if not (src / "meta.json").is_file():
        raise ValueError(f"runs: {src} is not a finished checkpoint (no meta.json)")
    tmp = dst.with_name(dst.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp, ignore=shutil.ignore_patterns("resume", "*.lock"))
    shutil.rmtree(dst, ignore_errors=True)
    tmp.rename(dst)


def same_checkpoint(src: Path, dst: Path) -> bool:
    """Whether ``dst`` is a checkpoint folder with the weights of ``src``."""
    from ppl_ood.checkpoint import checkpoint_sha256

    return dst.is_dir() and checkpoint_sha256(dst) == checkpoint_sha256(src)


def copy_motions(src: RunLayout, dst: RunLayout, envs) -> None:
    """Copy the motions files of ``envs`` from run folder ``src`` to ``dst`` (missing ones only)."""
    for env in dict.fromkeys(envs):
        d = dst.data_file(env)
        if not d.is_file():
            d.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src.data_file(env), d.with_suffix(".partial"))
            d.with_suffix(".partial").rename(d)


def swap_run(
    vae_run: Path, predictor_run: Path, out: Path, seed: int = 0, workers: int = 2,
    progress: bool = True,
) -> dict:  # fmt: skip
    """Predict with ``vae_run``'s VAE and ``predictor_run``'s families into the run folder ``out``.

    ``out`` gets ``predictor_run``'s experiment (encoders ``none`` and ``amortized``, no rows
    trained on reconstructions), a copy of its motions and of the two runs' checkpoints of
    ``seed``; the prediction stage and the report then run as in ``ppl-ood reproduce``.

    Returns:
        The report (what ``out/metrics.json`` holds).
    """
    from ppl_ood.experiment.report import write_report
    from ppl_ood.experiment.run import Run
    from ppl_ood.lock import output_lock

    vae_run, predictor_run, out = Path(vae_run), Path(predictor_run), Path(out)
    stored = check_pairable(vae_run, predictor_run, seed)
    cfg = stored_config(stored, encoders=list(ENCODERS), recon_families=[])
    src_vae, src_pred = RunLayout(vae_run, cfg.scenario, cfg.train_envs), RunLayout(
        predictor_run, cfg.scenario, cfg.train_envs
    )
    run = Run(cfg, out, workers=workers, progress=progress)
    out.mkdir(parents=True, exist_ok=True)
    with output_lock(out, "out", "swap_run"):
        run.write_config()  # refuses a folder of other settings
        copy_motions(src_pred, run, (*cfg.train_envs, *cfg.test_envs))
        models = [("vae", src_vae)] + [(f, src_pred) for f in cfg.families]
        for model, src in models:
            s, d = src.checkpoint(seed, model), run.checkpoint(seed, model)
            if not same_checkpoint(s, d):  # another pairing's model: replace it
                d.parent.mkdir(parents=True, exist_ok=True)
                copy_checkpoint(s, d)
        run.predict(seed)  # each prediction file is checked against its request (model hashes)
        return write_report(run, latent_map=False)  # the VAE's own run has its map


def curve_summary(metrics_set: dict, row: Row) -> dict:
    """Crashes averted of a row on one set's table (mean over levels; over the beta >= 0 ones).

    ``metrics_set`` is one set of a report (``metrics["sets"][name]``) or one of its tables by
    cause (which have no scores).
    """
    table = next(r for r in metrics_set["table"]["rows"] if r["method"] == row.label)
    averted = np.asarray(table["averted"], dtype=float)
    averse = np.asarray(table["below_zero"]) == 0
    return {
        "method": row.label,
        "averted": [float(v) for v in averted],
        "beta_nonneg": [bool(v) for v in averse],
        "mean_averted": float(averted.mean()),
        "mean_averted_beta_nonneg": float(averted[averse].mean()) if averse.any() else None,
        "beta0_point": table.get("neutral"),
    }


def row_summary(metrics: dict, eval_set: str, row: Row) -> dict:
    """Crashes averted (mean over levels; over the beta >= 0 levels), AUROC, TTC std of a row."""
    s = metrics["sets"][eval_set]
    scores = s["scores"][row.key]
    return {
        **curve_summary(s, row),
        "auroc_2s": float(np.mean([sc["auroc_2s"] for sc in scores])),
        "ttc_std_mean": float(np.mean([sc["ttc_std_mean"] for sc in scores])),
    }


def swap_study(
    runs: dict[str, Path], out: Path, seed: int = 0, workers: int = 2, progress: bool = True
) -> dict:
    """Every pairing of the labelled runs' VAEs and predictors, and their summary.

    Args:
        runs: label -> run folder (e.g. ``{"quick": ..., "converged": ...}``), pairwise
            pairable (:func:`check_pairable`).
        out: The study folder: ``vae-<label>+predictors-<label>/`` per pairing, ``swap.json``.
        seed: The training seed (finished in every run).
        workers: Worker processes of the prediction stage.
        progress: Show tqdm bars.

    Returns:
        The study (what ``out/swap.json`` holds).
    """
    from ppl_ood.atomic import write_json_atomic
    from ppl_ood.checkpoint import checkpoint_sha256
    from ppl_ood.data.identity import git_commit
    from ppl_ood.inference.precision import machine_record

    if len(runs) < 2:
        raise ValueError("runs: give at least two labelled run folders (LABEL=DIR)")
    bad = [lab for lab in runs if not lab.replace("-", "").replace("_", "").isalnum()]
    if bad:
        raise ValueError(f"runs: labels {bad} must be letters, digits, - or _ (e.g. quick)")
    labels = list(runs)
    out = Path(out)
    pairs, cfg = {}, None
    for v in labels:
        for p in labels:
            name = f"vae-{v}+predictors-{p}"
            metrics = swap_run(runs[v], runs[p], out / name, seed, workers, progress)
            cfg = metrics["experiment"]
            rows = {}
            for eval_set in metrics["sets"]:
                rows[eval_set] = {
                    fam: {
                        "with_vae": row_summary(metrics, eval_set, Row(fam, "amortized")),
                        "without": row_summary(metrics, eval_set, Row(fam)),
                    }
                    for fam in cfg["families"]
                }
            pairs[name] = {"vae": v, "predictors": p, "folder": name, "sets": rows}
    envs = tuple(cfg["train_envs"])
    lay = {lab: RunLayout(Path(r), cfg["scenario"], envs) for lab, r in runs.items()}
    models = ["vae", *cfg["families"]]
    study = {
        "experiment": cfg["name"],
        "seed": seed,
        "labels": labels,
        "runs": {lab: str(r) for lab, r in runs.items()},
        "checkpoints": {
            lab: {m: checkpoint_sha256(lay[lab].checkpoint(seed, m)) for m in models}
            for lab in labels
        },
        "epochs": {lab: _epochs(lay[lab], seed, models) for lab in labels},
        "families": list(cfg["families"]),
        "sets": list(next(iter(pairs.values()))["sets"]),
        "pairs": pairs,
        "machine": machine_record(),
        "commit": git_commit(),
    }
    write_json_atomic(out / STUDY_FILE, study, seal=True)
    return study


def _epochs(layout: RunLayout, seed: int, models: list[str]) -> dict[str, dict]:
    """Per model: the epochs trained and the cap (from its checkpoint's training record)."""
    from ppl_ood.checkpoint import read_metadata

    out = {}
    for m in models:
        meta = read_metadata(layout.checkpoint(seed, m))
        rec = meta.get("record") or {}
        out[m] = {
            "cap": (meta.get("train_config") or {}).get("epochs"),
            "trained": rec.get("epochs_run"),
            "best": rec.get("best_epoch"),
        }
    return out


def read_study(folder: Path) -> dict:
    """A study's ``swap.json``, checked against its seal."""
    from ppl_ood.atomic import read_sealed_json

    obj, problem = read_sealed_json(Path(folder) / STUDY_FILE)
    if obj is None:
        raise ValueError(
            f"study: {Path(folder) / STUDY_FILE} {problem}; rerun scripts/swap_models.py"
        )
    return obj


def _fmt(v: float | None, digits: int = 1) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def effects(study: dict, eval_set: str) -> dict[str, float]:
    """The mean change of + VAE's mean crashes averted when one side changes, the other held.

    ``vae``: mean over families and predictor labels of (last VAE label - first);
    ``predictors``: mean over families and VAE labels of (last predictor label - first).
    """
    first, last = study["labels"][0], study["labels"][-1]
    pairs = study["pairs"]

    def cell(v, p, fam):
        return pairs[f"vae-{v}+predictors-{p}"]["sets"][eval_set][fam]["with_vae"]["mean_averted"]

    fams = study["families"]
    vae = [cell(last, p, f) - cell(first, p, f) for p in study["labels"] for f in fams]
    pred = [cell(v, last, f) - cell(v, first, f) for v in study["labels"] for f in fams]
    return {"vae": float(np.mean(vae)), "predictors": float(np.mean(pred))}


def swap_markdown(study: dict) -> list[str]:
    """The tables of one study (markdown lines): per set, + VAE per pairing and family."""
    labels, fams = study["labels"], study["families"]
    names = [f"vae-{v}+predictors-{p}" for v in labels for p in labels]
    heads = [f"VAE {study['pairs'][n]['vae']} / predictors {study['pairs'][n]['predictors']}"
             for n in names]  # fmt: skip
    ep = study["epochs"]
    lines = [
        f"### {study['experiment']}, seed {study['seed']}",
        "",
        "Epochs trained (cap): "
        + "; ".join(
            f"{lab}: " + ", ".join(
                f"{m} {ep[lab][m]['trained'] if ep[lab][m]['trained'] is not None else '?'} "
                f"({ep[lab][m]['cap']})"
                for m in ["vae", *fams]
            )
            for lab in labels
        ) + ".",
        "",
    ]  # fmt: skip
    for eval_set in study["sets"]:
        eff = effects(study, eval_set)
        first, last = labels[0], labels[-1]
        lines += [
            f"#### {eval_set}",
            "",
            "Crashes averted (%) by the + VAE row, mean over 50-90 % autonomy; in brackets the "
            "mean over the levels reached with beta >= 0 (–: none), then AUROC (2 s) and mean "
            "TTC std (s). Last column: the predictor alone.",
            "",
            "| Family | " + " | ".join(heads) + " | predictor alone (" + " / ".join(labels) + ") |",
            "|:--|" + "--:|" * (len(heads) + 1),
        ]
        for fam in fams:
            cells = []
            for n in names:
                r = study["pairs"][n]["sets"][eval_set][fam]["with_vae"]
                cells.append(
                    f"{_fmt(r['mean_averted'])} [{_fmt(r['mean_averted_beta_nonneg'])}] · "
                    f"{r['auroc_2s']:.3f} · {r['ttc_std_mean']:.3f}"
                )
            alone = [
                study["pairs"][f"vae-{p}+predictors-{p}"]["sets"][eval_set][fam]["without"]
                for p in labels
            ]
            cells.append(
                " / ".join(f"{_fmt(a['mean_averted'])} · {a['auroc_2s']:.3f}" for a in alone)
            )
            lines.append(f"| {Row(fam).label} | " + " | ".join(cells) + " |")
        side = ("the VAE moves" if abs(eff["vae"]) > abs(eff["predictors"])
                else "the predictors move")  # fmt: skip
        lines += [
            "",
            f"From {first} to {last}, the mean crashes averted of + VAE change by "
            f"{eff['vae']:+.1f} points when the VAE changes (predictors held) and by "
            f"{eff['predictors']:+.1f} when the predictors change (VAE held): {side} it "
            "more.",
            "",
        ]
    return lines
